"""CVAE motion synthesis (`policies/training/cvae.py`, the model in `policies/cvae/`, the source
`motion_sources/cvae_source.py`).

- the frame contract (numpy only): a reference's frames integrate back into its root trajectory
  exactly; the layout is the recogniser's per-sample order (so its left/right mirror applies);
- the committed model: the manifest and the ONNX agree (names, shapes, sha256, size < 2 MB), the
  manifest's joint limits are the G1 URDF's; the decoder (onnxruntime, main venv) rolls out
  finite frames within the joint limits for every label, and `--out` writes a G1 .npz at >= 10x
  real time that the server's importer reads;
- the source on a real zenoh session on loopback: MotionFrames at about 50 Hz on the 0.02 s
  grid with look-ahead, a `source_cmd` switches the label, an unknown label or junk is refused
  with a logged line and the source keeps publishing; SourceHealth reports at about 1 Hz;
- the report: REPORT.md is `cvae.py report`'s rendering of the committed report.json, and the
  README quotes report.json's numbers;
- training (training venv): a tiny run writes a checkpoint, resumes to the same weights as an
  uninterrupted run, and exports an ONNX that matches torch;
- end to end (the server with the TWIST2 tracker, real time): the server receives the source's
  frames, `select_source cvae`, the twin tracks it for 10 s without a fall, and the label sent by
  `cvae_source.py --send-label` (a `source_cmd`) reaches the twin state.

Tests needing the training venv, ../shared or the TWIST2 ONNX skip with the reason (fail with
EXBODY_REQUIRE_SHARED=1).
"""

from __future__ import annotations

import json
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import tomllib
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TRAINING = REPO / "policies" / "training"
MODEL = REPO / "policies" / "cvae"
SOURCE = REPO / "motion_sources" / "cvae_source.py"
for p in (REPO / "motion_sources", TRAINING, REPO / "tests"):
    sys.path.insert(0, str(p))

import cvae_motion as cm  # noqa: E402
import exbody_msgs as M  # noqa: E402
import recogniser as rec  # noqa: E402
from training_support import missing_prerequisite, run_bin, train_env, training_python  # noqa: E402

SHARED = REPO.parent / "shared"
CMU_02 = SHARED / "data" / "mocap" / "cmu" / "amc" / "02"
TWIST2_ONNX = REPO / "policies" / "third_party" / "twist2" / "twist2_1017_20k.onnx"


def ort():
    return pytest.importorskip("onnxruntime", reason="onnxruntime is in requirements.txt: ./dev setup installs it")


def urdf_limits() -> tuple[np.ndarray, np.ndarray]:
    import importlib.util

    spec = importlib.util.find_spec("holosoma")
    if spec is None:
        missing_prerequisite("holosoma (the G1 URDF) is not installed: ./dev setup")
    urdf = Path(next(iter(spec.submodule_search_locations))) / "data" / "robots" / "g1" / "g1_29dof.urdf"
    lim = {j.get("name"): j.find("limit") for j in ET.parse(urdf).getroot().iter("joint") if j.find("limit") is not None}
    return (np.array([float(lim[n].get("lower")) for n in M.EXBODY2_JOINTS]),
            np.array([float(lim[n].get("upper")) for n in M.EXBODY2_JOINTS]))


# ---- the frame contract ------------------------------------------------------------------------


def wavy_reference(n: int = 300, seed: int = 0):
    import rotations as rot

    rng = np.random.default_rng(seed)
    t = np.arange(n) / 50.0
    yaw = 2.9 + 1.3 * t + 0.4 * np.sin(2 * t)            # crosses +-pi
    pitch, roll = 0.1 * np.sin(3 * t), 0.08 * np.cos(2 * t)
    z0 = np.zeros(n)
    q = rot.mul(rot.from_yaw(yaw), rot.mul(np.stack([np.cos(pitch / 2), z0, np.sin(pitch / 2), z0], -1),
                                           np.stack([np.cos(roll / 2), np.sin(roll / 2), z0, z0], -1)))
    p = np.stack([np.cumsum(np.cos(yaw - 0.3)) * 0.02, np.cumsum(np.sin(yaw - 0.3)) * 0.02, 0.75 + 0.02 * np.sin(5 * t)], -1)
    return p, q, rng.normal(0, 0.3, (n, 23)), yaw


