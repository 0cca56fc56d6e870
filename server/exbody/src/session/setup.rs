//! What a session runs, loaded and checked: the twin config and G1 model, the controllers,
//! the policy registry and the action recogniser.

use super::*;

/// The config with the wrist mode asked for on the command line.
pub fn with_wrists(config: TwinConfig, wrists: Option<exbody_twin::config::WristMode>) -> Result<TwinConfig> {
    use exbody_twin::config::WristMode;
    Ok(match wrists {
        Some(WristMode::Pd) if config.model.wrists != WristMode::Pd => config.with_wrists_pd()?,
        Some(WristMode::Welded) if config.model.wrists != WristMode::Welded => {
            anyhow::bail!("--wrists welded: this twin config simulates the wrists; use a config with wrists = \"welded\"")
        }
        _ => config,
    })
}

pub fn load_twin_config(path: Option<&std::path::Path>) -> Result<TwinConfig> {
    load_twin_config_text(path).map(|(_, c)| c)
}

/// The config and its exact text (recordings store the text).
pub fn load_twin_config_text(path: Option<&std::path::Path>) -> Result<(String, TwinConfig)> {
    let text = match path {
        Some(p) => assets::read_text(p)?,
        None => exbody_twin::DEFAULT_CONFIG_TOML.to_owned(),
    };
    let config = TwinConfig::from_toml(&text)?;
    Ok((text, config))
}

/// The G1 model, its mesh folder and the URDF's hash.
pub fn load_model(config: &TwinConfig, urdf: Option<&std::path::Path>) -> Result<(Arc<exbody_twin::G1Model>, PathBuf, String)> {
    let urdf_path = assets::find_g1_urdf(urdf)?;
    let urdf_text = assets::read_text(&urdf_path)?;
    let model = Arc::new(exbody_twin::prepare_model(&urdf_text, config)?);
    let mesh_dir = urdf_path.parent().map(PathBuf::from).unwrap_or_default();
    tracing::info!(urdf = %urdf_path.display(), bodies = model.bodies.len(), mass_kg = model.mass_kg, "G1 model ready");
    Ok((model, mesh_dir, recording::fnv1a64(urdf_text.as_bytes())))
}

/// The controllers a session offers: the reference PD first (the default and the fallback),
/// then one ONNX policy per manifest. Also returns each controller's manifest path. Policies
/// that observe the robot's key bodies get forward kinematics of `model` wired in.
pub fn controllers(
    config: &TwinConfig,
    model: &Arc<exbody_twin::G1Model>,
    policy_manifests: &[PathBuf],
) -> Result<(Vec<Box<dyn Controller>>, Vec<Option<String>>)> {
    let mut out: Vec<Box<dyn Controller>> = vec![Box::new(ReferencePd::from_config(config))];
    let mut manifests = vec![None];
    for path in policy_manifests {
        let mut policy = assets::load_policy(path)?;
        check_rate(policy.manifest(), config).with_context(|| format!("policy {}", path.display()))?;
        wire_keypoints(&mut policy, model, config)?;
        tracing::info!(policy = policy.name(), manifest = %path.display(), "policy loaded");
        out.push(Box::new(policy));
        manifests.push(Some(path.display().to_string()));
    }
    Ok((out, manifests))
}

/// The recogniser `serve --registry` runs when none is named.
pub const DEFAULT_RECOGNISER: &str = "policies/recogniser/recogniser.toml";

/// The recogniser a recording's options name, loaded again (None when they name none).
pub fn recorded_recogniser(options: &crate::rt::LoopOptions) -> Result<Option<exbody_policy::Recogniser>> {
    match options.selection.as_ref().and_then(|s| s.recogniser.as_ref()) {
        Some(ro) => Ok(Some(crate::assets::load_recogniser(std::path::Path::new(&ro.manifest_path)).context("the recording's recogniser")?)),
        None => Ok(None),
    }
}

/// A registry file: the selection options (its text, the timing) and its manifests' paths
/// (relative ones from the repository root, where the registry's own are written).
pub fn load_registry(path: &std::path::Path, dwell_secs: f64, release_secs: f64) -> Result<(Option<crate::rt::SelectionOptions>, Vec<PathBuf>)> {
    anyhow::ensure!((0.0..=10.0).contains(&dwell_secs), "--select-dwell-secs {dwell_secs} is not in [0, 10]");
    anyhow::ensure!((0.0..=10.0).contains(&release_secs), "--select-release-secs {release_secs} is not in [0, 10]");
    let text = assets::read_text(path)?;
    let registry = exbody_policy::Registry::parse(&text).with_context(|| format!("registry {}", path.display()))?;
    let manifests = registry.entries.iter().map(|e| PathBuf::from(&e.manifest)).collect();
    // Another named label hands a specialist back after the dwell (see the field's doc).
    let selector = exbody_policy::SelectorConfig { dwell_secs, release_secs, other_label_release_secs: Some(dwell_secs) };
    Ok((Some(crate::rt::SelectionOptions { registry_toml: text, selector, recogniser: None, guards: Some(Default::default()) }), manifests))
}

/// Refuses a policy trained at another control rate than the twin's loop runs at: run at the
/// wrong rate its phase clocks, velocities and actions are wrong without a word.
pub fn check_rate(manifest: &exbody_policy::Manifest, config: &TwinConfig) -> Result<()> {
    let (policy, twin) = (manifest.control_rate_hz, config.control_hz());
    anyhow::ensure!(
        (policy - twin).abs() <= 1e-6 * twin,
        "`{}` was trained at {policy} Hz and the twin's loop runs at {twin} Hz (sim.dt_secs x sim.decimation \
         in the twin config): refused rather than run at the wrong rate (make a twin config with that rate)",
        manifest.name
    );
    Ok(())
}

/// Gives a policy forward kinematics of `model`: the robot's key bodies when it observes them
/// (`keybody_diff`), and a reference frame's own key bodies when it reads them
/// (`ref_keypoints_local`, `keybody_diff`) and the frame has none (the built-in program, live
/// blends). Other policies are left alone. True when anything was wired.
pub fn wire_keypoints(policy: &mut exbody_policy::OnnxPolicy, model: &Arc<exbody_twin::G1Model>, config: &TwinConfig) -> Result<bool> {
    let robot = policy.manifest().obs.iter().any(|t| t.kind == exbody_policy::TermKind::KeybodyDiff);
    let reference = policy.reads_reference_keypoints();
    if !robot && !reference {
        return Ok(false);
    }
    let fk = Arc::new(exbody_twin::KeypointFk::new(Arc::clone(model))?);
    if robot {
        let fk = Arc::clone(&fk);
        policy.set_keypoint_provider(Arc::new(move |s, out| fk.compute(s, out)));
    }
    if reference {
        let config = config.clone();
        policy.set_reference_keypoint_provider(Arc::new(move |f, out| fk.compute(&crate::eval::reference_sensors(f, &config), out)));
    }
    Ok(true)
}

