//! The TOML a user hands the server: policy manifests (with observation specs), the policy
//! registry, the recogniser manifest and the twin config; the first byte picks which.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Some((&which, rest)) = data.split_first() else { return };
    let text = String::from_utf8_lossy(rest);
    match which % 4 {
        0 => {
            if let Ok(m) = exbody_policy::Manifest::from_toml(&text) {
                let _ = m.obs_size();
            }
        }
        1 => {
            let _ = exbody_policy::Registry::parse(&text);
        }
        2 => {
            let _ = exbody_policy::RecogniserManifest::parse(&text);
        }
        _ => {
            let _ = exbody_control::TwinConfig::from_toml(&text);
        }
    }
});
