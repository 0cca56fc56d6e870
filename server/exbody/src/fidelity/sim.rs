//! The simulators the harness compares behind one trait: the rapier twin and a MuJoCo peer
//! process (raw states over stdio).

use super::*;

/// A simulator the harness can drive: reset to a pose, step one control period.
pub trait Sim {
    fn label(&self) -> String;
    /// At rest at the spawn height, joints at `q`, wrists (when simulated) at the command's
    /// targets under its gains (`None`: the config's default).
    fn reset(&mut self, q: &[f64; ACTION_DIM], gains: &Gains, wrists: Option<&WristCommand>) -> Result<Sensors>;
    /// One control period towards `targets`; `wrists`: the controller's wrist command (used
    /// when the simulator has wrists; `None` holds them at the config's default).
    fn step(&mut self, targets: &[f64; ACTION_DIM], wrists: Option<&WristCommand>) -> Result<Sensors>;
}

/// The rapier twin, rebuilt for every scenario (no state carried over).
pub struct RapierSim {
    model: Arc<G1Model>,
    config: TwinConfig,
    twin: Option<Twin>,
}

impl RapierSim {
    pub fn new(model: Arc<G1Model>, config: TwinConfig) -> Self {
        Self { model, config, twin: None }
    }
}

impl Sim for RapierSim {
    fn label(&self) -> String {
        "rapier twin".into()
    }

    fn reset(&mut self, q: &[f64; ACTION_DIM], gains: &Gains, wrists: Option<&WristCommand>) -> Result<Sensors> {
        let mut cfg = self.config.clone();
        for (i, name) in EXBODY2_JOINTS.iter().enumerate() {
            if let Some(j) = cfg.joints.get_mut(*name) {
                j.default_rad = q[i];
            }
        }
        if let Some(w) = wrists {
            for (i, name) in exbody_schema::G1_WRIST_JOINTS.iter().enumerate() {
                if let Some(j) = cfg.wrist_joints.get_mut(*name) {
                    j.default_rad = w.targets_rad[i];
                }
            }
        }
        let mut twin = Twin::new(Arc::clone(&self.model), cfg)?;
        twin.set_gains(gains.clone());
        twin.set_wrist_command(wrists);
        let s = twin.sensors();
        self.twin = Some(twin);
        Ok(s)
    }

    fn step(&mut self, targets: &[f64; ACTION_DIM], wrists: Option<&WristCommand>) -> Result<Sensors> {
        let twin = self.twin.as_mut().context("step before reset")?;
        twin.set_wrist_command(wrists);
        twin.step(targets);
        Ok(twin.sensors())
    }
}

/// MuJoCo in a child process (`policies/tools/mujoco_peer.py`).
pub struct MujocoSim {
    child: Child,
    stdin: ChildStdin,
    stdout: BufReader<ChildStdout>,
    config: TwinConfig,
    hello: Value,
}

impl MujocoSim {
    /// Starts the peer on exactly `config` (handed over as a TOML file).
    pub fn spawn(python: &Path, integrator: Option<&str>, config: TwinConfig) -> Result<Self> {
        static PEERS: std::sync::atomic::AtomicU32 = std::sync::atomic::AtomicU32::new(0);
        let n = PEERS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let cfg_path = RemoveOnDrop(std::env::temp_dir().join(format!("exbody-fidelity-{}-{n}.toml", std::process::id())));
        std::fs::write(&cfg_path.0, config.to_toml()?).with_context(|| format!("writing {}", cfg_path.0.display()))?;
        let mut cmd = Command::new(python);
        cmd.arg(assets::repo_file("policies/tools/mujoco_peer.py"));
        if let Some(i) = integrator {
            cmd.args(["--integrator", i]);
        }
        cmd.arg("--twin-config").arg(&cfg_path.0);
        let mut child = cmd
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .with_context(|| format!("starting {} policies/tools/mujoco_peer.py", python.display()))?;
        let stdin = child.stdin.take().context("peer stdin")?;
        let stdout = BufReader::new(child.stdout.take().context("peer stdout")?);
        let mut sim = Self { child, stdin, stdout, config, hello: Value::Null };
        // The peer has read its config once it greets.
        let hello = sim.read_line().context("the MuJoCo peer did not start (is mujoco installed? ./dev setup)")?;
        drop(cfg_path);
        if hello["ready"] != json!(true) {
            bail!("unexpected greeting from the MuJoCo peer: {hello}");
        }
        let joints: Vec<&str> = hello["joints"].as_array().into_iter().flatten().filter_map(Value::as_str).collect();
        if joints != EXBODY2_JOINTS {
            bail!("the MuJoCo peer's joint order {joints:?} is not the ExBody2 order");
        }
        sim.hello = hello;
        Ok(sim)
    }

