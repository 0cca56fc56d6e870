//! Command-line arguments shared by every subcommand (zenoh, like every zenoh binary:
//! `--config --connect --listen --mode`).

use anyhow::{Context, Result};
use clap::Args;

/// Default endpoint the server listens on; sources connect here.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

#[derive(Debug, Clone, Args)]
pub struct ZenohArgs {
    /// A zenoh JSON5 config file; the flags below override it.
    #[arg(long, global = true)]
    pub config: Option<std::path::PathBuf>,
    /// Endpoints to connect to (repeatable), e.g. tcp/127.0.0.1:7447.
    #[arg(long, global = true)]
    pub connect: Vec<String>,
    /// Endpoints to listen on (repeatable). Default: tcp/127.0.0.1:7447 (loopback only).
    #[arg(long, global = true)]
    pub listen: Vec<String>,
    /// Session mode: peer (default, embedded) or client (to a zenoh router).
    #[arg(long, global = true, default_value = "peer", value_parser = ["peer", "client"])]
    pub mode: String,
    /// Enable multicast scouting (off by default: the server stays on loopback).
    #[arg(long, global = true)]
    pub scouting: bool,
    /// Key-expression prefix of this server.
    #[arg(long, global = true, default_value = exbody_schema::keys::DEFAULT_PREFIX)]
    pub prefix: String,
}

impl ZenohArgs {
    pub fn to_config(&self) -> Result<zenoh::Config> {
        let mut config = match &self.config {
            Some(path) => zenoh::Config::from_file(path)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("reading zenoh config {}", path.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |config: &mut zenoh::Config, key: &str, value: String| -> Result<()> {
            config.insert_json5(key, &value).map_err(|e| anyhow::anyhow!("zenoh config {key} = {value}: {e}"))
        };
        set(&mut config, "mode", format!("{:?}", self.mode))?;
        set(&mut config, "scouting/multicast/enabled", self.scouting.to_string())?;
        let listen = if self.listen.is_empty() && self.config.is_none() && self.mode == "peer" {
            vec![DEFAULT_LISTEN.to_owned()]
        } else {
            self.listen.clone()
        };
        if !listen.is_empty() {
            set(&mut config, "listen/endpoints", serde_json_list(&listen))?;
        }
        if !self.connect.is_empty() {
            set(&mut config, "connect/endpoints", serde_json_list(&self.connect))?;
        }
        Ok(config)
    }
}

/// The twin a simulating subcommand builds (`serve`, `eval`, `fidelity`, `bench`): its config
/// and the G1 description it is built from.
#[derive(Debug, Clone, Args)]
pub struct TwinArgs {
    /// Twin config (TOML). Default: the shipped server/config/g1_twin.toml.
    #[arg(long)]
    pub twin_config: Option<std::path::PathBuf>,
    /// The G1 URDF (default: found in the project's venv, installed by setup).
    #[arg(long)]
    pub g1_urdf: Option<std::path::PathBuf>,
}

impl TwinArgs {
    /// The twin config these flags name (the shipped one without `--twin-config`).
    pub fn config(&self) -> Result<exbody_twin::TwinConfig> {
        crate::session::load_twin_config(self.twin_config.as_deref())
    }

    pub fn urdf(&self) -> Option<&std::path::Path> {
        self.g1_urdf.as_deref()
    }
}

/// The MuJoCo reference simulator's Python (`eval`, `fidelity`, `bench`).
#[derive(Debug, Clone, Args)]
pub struct MujocoArgs {
    /// Python with mujoco installed (default: the project venv).
    #[arg(long)]
    pub python: Option<std::path::PathBuf>,
}

impl MujocoArgs {
    pub fn python(&self) -> std::path::PathBuf {
        self.python.clone().unwrap_or_else(|| crate::assets::repo_file(".venv/bin/python"))
    }
}

fn serde_json_list(items: &[String]) -> String {
    let quoted: Vec<String> = items.iter().map(|s| format!("{s:?}")).collect();
    format!("[{}]", quoted.join(","))
}

/// A progress bar on stderr for long headless work (`{what}`: the unit, e.g. "ticks"); hidden
/// when stderr is not a terminal (tests, CI logs, pipes).
pub fn progress_bar(len: u64, what: &str) -> indicatif::ProgressBar {
    use std::io::IsTerminal;
    if !std::io::stderr().is_terminal() {
        return indicatif::ProgressBar::hidden();
    }
    let pb = indicatif::ProgressBar::new(len);
    let template = format!("{{bar:40.cyan/blue}} {{pos}}/{{len}} {what}, {{elapsed}} elapsed, ETA {{eta}} {{msg}}");
    pb.set_style(indicatif::ProgressStyle::with_template(&template).unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    pb
}