def test_frames_integrate_back_into_the_root_trajectory():
    p, q, j, yaw = wavy_reference()
    f = cm.frame_features(p, q, j)
    assert f.shape == (300, 31) and len(cm.FEATURE_NAMES) == 31
    np.testing.assert_allclose(f[0, 24:28], 0.0, atol=1e-12)          # the first frame is still
    pos, quat = cm.integrate(f[1:], p[0], float(yaw[0]))
    np.testing.assert_allclose(pos, p[1:], atol=1e-9)
    np.testing.assert_allclose(np.abs(np.sum(quat * q[1:], axis=1)), 1.0, atol=1e-9)
    # Moving at 1 m/s along world +x while facing +y is (0, -1, 0) in the heading frame.
    n = 20
    pos = np.stack([np.arange(n) * 0.02, np.zeros(n), np.full(n, 0.78)], -1)
    quat = np.tile([math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)], (n, 1))
    np.testing.assert_allclose(cm.frame_features(pos, quat, np.zeros((n, 23)))[5, 24:28], [0, -1, 0, 0], atol=1e-9)


def test_the_layout_is_the_recogniser_s_sample_order_and_mirrors():
    p, q, j, _ = wavy_reference()
    f = cm.frame_features(p, q, j)
    r = rec.tick_features(p, q, j)
    np.testing.assert_array_equal(f[:, :24], r[:, :24])                # joints, root height
    np.testing.assert_allclose(f[:, 28:31], r[:, 28:31], atol=0)       # gravity
    m = rec.mirror_reference(rec.Reference(p, q, j))
    np.testing.assert_allclose(cm.frame_features(m.root_pos, m.root_quat, m.joints), rec.mirror_features(f), atol=1e-9)


# ---- the committed model -----------------------------------------------------------------------


@pytest.fixture(scope="module")
def manifest() -> cm.Manifest:
    return cm.load_manifest(MODEL / "cvae.toml")      # checks the format, layout and sha256


def test_manifest_and_onnx_agree(manifest):
    m = manifest
    raw = tomllib.loads((MODEL / "cvae.toml").read_text())
    assert raw["format"] == "exbody-cvae-v1" and raw["labels"] == list(rec.LABELS)
    assert raw["inputs"] == ["condition", "label", "z"] and raw["output"] == "frames"
    assert m.onnx.stat().st_size < 2_000_000, m.onnx.stat().st_size
    ort()
    s = cm.onnx_session(m.onnx)
    ins = {i.name: i.shape for i in s.get_inputs()}
    assert list(ins) == ["condition", "label", "z"]
    assert ins["condition"][1:] == [m.k, 31] and ins["label"][1:] == [len(m.labels)] and ins["z"][1:] == [m.z_dim]
    assert all(not isinstance(v[0], int) for v in ins.values()), ins          # a dynamic batch
    (out,) = s.get_outputs()
    assert out.name == "frames" and out.shape[1:] == [m.w, 31]
    y = s.run(["frames"], {"condition": np.zeros((3, m.k, 31), np.float32), "label": np.eye(6, dtype=np.float32)[:3],
                           "z": np.zeros((3, m.z_dim), np.float32)})[0]
    assert y.shape == (3, m.w, 31)
    assert len(m.mean) == len(m.std) == 31 and np.all(m.std > 0)
    lo, hi = urdf_limits()
    np.testing.assert_allclose(m.lower, lo, atol=1e-8)
    np.testing.assert_allclose(m.upper, hi, atol=1e-8)
    for k in ("train_config.json", "clips.txt", "report.json", "REPORT.md"):
        assert (MODEL / k).is_file(), k


