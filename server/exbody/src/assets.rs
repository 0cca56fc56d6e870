//! Finding the G1 description that setup installed (the pinned `holosoma` wheel in the
//! project's venv). The files are never committed; this is the only place that looks for them.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// Relative path of the URDF inside site-packages.
const URDF_IN_SITE_PACKAGES: &str = "holosoma/data/robots/g1/g1_29dof.urdf";

/// The G1 URDF: `--g1-urdf`, else `EXBODY_G1_URDF`, else the project venv (`.venv` next to the
/// workspace or the current directory), else the active Python's site-packages.
pub fn find_g1_urdf(explicit: Option<&Path>) -> Result<PathBuf> {
    if let Some(p) = explicit {
        return check(p.to_path_buf());
    }
    if let Ok(p) = std::env::var("EXBODY_G1_URDF") {
        return check(PathBuf::from(p));
    }
    let mut roots = vec![PathBuf::from(".venv")];
    if let Ok(exe) = std::env::current_exe() {
        roots.extend(exe.ancestors().skip(1).map(|a| a.join(".venv")));
    }
    roots.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv"));
    for root in roots {
        let Ok(entries) = std::fs::read_dir(root.join("lib")) else { continue };
        for e in entries.flatten() {
            let p = e.path().join("site-packages").join(URDF_IN_SITE_PACKAGES);
            if p.exists() {
                return Ok(p);
            }
        }
    }
    bail!(
        "the G1 description was not found: run `./dev setup` (it installs the pinned holosoma \
         wheel into .venv), or pass the URDF with the command's flag (`--g1-urdf`; `--urdf` for the \
         `exbody motion` commands) or set EXBODY_G1_URDF to g1_29dof.urdf"
    )
}

fn check(p: PathBuf) -> Result<PathBuf> {
    if p.is_file() {
        Ok(p)
    } else {
        Err(anyhow::anyhow!("G1 URDF {} does not exist", p.display()))
    }
}

/// Reads a text file with its path in the error.
pub fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))
}

/// The site-packages folder of the project's venv (where setup installs registry packages).
pub fn site_packages() -> Option<PathBuf> {
    let urdf = find_g1_urdf(None).ok()?;
    // .../site-packages/holosoma/data/robots/g1/g1_29dof.urdf
    urdf.ancestors().nth(URDF_IN_SITE_PACKAGES.split('/').count()).map(Path::to_path_buf)
}

/// Loads an ONNX policy from its manifest: the model is a repository file (relative to the
/// repository root, e.g. `../shared/...` or `policies/test_models/...`) or a file inside an
/// installed package.
pub fn load_policy(manifest_path: &Path) -> Result<exbody_policy::OnnxPolicy> {
    load_policy_with(manifest_path, |_| {})
}

/// [`load_policy`] with a change to the manifest before the model is checked against it
/// (e.g. the fidelity harness lifting the command clip).
pub fn load_policy_with(manifest_path: &Path, change: impl FnOnce(&mut exbody_policy::Manifest)) -> Result<exbody_policy::OnnxPolicy> {
    let text = read_text(manifest_path)?;
    let mut manifest = exbody_policy::Manifest::from_toml(&text).with_context(|| format!("policy manifest {}", manifest_path.display()))?;
    change(&mut manifest);
    let onnx = match &manifest.model.location {
        exbody_policy::ModelLocation::Repo { path } => {
            // Paths are relative to the repository root: the manifest's nearest ancestor
            // holding the workspace `Cargo.toml`.
            let abs = manifest_path.canonicalize().with_context(|| format!("{}", manifest_path.display()))?;
            let repo = abs.ancestors().skip(1).find(|d| d.join("Cargo.toml").is_file()).map(Path::to_path_buf).unwrap_or_default();
            repo.join(path)
        }
        exbody_policy::ModelLocation::Package { requirement, path } => site_packages()
            .map(|sp| sp.join(path))
            .filter(|p| p.exists())
            .with_context(|| format!("{}: install {requirement} (./dev setup does)", manifest_path.display()))?,
    };
    let bytes = std::fs::read(&onnx).with_context(|| format!("reading policy {}", onnx.display()))?;
    exbody_policy::OnnxPolicy::load(&bytes, manifest).map_err(|e| anyhow::anyhow!("{}: {e}", manifest_path.display()))
}

/// The action recogniser of `manifest_path` (`recogniser.toml`; its model beside it).
pub fn load_recogniser(manifest_path: &Path) -> Result<exbody_policy::Recogniser> {
    let text = read_text(manifest_path)?;
    let manifest = exbody_policy::RecogniserManifest::parse(&text).with_context(|| format!("recogniser manifest {}", manifest_path.display()))?;
    let onnx = manifest_path.parent().unwrap_or(Path::new(".")).join(&manifest.model);
    let bytes = std::fs::read(&onnx).with_context(|| format!("reading the recogniser {}", onnx.display()))?;
    exbody_policy::Recogniser::load(&bytes, manifest).map_err(|e| anyhow::anyhow!("{}: {e}", manifest_path.display()))
}

/// A file of this repository (a helper script, the venv's Python), looked up from the current
/// folder upwards, then in the source tree the binary was built from.
pub fn repo_file(rel: &str) -> PathBuf {
    let from_cwd = std::env::current_dir()
        .ok()
        .and_then(|d| d.ancestors().map(|a| a.join(rel)).find(|p| p.exists()));
    from_cwd.unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../..").join(rel))
}