    fn read_line(&mut self) -> Result<Value> {
        let mut line = String::new();
        if self.stdout.read_line(&mut line)? == 0 {
            bail!("the MuJoCo peer exited");
        }
        let v: Value = serde_json::from_str(&line).with_context(|| format!("peer answered `{}`", line.trim()))?;
        if let Some(e) = v.get("error") {
            bail!("MuJoCo peer: {e}");
        }
        Ok(v)
    }

    fn request(&mut self, req: &Value) -> Result<Sensors> {
        writeln!(self.stdin, "{req}")?;
        self.stdin.flush()?;
        let v = self.read_line()?;
        let mut s = Sensors::from_state(&raw_state(&v)?, &self.config);
        if v.get("diverged") == Some(&json!(true)) {
            s.fallen = true;
        }
        Ok(s)
    }

    pub fn describe(&self) -> String {
        format!(
            "MuJoCo {} ({}, {} solver, {} iterations, {} integrator, dt {} s)",
            self.hello["mujoco"].as_str().unwrap_or("?"),
            self.hello["model"].as_str().unwrap_or("?"),
            self.hello["solver"].as_str().unwrap_or("?"),
            self.hello["iterations"],
            self.hello["integrator"].as_str().unwrap_or("?"),
            self.hello["dt"]
        )
    }
}

impl Drop for MujocoSim {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "{}", json!({"op": "quit"}));
        let _ = self.stdin.flush();
        let _ = self.child.wait();
    }
}

/// Removes a temporary file when dropped.
struct RemoveOnDrop(PathBuf);

impl Drop for RemoveOnDrop {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.0);
    }
}

fn array<const N: usize>(v: &Value, key: &str) -> Result<[f64; N]> {
    let a = v[key].as_array().with_context(|| format!("peer state lacks `{key}`"))?;
    if a.len() != N {
        bail!("peer `{key}` has {} values, expected {N}", a.len());
    }
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64().with_context(|| format!("peer `{key}` holds a non-number"))?;
    }
    Ok(out)
}

fn raw_state(v: &Value) -> Result<RawState> {
    let contact = v["contact"].as_array().context("peer state lacks `contact`")?;
    let c = |i: usize| contact.get(i).and_then(Value::as_bool).unwrap_or(false);
    Ok(RawState {
        sim_time_secs: v["t"].as_f64().context("peer state lacks `t`")?,
        base_pos_m: array(v, "base_pos")?,
        base_quat_wxyz: array(v, "quat")?,
        base_lin_vel_world_mps: array(v, "lin_vel")?,
        base_ang_vel_body_radps: array(v, "ang_vel")?,
        joint_pos_rad: array(v, "q")?,
        joint_vel_radps: array(v, "qd")?,
        joint_torque_nm: array(v, "tau")?,
        foot_contact: [c(0), c(1)],
        wrists: match (v.get("wrist_q"), v.get("wrist_qd")) {
            (Some(_), Some(_)) => Some(WristState { pos_rad: array(v, "wrist_q")?, vel_radps: array(v, "wrist_qd")? }),
            _ => None,
        },
    })
}

impl Sim for MujocoSim {
    fn label(&self) -> String {
        "MuJoCo".into()
    }

    fn reset(&mut self, q: &[f64; ACTION_DIM], gains: &Gains, wrists: Option<&WristCommand>) -> Result<Sensors> {
        let mut req = json!({
            "op": "reset",
            "q": q.to_vec(),
            "base_pos": [0.0, 0.0, self.config.sim.spawn_height_m],
            "kp": gains.kp.to_vec(),
            "kd": gains.kd.to_vec(),
        });
        self.add_wrists(&mut req, "wrist_q", wrists);
        self.request(&req)
    }

    fn step(&mut self, targets: &[f64; ACTION_DIM], wrists: Option<&WristCommand>) -> Result<Sensors> {
        let mut req = json!({"op": "step", "targets": targets.to_vec(), "n": self.config.sim.decimation});
        self.add_wrists(&mut req, "wrist_targets", wrists);
        self.request(&req)
    }
}

impl MujocoSim {
    /// The wrist pose (under `key`) and gains of a request, when the wrists are simulated.
    fn add_wrists(&self, req: &mut Value, key: &str, wrists: Option<&WristCommand>) {
        if self.config.model.wrists == WristMode::Pd {
            let w = wrists.cloned().unwrap_or_else(|| self.config.wrist_hold());
            req[key] = json!(w.targets_rad.to_vec());
            req["wrist_kp"] = json!(w.kp.to_vec());
            req["wrist_kd"] = json!(w.kd.to_vec());
        }
    }
}