@pytest.mark.parametrize("label", rec.LABELS)
def test_the_decoder_rolls_out_finite_frames_within_the_joint_limits(manifest, label):
    ort()
    ro = cm.Rollout(manifest, label=label, temperature=1.0, seed=7)
    s = manifest.raw["start"]
    ro.start(s["joints_rad"], [0.0, 0.0, s["root_z_m"]], [1.0, 0.0, 0.0, 0.0])
    frames = ro.generate(500)                           # 10 s
    f = np.stack([g.features for g in frames])
    pos = np.stack([g.root_pos for g in frames])
    assert np.all(np.isfinite(f)) and np.all(np.isfinite(pos)) and ro.counters.non_finite == 0
    j = f[:, cm.J]
    assert np.all(j >= manifest.lower) and np.all(j <= manifest.upper)
    lo, hi = urdf_limits()
    assert np.all(j >= lo - 1e-12) and np.all(j <= hi + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(f[:, cm.G], axis=1), 1.0, atol=1e-9)
    assert np.all((pos[:, 2] >= 0.25) & (pos[:, 2] <= 1.2))
    np.testing.assert_allclose(np.linalg.norm(np.stack([g.root_quat for g in frames]), axis=1), 1.0, atol=1e-9)
    # The rollout moves (not frozen) and its root follows its own velocities.
    assert np.ptp(j, axis=0).max() > 0.05
    p2, _ = cm.integrate(f, [0.0, 0.0], 0.0)
    np.testing.assert_allclose(p2[:, :2], pos[:, :2], atol=1e-6)
    assert all(g.label == label for g in frames)
    # A label the model does not know changes nothing.
    with pytest.raises(cm.ModelError):
        ro.set_label("fly")
    assert ro.label == label


def test_out_mode_writes_a_g1_npz_fast(tmp_path, manifest):
    ort()
    out = tmp_path / "gen" / "dance.npz"
    p = subprocess.run([sys.executable, str(SOURCE), "--label", "dance", "--out", str(out), "--seconds", "20", "--seed", "3"],
                       capture_output=True, text=True, timeout=120, cwd=REPO)
    assert p.returncode == 0, p.stdout + p.stderr
    speed = float(re.search(r"([0-9.]+)x real time", p.stdout).group(1))
    assert speed >= 10.0, p.stdout
    d = np.load(out)
    assert d["joint_pos"].shape == (1000, 29) and d["root_pos"].shape == (1000, 3) and d["root_quat"].shape == (1000, 4)
    assert float(d["fps"]) == 50.0
    assert np.all(d["joint_pos"][:, [19, 20, 21, 26, 27, 28]] == 0.0)   # the wrists
    _, _, j, _ = cm.read_g1_npz(out)
    lo, hi = urdf_limits()
    assert np.all(j >= lo) and np.all(j <= hi)
    bad = subprocess.run([sys.executable, str(SOURCE), "--label", "fly", "--out", str(tmp_path / "x.npz")],
                         capture_output=True, text=True, timeout=60, cwd=REPO)
    assert bad.returncode != 0 and "unknown label 'fly'" in bad.stdout + bad.stderr
    from test_e2e_serve import exbody_bin

    if exbody_bin().exists():
        imp = run_bin("motion", "import", str(out))
        assert "1000 frames" in imp.stdout, imp.stdout


