//! What the integration test files share: loops, sources and controls made the same way.

use super::*;

pub(crate) fn python() -> PathBuf {
    std::env::var("EXBODY_PYTHON").map(PathBuf::from).unwrap_or_else(|_| repo_root().join(".venv/bin/python"))
}

pub(crate) fn make_loop(inputs: Arc<Inputs>, sinks: Vec<SinkQueue>) -> RtLoop {
    let cfg = TwinConfig::from_toml(exbody_twin::DEFAULT_CONFIG_TOML).expect("config");
    let urdf = exbody::assets::find_g1_urdf(None).expect("G1 URDF (run ./dev setup)");
    let text = std::fs::read_to_string(urdf).expect("read urdf");
    let model = Arc::new(exbody_twin::prepare_model(&text, &cfg).expect("model"));
    let twin = Twin::new(model, cfg.clone()).expect("twin");
    let controllers: Vec<Box<dyn Controller>> =
        vec![Box::new(ReferencePd::from_config(&cfg))];
    let builtin = BuiltinProgram::embedded(cfg.default_pose(), cfg.sim.spawn_height_m).expect("builtin");
    RtLoop::new(twin, controllers, "builtin", Box::new(LiveInputs::new(inputs, builtin)), sinks).expect("loop")
}

pub(crate) fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("free port")
}

pub(crate) fn control(seq: u64, command: ControlCommand) -> Control {
    Control { sender: "t".into(), seq, command }
}

/// A replay loop over the committed sample with the reference PD and the two ExBody2 fixture
/// policies; the student takes over at tick 40 and the teacher (key-body FK) at tick 260.
pub(crate) fn sample_loop_with_policies(rec: &exbody::recording::Recording, wrap: fn(Box<dyn Controller>) -> Box<dyn Controller>) -> RtLoop {
    let config = TwinConfig::from_toml(&rec.header.twin_config_toml).expect("recorded config");
    let (model, _, _) = exbody::session::load_model(&config, None).expect("model");
    let manifests = [repo_root().join("policies/exbody2_student.toml"), repo_root().join("policies/exbody2_teacher.toml")];
    let (ctrls, _) = exbody::session::controllers(&config, &model, &manifests).expect("controllers");
    let twin = Twin::new(Arc::clone(&model), config).expect("twin");
    let inputs = exbody::recording::ReplayInputs::new(rec);
    let ctrls = ctrls.into_iter().map(wrap).collect();
    RtLoop::new(twin, ctrls, &rec.header.initial_source, Box::new(inputs), vec![]).expect("loop")
}

pub(crate) fn sample_with_policy_switches() -> exbody::recording::Recording {
    let mut rec = exbody::recording::read_recording(&repo_root().join("recordings/samples/demo.exrec")).expect("sample");
    rec.ticks[40].controls.push(control(900, ControlCommand::SelectPolicy { name: "exbody2_student".into() }));
    rec.ticks[260].controls.push(control(901, ControlCommand::SelectPolicy { name: "exbody2_teacher".into() }));
    rec
}

/// A controller that cannot be copied (a third-party one without `boxed_clone`).
pub(crate) struct Opaque(pub(crate) Box<dyn Controller>);

impl Controller for Opaque {
    fn name(&self) -> &str {
        self.0.name()
    }
    fn gains(&self) -> exbody_twin::Gains {
        self.0.gains()
    }
    fn act(&mut self, input: &exbody_twin::ControlInput<'_>) -> [f64; exbody_schema::ACTION_DIM] {
        self.0.act(input)
    }
    fn reset(&mut self) {
        self.0.reset()
    }
}
