//! ONNX `metadata_props` (read by tract into the model properties) and their cross-check
//! against the manifest. Exporters write flat lists either as JSON arrays (holosoma:
//! `dof_names`, `kp`, `kd`) or comma-separated (BeyondMimic-style: `joint_names`,
//! `joint_stiffness`, ...); both are read here.

use std::collections::BTreeMap;

use tract_onnx::prelude::*;

use crate::PolicyError;
use crate::manifest::Manifest;

const PREFIX: &str = "onnx.metadata_props.";

/// Metadata keys that carry the joint order, gains, default pose and action scale.
const NAME_KEYS: [&str; 2] = ["dof_names", "joint_names"];
const KP_KEYS: [&str; 2] = ["kp", "joint_stiffness"];
const KD_KEYS: [&str; 2] = ["kd", "joint_damping"];
const DEFAULT_KEYS: [&str; 2] = ["default_joint_pos", "default_dof_pos"];
const SCALE_KEYS: [&str; 1] = ["action_scale"];

/// Every `metadata_props` entry of the model, key → value text.
pub(crate) fn read(properties: &std::collections::HashMap<String, Arc<Tensor>>) -> BTreeMap<String, String> {
    let mut out = BTreeMap::new();
    for (k, v) in properties {
        if let Some(key) = k.strip_prefix(PREFIX)
            && let Ok(view) = v.try_as_plain_ram()
            && let Ok(text) = view.to_scalar::<String>()
        {
            out.insert(key.to_owned(), text.clone());
        }
    }
    out
}

/// Splits a flat list: `["a", "b"]`, `[1.0, 2]`, `a,b` or `1.0,2`. `None` for `null`/empty.
fn items(text: &str) -> Option<Vec<String>> {
    let t = text.trim();
    if t.is_empty() || t == "null" {
        return None;
    }
    let inner = t.strip_prefix('[').and_then(|s| s.strip_suffix(']')).unwrap_or(t);
    let v: Vec<String> = inner
        .split(',')
        .map(|s| s.trim().trim_matches('"').to_owned())
        .filter(|s| !s.is_empty())
        .collect();
    (!v.is_empty()).then_some(v)
}

fn numbers(key: &str, text: &str) -> Result<Option<Vec<f64>>, String> {
    let Some(items) = items(text) else { return Ok(None) };
    items
        .iter()
        .map(|s| s.parse::<f64>().map_err(|_| format!("`{key}` holds `{s}`, not a number")))
        .collect::<Result<Vec<_>, _>>()
        .map(Some)
}

fn first<'m>(meta: &'m BTreeMap<String, String>, keys: &[&'static str]) -> Option<(&'static str, &'m str)> {
    keys.iter().find_map(|k| meta.get(*k).map(|v| (*k, v.as_str())))
}

fn close(a: f64, b: f64) -> bool {
    (a - b).abs() <= 1e-6 * (1.0 + a.abs().max(b.abs()))
}

/// Refuses a model whose metadata disagrees with the manifest on joint names, gains, default
/// pose or action scale (keys that are absent are not checked).
pub(crate) fn cross_check(manifest: &Manifest, meta: &BTreeMap<String, String>) -> Result<(), PolicyError> {
    let fail = |key: &str, reason: String| PolicyError::Metadata {
        name: manifest.name.clone(),
        key: key.to_owned(),
        reason,
    };
    if let Some((key, text)) = first(meta, &NAME_KEYS)
        && let Some(names) = items(text)
    {
        let ours = manifest.joint_names();
        if names.len() != ours.len() {
            return Err(fail(key, format!("{} joints in the model, {} in the manifest", names.len(), ours.len())));
        }
        if let Some((i, (m, o))) = names.iter().zip(&ours).enumerate().find(|(_, (m, o))| m != *o) {
            return Err(fail(key, format!("joint {i} is `{m}` in the model but `{o}` in the manifest")));
        }
    }
    let per_joint: [(&[&'static str], Vec<f64>); 3] = [
        (&KP_KEYS, manifest.joints.iter().map(|j| j.kp).collect()),
        (&KD_KEYS, manifest.joints.iter().map(|j| j.kd).collect()),
        (&DEFAULT_KEYS, manifest.joints.iter().map(|j| j.default_rad).collect()),
    ];
    for (keys, ours) in per_joint.iter() {
        check_numbers(meta, keys, ours, &fail)?;
    }
    check_numbers(meta, &SCALE_KEYS, &manifest.action.scale, &fail)?;
    Ok(())
}

fn check_numbers(
    meta: &BTreeMap<String, String>,
    keys: &[&'static str],
    ours: &[f64],
    fail: &dyn Fn(&str, String) -> PolicyError,
) -> Result<(), PolicyError> {
    let Some((key, text)) = first(meta, keys) else { return Ok(()) };
    let Some(theirs) = numbers(key, text).map_err(|e| fail(key, e))? else { return Ok(()) };
    // A single value applies to every joint (a scalar action scale).
    let theirs = if theirs.len() == 1 { vec![theirs[0]; ours.len()] } else { theirs };
    if theirs.len() != ours.len() {
        return Err(fail(key, format!("{} values in the model, {} in the manifest", theirs.len(), ours.len())));
    }
    if let Some((i, (t, o))) = theirs.iter().zip(ours).enumerate().find(|(_, (t, o))| !close(**t, **o)) {
        return Err(fail(key, format!("joint {i}: {t} in the model, {o} in the manifest")));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_lists_parse_in_both_styles() {
        assert_eq!(items(r#"["a_joint", "b_joint"]"#), Some(vec!["a_joint".into(), "b_joint".into()]));
        assert_eq!(items("a_joint,b_joint"), Some(vec!["a_joint".into(), "b_joint".into()]));
        assert_eq!(numbers("kp", "[40.1, 99]").expect("numbers"), Some(vec![40.1, 99.0]));
        assert_eq!(numbers("kp", "0.5").expect("numbers"), Some(vec![0.5]));
        assert_eq!(numbers("kp", "null").expect("null"), None);
        assert!(numbers("kp", "[1, x]").is_err());
    }
}