# ---- the source on zenoh -----------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Lines:
    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self.t = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self.t.start()

    def _read(self, proc) -> None:
        for line in proc.stdout:
            self.lines.append(line.rstrip())

    def wait(self, needle: str, timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            hit = next((ln for ln in self.lines if needle in ln), None)
            if hit:
                return hit
            time.sleep(0.05)
        return None


def test_the_source_publishes_at_50_hz_and_switches_label(manifest):
    ort()
    zenoh = pytest.importorskip("zenoh")
    port = free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    conf.insert_json5("connect/endpoints", "[]")
    session = zenoh.open(conf)
    prefix = f"cvae{port}"
    keys = M.Keys(prefix)
    got: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(keys.motion("cvae"), lambda s: got.put((time.monotonic(), bytes(s.payload.to_bytes()))))
    health: list = []
    hsub = session.declare_subscriber(keys.health("cvae"), lambda s: health.append(M.decode(bytes(s.payload.to_bytes()), M.SourceHealth)))
    proc = subprocess.Popen([sys.executable, str(SOURCE), "--connect", f"tcp/127.0.0.1:{port}", "--prefix", prefix,
                             "--label", "walk", "--start", "auto", "--start-timeout-secs", "0.5"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO)
    out = Lines(proc)
    cmd_key = f"{prefix}/source_cmd/cvae"

    def frames_for(secs: float) -> list:
        end, rows = time.monotonic() + secs, []
        while time.monotonic() < end:
            try:
                rows.append(got.get(timeout=0.2))
            except queue.Empty:
                pass
        return rows

    try:
        assert out.wait("cvae_source: publishing", 30), "\n".join(out.lines)
        assert "from the standing pose" in next(ln for ln in out.lines if "publishing" in ln)   # no twin here
        first = frames_for(3.0)
        assert first, "no frames within 3 s\n" + "\n".join(out.lines)
        msgs = [M.decode(p, M.MotionFrame) for _, p in first]
        for m in msgs:
            M.validate(m)
        wall = first[-1][0] - first[0][0]
        rate = (len(first) - 1) / wall
        assert 45.0 <= rate <= 55.0, f"{rate:.1f} Hz over {wall:.2f} s"
        seqs = [m.seq for m in msgs]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert all(abs(m.stamp_secs - m.seq * 0.02) < 1e-9 for m in msgs)
        assert {m.label for m in msgs} == {"walk"} and {m.source for m in msgs} == {"cvae"}
        assert all([a.dt_secs for a in m.lookahead] == [0.02, 0.1] for m in msgs)
        # The look-ahead 0.02 s is the next frame.
        for a, b in zip(msgs, msgs[1:]):
            assert a.lookahead[0].joint_pos_rad == b.joint_pos_rad
        j = np.array([m.joint_pos_rad for m in msgs])
        assert np.all(j >= manifest.lower) and np.all(j <= manifest.upper)
        # source_cmd: dance (put until the source has it: the first put may precede the route).
        deadline = time.monotonic() + 10
        danced = None
        while danced is None and time.monotonic() < deadline:
            session.put(cmd_key, json.dumps({"label": "dance"}).encode())
            for _, p in frames_for(0.5):
                if M.decode(p, M.MotionFrame).label == "dance":
                    danced = time.monotonic()
        assert danced, "\n".join(out.lines[-20:])
        assert out.wait("label walk -> dance", 2), "\n".join(out.lines[-20:])
        # Unknown labels and junk are refused; the source keeps publishing the last label.
        session.put(cmd_key, json.dumps({"label": "fly"}).encode())
        session.put(cmd_key, b"\xff\xfe not json")
        session.put(cmd_key, json.dumps({"temperature": "hot"}).encode())
        assert out.wait("unknown label 'fly'", 5), "\n".join(out.lines[-20:])
        assert out.wait("not json", 0.1) or out.wait("refused source_cmd b'\\xff", 5), "\n".join(out.lines[-20:])
        assert out.wait("temperature 'hot'", 5), "\n".join(out.lines[-20:])
        later = frames_for(1.5)
        assert len(later) >= 50 and proc.poll() is None, "\n".join(out.lines[-20:])
        assert {M.decode(p, M.MotionFrame).label for _, p in later} == {"dance"}
        # About 1 Hz health reports: running at about 50 fps, with the label.
        assert len(health) >= 3, health
        assert all(h.source == "cvae" and h.state == "running" for h in health), health
        assert 40.0 <= health[-1].fps <= 60.0 and "label=dance" in health[-1].detail, health[-1]
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=15) == 0
        assert out.wait("stopped after", 5)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        sub.undeclare()
        hsub.undeclare()
        session.close()


# ---- the report --------------------------------------------------------------------------------


def report() -> dict:
    return json.loads((MODEL / "report.json").read_text())


def test_report_md_is_the_rendering_of_report_json(manifest):
    import cvae

    res = report()
    assert res["onnx_sha256"] == manifest.raw["sha256"], "report.json is of another model: run cvae.py eval"
    config = json.loads((MODEL / "train_config.json").read_text())
    assert (MODEL / "REPORT.md").read_text() == cvae.render(res, config), "REPORT.md is not report.json's: cvae.py report"
    for name, r in res["labels"].items():
        assert r["violations_after_clamp"] == 0, name
        assert r["x_real_time"] >= 10.0, name
        assert r["seconds"] >= 59.9 or name == "switch", name
    assert set(rec.LABELS) <= set(res["labels"])


def test_the_readme_quotes_report_json():
    res = report()
    readme = " ".join((REPO / "README.md").read_text().split())
    L = res["labels"]
    speed = min(r["x_real_time"] for r in L.values())
    assert f"at least {speed:.0f}x real time" in readme
    raw = sum(r["raw_joint_violations"] for n, r in L.items() if n != "switch")
    assert f"load average of {res['host']['load_avg_1min_at_start']:.1f}" in readme
    assert f"{raw} joint values outside the limits before clamping (of {sum(L[n]['joint_values'] for n in rec.LABELS)})" in readme
    assert f"the generated walk covers {L['walk']['travel_m']:.1f} m in 60 s" in readme
    lock = [L[n]["slide_mean_mps"] for n in rec.LABELS]
    own = [L[n]["no_foot_lock"]["slide_mean_mps"] for n in rec.LABELS]
    assert f"own {min(own):.2f}-{max(own):.2f} m/s down to {min(lock):.2f}-{max(lock):.2f} m/s" in readme
    t = res["tracking"]
    if t:
        falls = sum(r["falls"] for n, r in t["by_label"].items() if n != "switch")
        assert f"{falls} falls in {len(rec.LABELS)} generated minutes" in readme
        assert f"and {t['by_label']['switch']['falls']} in the minute that switches the label" in readme


# ---- training (the training venv) --------------------------------------------------------------


@pytest.fixture(scope="module")
def tiny_clips(tmp_path_factory) -> dict:
    amc = [CMU_02 / "02_01.amc", CMU_02 / "02_02.amc"]
    missing = [str(p) for p in amc + [CMU_02 / "02.asf"] if not p.is_file()]
    if missing:
        missing_prerequisite(f"the ../shared CMU clips not found: {missing}")
    tmp = tmp_path_factory.mktemp("cvae_clips")
    run_bin("motion", "retarget", *map(str, amc), "--out", str(tmp / "lib"), "--cache-dir", str(tmp / "cache"),
            "--listen", f"tcp/127.0.0.1:{free_port()}")
    (tmp / "clips.txt").write_text("held\t02_02\tx\n")
    return {"dir": tmp, "lib": tmp / "lib", "holdout": tmp / "clips.txt"}


SAME_WEIGHTS = r"""
import sys, torch
a, b = (torch.load(p, weights_only=False) for p in sys.argv[1:3])
assert a["step"] == b["step"], (a["step"], b["step"])
bad = [k for k in a["model"] if not torch.equal(a["model"][k], b["model"][k])]
print("differ:", bad)
sys.exit(1 if bad else 0)
"""


def test_a_tiny_training_run_resumes_to_the_same_weights_and_exports(tiny_clips):
    py = training_python()
    t = tiny_clips
    base = [str(py), str(TRAINING / "cvae.py")]
    common = ["--clips", str(t["lib"]), "--holdout-list", str(t["holdout"])]
    small = ["--steps", "6", "--batch", "16", "--hidden", "32", "--z-dim", "4", "--chunks", "2", "--w", "4", "--k", "4",
             "--val-every", "2", "--log-every", "2", "--ckpt-every", "3", "--val-size", "32", "--beta-warmup", "2"]

    def run(*args):
        p = subprocess.run(base + list(args), capture_output=True, text=True, timeout=600, cwd=REPO, env=train_env())
        assert p.returncode == 0, f"{' '.join(args)}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
        return p

    straight = t["dir"] / "straight"
    p = run("train", *common, *small, "--out", str(straight), "--ckpt-dir", str(straight / "ckpt"))
    assert "6/6" in p.stderr, p.stderr[-500:]                                 # the progress bar
    # The same run stopped at step 3 (a checkpoint), then resumed to 6: the same weights.
    twin = t["dir"] / "twin"
    run("train", *common, *small, "--stop-at", "3", "--out", str(twin), "--ckpt-dir", str(twin / "ckpt"))
    p = run("train", *common, *small, "--out", str(twin), "--ckpt-dir", str(twin / "ckpt"), "--resume")
    assert "resumed" in p.stdout and "at step 3" in p.stdout, p.stdout
    same = subprocess.run([str(py), "-c", SAME_WEIGHTS, str(straight / "ckpt" / "checkpoint.pt"), str(twin / "ckpt" / "checkpoint.pt")],
                          capture_output=True, text=True, timeout=120, env=train_env())
    assert same.returncode == 0, same.stdout + same.stderr
    log = [json.loads(ln) for ln in (twin / "log.jsonl").read_text().splitlines()]
    straight_log = [json.loads(ln) for ln in (straight / "log.jsonl").read_text().splitlines()]
    assert [ln["step"] for ln in log] == [2, 3, 4, 6], log
    assert [ln["loss"] for ln in straight_log if ln["step"] in (4, 6)] == [ln["loss"] for ln in log if ln["step"] in (4, 6)]
    cfg = json.loads((twin / "train_config.json").read_text())
    assert cfg["format"] == "exbody-cvae-v1" and cfg["steps"] == 6 and "final_validation" in cfg
    assert (twin / "clips.txt").read_text().count("held\t02_02") == 1
    # Export: the ONNX decoder and its manifest, checked against torch by the stage itself.
    p = run("export", *common, "--out", str(twin), "--ckpt-dir", str(twin / "ckpt"))
    gap = float(re.search(r"max \|onnxruntime - torch\| = ([0-9.e+-]+)", p.stdout).group(1))
    assert gap < 1e-4, p.stdout
    m = cm.load_manifest(twin / "cvae.toml")
    assert (m.k, m.w, m.z_dim) == (4, 4, 4)


# ---- end to end: the server tracks the source --------------------------------------------------


def test_the_server_tracks_the_cvae_source_with_twist2(tmp_path):
    ort()
    from test_e2e_serve import require
    from web_harness import BusWatch, Proc, Server, close_all, zenoh_session
    from web_harness import free_port as server_port

    require([TWIST2_ONNX], "the TWIST2 ONNX")
    zport, sport = server_port(), server_port()
    prefix = f"cvae{os.getpid()}x{sport}"
    keys = M.Keys(prefix)
    procs, session, watch, sent = [], None, None, None
    try:
        srv = Server(zport, prefix, tmp_path / "recordings", "--policy", "policies/twist2_g1_29dof_tracker.toml",
                     "--controller", "twist2_g1_29dof_tracker", "--wrists", "pd", ready_timeout=180)
        procs.append(srv)
        # The source listens too: peers that share only the server do not hear each other, so the
        # label command goes to the source directly.
        src = Proc("cvae_source", [sys.executable, str(SOURCE), "--connect", f"tcp/127.0.0.1:{zport}",
                                   "--listen", f"tcp/127.0.0.1:{sport}", "--prefix", prefix, "--label", "walk",
                                   "--start", "twin"])
        procs.append(src)
        line = src.wait_line("cvae_source: publishing", 60)
        assert "the twin's pose" in line, line
        session = zenoh_session(zport, sport)
        watch = BusWatch(session, keys)
        before = watch.wait_state(lambda s: True, 20, "a twin state")
        session.put(keys.control(), M.encode(M.Control(sender="e2e-cvae", seq=1, command=M.ControlCommand.select_source("cvae"))))
        first = watch.wait_state(lambda s: s.source == "cvae" and s.reference_mode == "tracking" and s.tick > before.tick, 20,
                                 "the cvae source tracked")
        seen, fallen, modes, labels = [], [], set(), set()
        end = first.tick + 500
        deadline = time.monotonic() + 60
        last = first.tick
        while last < end and time.monotonic() < deadline:
            with watch.lock:
                new = [s for s in watch.states if s.tick > last]
            for s in new:
                seen.append(s)
                modes.add(s.reference_mode)
                labels.add(s.label)
                if s.fallen or s.base_pos_m[2] < 0.5:
                    fallen.append(s.tick)
            if new:
                last = new[-1].tick
            if not sent and last >= first.tick + 250:
                # As a user switches it: the source's own helper, to the endpoint it listens on.
                sent = subprocess.Popen([sys.executable, str(SOURCE), "--send-label", "dance", "--connect",
                                         f"tcp/127.0.0.1:{sport}", "--prefix", prefix], cwd=REPO,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            time.sleep(0.05)
        assert sent, "the label command was never sent"
        sent_out, _ = sent.communicate(timeout=30)
        assert sent.returncode == 0 and "sent {\"label\": \"dance\"}" in sent_out, sent_out
        detail = srv.log(30) + "\n" + src.log(15)
        assert last >= end, f"states reached tick {last} of {end}\n{detail}"
        assert not fallen, f"the twin fell at ticks {fallen[:5]}\n{detail}"
        assert {s.source for s in seen} == {"cvae"} and {s.controller for s in seen} == {"twist2_g1_29dof_tracker"}, detail
        assert "tracking" in modes, modes
        assert "walk" in labels and "dance" in labels, f"labels in the twin states: {labels}\n{detail}"
        xy = np.array([s.base_pos_m[:2] for s in seen])
        assert np.linalg.norm(xy[-1] - xy[0]) > 0.3, "the twin did not move under the walk"
        assert srv.proc.poll() is None and src.proc.poll() is None, detail
    finally:
        if sent is not None and sent.poll() is None:
            sent.kill()
            sent.wait()
        close_all([], watch, session, procs)
