"""The action recogniser (`policies/training/recogniser.py`, the model in `policies/recogniser/`).

- features (numpy only): on synthetic references with hand-checkable values: a root moving at a
  known speed in a known direction while facing another gives that heading-frame velocity (and
  the one-sided difference in the first five ticks, where the first frame is repeated); a
  constant yaw rate, also across the +-pi wrap either way; projected gravity for a known pitch,
  roll, and a yaw that must not change it; the window's layout (20 samples 5 ticks apart, oldest
  first, sample-major, clamped to tick 0); the left/right mirror of the features equals the
  features of the mirrored motion, and twice is the identity.
- the committed model: the manifest's fields, its sha256 of the ONNX, its clip lists (the
  generalist's held-out clips, none of them trained on); the ONNX in onnxruntime (training venv):
  input `window` [batch, 620], output `probs` summing to 1; the golden file
  (`tests/golden/recogniser_v1.json`, for the server's implementation) reproduced: its windows by
  the feature code, its outputs by the ONNX.
- the accuracy claim: `recogniser.py eval` of the committed model on the held-out clips
  (`~/.cache/exbody/train-clips`, made by `./dev train-data`) gives the committed eval.json's
  per-class numbers and EVAL.md's verdict; the issue's target, >= 80 % on walk and dance (the
  labels the shipped specialists serve): walk meets it, dance does not (70.1 %), a strict xfail
  that fails once it passes, so the mark goes when a model meets it.

Tests needing the training venv or the clips skip without them (fail with EXBODY_REQUIRE_SHARED=1).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
TRAINING = REPO / "policies" / "training"
sys.path.insert(0, str(TRAINING))
sys.path.insert(0, str(REPO / "tests"))

import recogniser as rec  # noqa: E402
from training_support import missing_prerequisite, train_env, training_python  # noqa: E402

MODEL = REPO / "policies" / "recogniser"
GOLDEN = REPO / "tests" / "golden" / "recogniser_v1.json"
GENERALIST_CLIPS = REPO / "policies" / "exbody2_generalist" / "clips.txt"
TRAIN_CLIPS = Path(os.environ.get("EXBODY_TRAIN_CLIPS",
                                  Path(os.environ.get("EXBODY_CACHE_DIR", Path.home() / ".cache" / "exbody")) / "train-clips"))
HZ = 50.0


def yaw_quat(yaw) -> np.ndarray:
    yaw = np.asarray(yaw, dtype=float)
    z = np.zeros_like(yaw)
    return np.stack([np.cos(yaw / 2), z, z, np.sin(yaw / 2)], -1)


def reference(n: int, pos=None, quat=None, joints=None) -> rec.Reference:
    """n ticks; standing still at 0.78 m facing +x unless given."""
    pos = np.tile([0.0, 0.0, 0.78], (n, 1)) if pos is None else pos
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (n, 1)) if quat is None else quat
    joints = np.zeros((n, 23)) if joints is None else joints
    return rec.Reference(np.asarray(pos, float), np.asarray(quat, float), np.asarray(joints, float))


def sample(window: np.ndarray, k: int) -> np.ndarray:
    return window[31 * k: 31 * (k + 1)]


# ---- the feature contract ----------------------------------------------------------------------


def test_contract_sizes():
    assert (rec.SAMPLE_FEATURES, rec.SAMPLES, rec.WINDOW, rec.STRIDE_TICKS, rec.LAG_TICKS) == (31, 20, 620, 5, 5)
    assert rec.LABELS == ("walk", "run", "dance", "jump", "squat", "other")
    assert rec.label_class("sport") == rec.label_class("crawl") == 5 and rec.label_class("dance") == 2


def test_heading_frame_velocity_of_a_root_moving_at_a_known_speed():
    # 1.2 m/s along world direction 2.0 rad, climbing 0.3 m/s, facing 2.5 rad: in the heading
    # frame the travel is 0.5 rad to the right of straight ahead.
    n, speed, travel, facing = 200, 1.2, 2.0, 2.5
    t = np.arange(n) / HZ
    pos = np.stack([speed * t * np.cos(travel), speed * t * np.sin(travel), 0.7 + 0.3 * t], -1)
    ref = reference(n, pos=pos, quat=yaw_quat(np.full(n, facing)))
    w = rec.window_features(ref, 150)
    want = [speed * math.cos(0.5), -speed * math.sin(0.5), 0.3]
    for k in range(20):
        s = sample(w, k)
        np.testing.assert_allclose(s[24:27], want, atol=1e-5)
        assert abs(s[27]) < 1e-6                       # no turning
        np.testing.assert_allclose(s[23], 0.7 + 0.3 * (55 + 5 * k) / HZ, atol=1e-6)
    # The first five ticks difference against tick 0 (the first frame repeated backwards):
    # tick 2 moved 2 ticks' worth in 0.1 s.
    f = rec.tick_features(ref.root_pos, ref.root_quat, ref.joints)
    np.testing.assert_allclose(f[2, 24:27], np.array(want) * 2 / 5, atol=1e-9)
    np.testing.assert_allclose(f[0, 24:28], 0.0, atol=1e-12)
    # World +x at 1 m/s while facing +y is (0, -1, 0) in the heading frame.
    pos = np.stack([t, np.zeros(n), np.full(n, 0.78)], -1)
    f = rec.tick_features(pos, yaw_quat(np.full(n, math.pi / 2)), np.zeros((n, 23)))
    np.testing.assert_allclose(f[10, 24:27], [0.0, -1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("rate, start", [(0.8, 2.9), (-1.5, -2.8), (3.0, 0.0)])
def test_yaw_rate_is_constant_across_the_wrap(rate, start):
    n = 300
    yaw = start + rate * np.arange(n) / HZ                 # crosses +-pi (the last one twice)
    f = rec.tick_features(np.tile([0.0, 0.0, 0.78], (n, 1)), yaw_quat(yaw), np.zeros((n, 23)))
    np.testing.assert_allclose(f[5:, 27], rate, atol=1e-6)
    np.testing.assert_allclose(f[3, 27], rate * 3 / 5, atol=1e-9)
    np.testing.assert_allclose(f[:, 24:27], 0.0, atol=1e-12)   # the root stays put
    assert rec.wrap_to_pi(np.array([math.pi]))[0] == pytest.approx(-math.pi)


def test_projected_gravity_of_a_known_tilt():
    th, ph, psi = 0.3, -0.2, 1.0
    pitch = [math.cos(th / 2), 0.0, math.sin(th / 2), 0.0]
    roll = [math.cos(ph / 2), math.sin(ph / 2), 0.0, 0.0]
    np.testing.assert_allclose(rec.projected_gravity(np.array(pitch)), [math.sin(th), 0.0, -math.cos(th)], atol=1e-12)
    np.testing.assert_allclose(rec.projected_gravity(np.array(roll)), [0.0, -math.sin(ph), -math.cos(ph)], atol=1e-12)
    # Yaw first (world from body = Rz(psi) Ry(th)): gravity in the body frame is the pitch's alone.
    qz = yaw_quat(psi)
    w1, x1, y1, z1 = qz
    w2, x2, y2, z2 = pitch
    q = np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                  w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    f = rec.tick_features(np.array([[0.0, 0.0, 0.7]]), q[None], np.zeros((1, 23)))
    np.testing.assert_allclose(f[0, 28:31], [math.sin(th), 0.0, -math.cos(th)], atol=1e-12)
    assert rec.yaw_of(q) == pytest.approx(psi)
    np.testing.assert_allclose(rec.projected_gravity(np.array([1.0, 0, 0, 0])), [0, 0, -1])


def test_window_layout_is_sample_major_oldest_first_clamped_at_tick_0():
    n = 150
    u = np.arange(n)[:, None]
    joints = 0.01 * u + 0.001 * np.arange(23)[None, :]
    pos = np.concatenate([np.zeros((n, 2)), 0.5 + 0.001 * u], axis=1)
    ref = reference(n, pos=pos, joints=joints)
    w = rec.window_features(ref, 100)
    assert w.shape == (620,) and w.dtype == np.float32
    for k in range(20):
        tick = 5 + 5 * k
        np.testing.assert_array_equal(sample(w, k)[:23], joints[tick].astype(np.float32))
        assert sample(w, k)[23] == np.float32(0.5 + 0.001 * tick)
    w0 = rec.window_features(ref, 0)
    for k in range(20):
        np.testing.assert_array_equal(sample(w0, k), sample(w0, 19))
    # At tick 40 the samples before tick 0 (k < 11) are tick 0's.
    w40 = rec.window_features(ref, 40)
    for k in range(20):
        np.testing.assert_array_equal(sample(w40, k)[:23], joints[max(0, 40 - 95 + 5 * k)].astype(np.float32))
    batch = rec.window_features_batch(ref, np.array([0, 40, 100]))
    np.testing.assert_array_equal(batch, np.stack([w0, w40, w]))
    with pytest.raises(ValueError):
        rec.window_features(ref, n)


def test_mirror_of_the_features_is_the_features_of_the_mirrored_motion():
    rng = np.random.default_rng(3)
    n = 120
    t = np.arange(n) / HZ
    pos = np.stack([0.8 * t, 0.3 * np.sin(2 * t), 0.75 + 0.02 * np.sin(5 * t)], -1)
    # yaw, then a little pitch and roll (world from body = Rz Ry Rx)
    yaw, pitch, roll = 0.5 + 1.1 * t, 0.1 * np.sin(3 * t), 0.08 * np.cos(2 * t)
    cy, sy, cp, sp, cr, sr = (np.cos(yaw / 2), np.sin(yaw / 2), np.cos(pitch / 2), np.sin(pitch / 2),
                              np.cos(roll / 2), np.sin(roll / 2))
    quat = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], -1)
    ref = reference(n, pos=pos, quat=quat, joints=rng.normal(0, 0.4, (n, 23)))
    f = rec.tick_features(ref.root_pos, ref.root_quat, ref.joints)
    m = rec.mirror_reference(ref)
    np.testing.assert_allclose(rec.tick_features(m.root_pos, m.root_quat, m.joints), rec.mirror_features(f), atol=1e-12)
    np.testing.assert_allclose(rec.mirror_features(rec.mirror_features(f)), f, atol=0)
    w = rec.window_features_batch(ref, np.array([30, 119]))
    np.testing.assert_allclose(rec.window_features_batch(m, np.array([30, 119])), rec.mirror_features(w), atol=1e-6)
    # The left hip roll goes to the right hip roll negated, the waist pitch stays.
    assert rec.MIRROR_INDEX[1] == 7 and rec.MIRROR_SIGN[1] == -1 and rec.MIRROR_INDEX[14] == 14 and rec.MIRROR_SIGN[14] == 1


def test_stitching_continues_where_and_facing_the_way_the_last_piece_ended():
    n = 60
    t = np.arange(n) / HZ
    a = reference(n, pos=np.stack([t, 0 * t, 0 * t + 0.78], -1), quat=yaw_quat(np.zeros(n)))
    b = reference(n, pos=np.stack([5 + 0 * t, 7 + t, 0 * t + 0.7], -1), quat=yaw_quat(np.full(n, math.pi / 2)))
    s = rec.concat([a, b])
    np.testing.assert_allclose(s.root_pos[n], [a.root_pos[-1, 0], 0.0, 0.7], atol=1e-12)
    # b walked along its heading (+y facing +y); continued facing +x it walks along +x.
    np.testing.assert_allclose(s.root_pos[-1, :2], [a.root_pos[-1, 0] + t[-1], 0.0], atol=1e-9)
    np.testing.assert_allclose(rec.yaw_of(s.root_quat[n:]), 0.0, atol=1e-9)
    f = rec.tick_features(s.root_pos, s.root_quat, s.joints)
    np.testing.assert_allclose(f[n + 10, 24:28], [1.0, 0.0, 0.0, 0.0], atol=1e-9)
    moved = rec.concat([a, b], align_yaw=False)
    np.testing.assert_allclose(moved.root_pos[n, :2], a.root_pos[-1, :2], atol=1e-12)
    np.testing.assert_allclose(rec.yaw_of(moved.root_quat[n:]), math.pi / 2, atol=1e-9)


# ---- the committed model -----------------------------------------------------------------------


def manifest() -> dict:
    return tomllib.loads((MODEL / "recogniser.toml").read_text())


def test_manifest_fields_sha256_and_clip_lists():
    m = manifest()
    assert m["format"] == "exbody-recogniser-v1"
    assert m["labels"] == list(rec.LABELS)
    assert (m["stride_ticks"], m["samples"], m["control_hz"], m["lag_ticks"], m["sample_features"]) == (5, 20, 50, 5, 31)
    assert (m["input"], m["output"]) == ("window", "probs")
    assert 0.0 < m["threshold"] < 1.0
    assert hashlib.sha256((MODEL / m["onnx"]).read_bytes()).hexdigest() == m["sha256"]
    assert (MODEL / m["onnx"]).stat().st_size < 1_000_000
    split = rec.read_split(MODEL / m["clips"])
    held = {n for n, _ in split["held"]}
    train = {n for n, _ in split["train"]}
    assert held == rec.held_names(GENERALIST_CLIPS), "the held-out clips are the generalist's"
    assert not held & train
    assert (m["training_clips"], m["held_out_clips"]) == (len(train), len(held))
    ev = json.loads((MODEL / "eval.json").read_text())
    assert ev["onnx_sha256"] == m["sha256"], "eval.json is of another model: run recogniser.py eval"
    assert (MODEL / "EVAL.md").read_text() == rec.render(ev), "EVAL.md is not eval.json's rendering: recogniser.py report"


def test_golden_windows_are_the_feature_code_s():
    g = json.loads(GOLDEN.read_text())
    assert g["format"] == rec.FORMAT and g["onnx_sha256"] == manifest()["sha256"]
    ref = reference(len(g["joints"]), pos=np.array(g["root_pos"]), quat=np.array(g["root_quat"]), joints=np.array(g["joints"]))
    np.testing.assert_allclose(rec.window_features_batch(ref, np.array(g["ticks"])), np.array(g["windows"]), atol=1e-5)
    yaw = rec.yaw_of(ref.root_quat)
    assert np.any(np.abs(np.diff(yaw)) > math.pi), "the golden reference's heading crosses +-pi"


ORT_SCRIPT = r"""
import json, sys
import numpy as np
import onnxruntime as ort
onnx, golden = sys.argv[1], sys.argv[2]
opts = ort.SessionOptions(); opts.intra_op_num_threads = 1; opts.inter_op_num_threads = 1
s = ort.InferenceSession(onnx, opts, providers=["CPUExecutionProvider"])
g = json.load(open(golden))
x = np.array(g["windows"], dtype=np.float32)
rng = np.random.default_rng(0)
r = (x[rng.integers(0, len(x), 7)] + rng.normal(0, 0.05, (7, x.shape[1]))).astype(np.float32)
out = {"inputs": [[i.name, i.shape] for i in s.get_inputs()], "outputs": [[o.name, o.shape] for o in s.get_outputs()],
       "golden": s.run(["probs"], {"window": x})[0].tolist(), "random": s.run(["probs"], {"window": r})[0].tolist(),
       "one": s.run(["probs"], {"window": x[:1]})[0].tolist()}
print(json.dumps(out))
"""


def test_onnx_runs_in_onnxruntime_and_gives_the_golden_outputs():
    py = training_python()
    m = manifest()
    p = subprocess.run([str(py), "-c", ORT_SCRIPT, str(MODEL / m["onnx"]), str(GOLDEN)], capture_output=True, text=True,
                       timeout=120, env=train_env())
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    (name, shape), = out["inputs"]
    assert name == "window" and shape[1] == 620 and not isinstance(shape[0], int), shape
    (name, shape), = out["outputs"]
    assert name == "probs" and shape[1] == 6
    for k in ("golden", "random", "one"):
        probs = np.array(out[k])
        assert probs.shape[1] == 6 and np.all(probs >= 0)
        np.testing.assert_allclose(probs.sum(1), 1.0, atol=1e-5)
    g = json.loads(GOLDEN.read_text())
    np.testing.assert_allclose(out["golden"], g["probs"], atol=1e-5)
    np.testing.assert_allclose(out["one"][0], g["probs"][0], atol=1e-5)


@pytest.fixture(scope="module")
def recomputed(tmp_path_factory) -> dict:
    """`recogniser.py eval` of the committed model on its held-out clips, now (training venv)."""
    m = manifest()
    split = rec.read_split(MODEL / m["clips"])
    def absent() -> list[str]:
        return [n for n, _ in split["held"] + split["train"] if not (TRAIN_CLIPS / f"{n}.exmotion").is_file()]

    missing = absent()
    if missing and (REPO.parent / "shared" / "data" / "mocap").is_dir():
        # A fresh machine with ../shared (CI): make them (seconds; `./dev train-data`).
        p = subprocess.run(["bash", str(REPO / "dev"), "train-data"], capture_output=True, text=True, timeout=1200,
                           cwd=REPO, env={**os.environ, "EXBODY_TRAIN_CLIPS": str(TRAIN_CLIPS)})
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-2000:]
        missing = absent()
    if missing:
        missing_prerequisite(f"retargeted training clips not found in {TRAIN_CLIPS} ({len(missing)} missing, e.g. "
                             f"{missing[0]}.exmotion): ./dev train-data makes them")
    py = training_python()
    out = tmp_path_factory.mktemp("recogniser") / "eval.json"
    p = subprocess.run([str(py), str(TRAINING / "recogniser.py"), "eval", "--clips", str(TRAIN_CLIPS), "--model", str(MODEL),
                        "--json", str(out), "--no-latency", "--no-training-clips"],
                       capture_output=True, text=True, timeout=600, cwd=REPO, env=train_env())
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    return json.loads(out.read_text())["held_out"]


def test_held_out_accuracy_recomputed_from_the_committed_model(recomputed):
    got = recomputed
    claim = json.loads((MODEL / "eval.json").read_text())["held_out"]
    assert [c["name"] for c in got["clips"]] == [c["name"] for c in claim["clips"]]
    for label, c in claim["per_class"].items():
        g = got["per_class"][label]
        assert g["decisions"] == c["decisions"]
        # One decision either way (a float32 rounding on another CPU can flip a near tie).
        assert abs(g["window_accuracy"] - c["window_accuracy"]) <= 1.0 / c["decisions"] + 1e-12, (label, g, c)
        assert g["clip_vote_correct"] == c["clip_vote_correct"], label
    # EVAL.md's verdict on the issue's target is the recomputed one.
    text = (MODEL / "EVAL.md").read_text()
    for label in ("walk", "dance"):
        verdict = "meets" if got["per_class"][label]["window_accuracy"] >= 0.8 else "misses"
        assert f"{label} {100 * claim['per_class'][label]['window_accuracy']:.1f} % ({verdict} 80 %)" in text, label


@pytest.mark.parametrize("label", [
    "walk",
    pytest.param("dance", marks=pytest.mark.xfail(strict=True, reason=(
        "held out, dance is 70.1 % (EVAL.md): the issue's 80 % target is not met yet; its misses go to squat, "
        "other and jump, so the generalist keeps running (predicted dance is 99 % right)"))),
])
def test_held_out_accuracy_meets_the_issue_s_target_on_the_specialist_labels(recomputed, label):
    assert recomputed["per_class"][label]["window_accuracy"] >= 0.8, (label, recomputed["per_class"][label])


def test_the_readme_s_summary_is_the_committed_evaluation():
    """The README's recogniser figures are made again here from eval.json (the table EVAL.md is
    generated from), so the summary cannot drift from the evaluation it quotes."""
    d = json.loads((MODEL / "eval.json").read_text())
    pc, lat = d["held_out"]["per_class"], d["latency"]["all"]
    want = (f"held out, walk {100 * pc['walk']['window_accuracy']:.1f} %, dance "
            f"{100 * pc['dance']['window_accuracy']:.1f} % of its 10 Hz decisions")
    readme = " ".join((REPO / "README.md").read_text().split())
    assert want in readme, want
    assert f"{100 * d['held_out']['window_accuracy']:.1f} % over all classes" in readme
    assert (f"median {lat['median_secs']:.2f} s, p90 {lat['p90_secs']:.2f} s over {lat['pairs']} stitched pairs"
            in readme)
