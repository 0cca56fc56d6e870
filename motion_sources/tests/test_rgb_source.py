"""Unit tests of the RGB source's parts that need no estimator: the One-Euro filter, the
mediapipe -> SMPL-24 map and its axes, and the pipeline's rules (nothing published without a
person, for non-finite landmarks or a frozen camera). Run in the project venv (numpy 2); the
same code runs in the pose venv (numpy < 2) under tests/test_e2e_rgb.py."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rgb"))

import exbody_msgs as M  # noqa: E402
import rgb_source as R  # noqa: E402
from human_pose_source import REST_REL, camera_from_world, frontal_dir  # noqa: E402
from one_euro import OneEuroFilter  # noqa: E402

J = R.J

# ---------------------------------------------------------------------------------------------
# One-Euro
# ---------------------------------------------------------------------------------------------


def test_one_euro_passes_a_constant_and_the_first_sample():
    f = OneEuroFilter()
    x = np.array([[1.0, -2.0, 3.0]])
    for k in range(20):
        np.testing.assert_allclose(f(x, k / 30), x)


def test_one_euro_smooths_noise_and_follows_a_step():
    rng = np.random.default_rng(0)
    f = OneEuroFilter(min_cutoff_hz=1.0, beta=0.0)
    raw = 0.01 * rng.standard_normal(300)
    out = np.array([f(np.array([v]), k / 30)[0] for k, v in enumerate(raw)])
    assert out[30:].std() < 0.5 * raw[30:].std()
    # A step of 1: between, then converged (a 1 Hz first-order low-pass at 30 Hz).
    f = OneEuroFilter(min_cutoff_hz=1.0, beta=0.0)
    ys = [f(np.array([0.0 if k == 0 else 1.0]), k / 30)[0] for k in range(90)]
    assert 0.0 < ys[1] < 0.5 and ys[-1] > 0.99
    # The speed term: with beta the same step is followed faster.
    g = OneEuroFilter(min_cutoff_hz=1.0, beta=5.0)
    zs = [g(np.array([0.0 if k == 0 else 1.0]), k / 30)[0] for k in range(5)]
    assert zs[3] > ys[3]


def test_one_euro_ignores_old_time_and_resets():
    f = OneEuroFilter()
    f(np.zeros(2), 1.0)
    a = f(np.ones(2), 1.1)
    np.testing.assert_allclose(f(np.full(2, 9.0), 1.1), a)  # not after the last sample
    f.reset()
    np.testing.assert_allclose(f(np.full(2, 9.0), 0.5), np.full(2, 9.0))
    with pytest.raises(ValueError):
        f(np.zeros(3), 0.6)
    with pytest.raises(ValueError):
        OneEuroFilter(min_cutoff_hz=0.0)


# ---------------------------------------------------------------------------------------------
# Landmarks -> SMPL-24
# ---------------------------------------------------------------------------------------------


def person_landmarks(*, right_arm_up: bool = False) -> np.ndarray:
    """33 mediapipe world landmarks (camera axes: X right, Y down, Z away) of the rest SMPL
    person facing the camera, arms hanging, or with the right arm raised sideways 60 degrees
    above horizontal; hip-centred as mediapipe's are."""
    w = np.zeros((R.NUM_LANDMARKS, 3))
    lm = R.LM
    for side in ("left", "right"):
        for part in ("hip", "knee", "ankle", "shoulder"):
            w[lm[f"{side}_{part}"]] = REST_REL[J[f"{side}_{part}"]]
        w[lm[f"{side}_foot_index"]] = REST_REL[J[f"{side}_foot"]]
        w[lm[f"{side}_heel"]] = REST_REL[J[f"{side}_ankle"]] + [-0.05, 0.0, -0.05]
        up = side == "right" and right_arm_up
        d = frontal_dir(side, math.radians(60.0 if up else -85.0))
        sh = w[lm[f"{side}_shoulder"]]
        w[lm[f"{side}_elbow"]] = sh + 0.27 * d
        w[lm[f"{side}_wrist"]] = sh + 0.52 * d
        for k in ("index", "pinky", "thumb"):
            w[lm[f"{side}_{k}"]] = sh + 0.60 * d
        w[lm[f"{side}_ear"]] = REST_REL[J["head"]] + [0.0, 0.07 if side == "left" else -0.07, 0.0]
        for n in ("eye", "eye_inner", "eye_outer"):
            w[lm[f"{side}_{n}"]] = REST_REL[J["head"]] + [0.08, 0.03 if side == "left" else -0.03, 0.03]
        w[lm[f"mouth_{side}"]] = REST_REL[J["head"]] + [0.09, 0.02 if side == "left" else -0.02, -0.04]
    w[lm["nose"]] = REST_REL[J["head"]] + [0.1, 0.0, 0.0]
    w -= 0.5 * (w[lm["left_hip"]] + w[lm["right_hip"]])
    return camera_from_world(w)


def test_the_axes_match_the_servers_world_from_camera():
    # rot::world_from_camera (x, y, z) -> (-z, x, -y); human_pose_source.camera_from_world inverts it.
    v = np.array([1.0, 2.0, 3.0])
    np.testing.assert_allclose(R.world_from_mediapipe(v), [-3.0, 1.0, -2.0])
    np.testing.assert_allclose(R.world_from_mediapipe(camera_from_world(v)), v)


def test_a_raised_right_arm_is_the_smpl_right_arm_raised_in_the_world_frame():
    lm = person_landmarks(right_arm_up=True)
    # In the camera's axes the person's right hand is on the image's left (-X) and up (-Y).
    assert lm[R.LM["right_wrist"], 0] < lm[R.LM["right_shoulder"], 0] and lm[R.LM["right_wrist"], 1] < -0.5
    body = R.smpl_from_landmarks(R.world_from_mediapipe(lm), np.ones(R.NUM_LANDMARKS))
    p = body.joints_m
    rs, rw, ls, lw = (p[J[n]] for n in ("right_shoulder", "right_wrist", "left_shoulder", "left_wrist"))
    assert rw[2] > rs[2] + 0.3, (rs, rw)  # up (Z)
    assert rw[1] < rs[1] - 0.1  # out to the person's right (-Y)
    assert lw[2] < ls[2] - 0.4  # the left arm hangs
    assert p[J["left_hip"], 1] > 0 > p[J["right_hip"], 1]  # left is +Y
    assert p[J["head"], 2] > p[J["neck"], 2] > p[J["spine3"], 2] > 0.0  # Z up
    assert p[J["left_foot"], 0] > p[J["left_ankle"], 0]  # toes forward (+X): facing +X


def test_the_rest_person_maps_back_to_the_rest_trunk_and_stands_on_the_floor():
    body = R.smpl_from_landmarks(R.world_from_mediapipe(person_landmarks()), np.ones(R.NUM_LANDMARKS))
    rest = REST_REL - REST_REL[J["pelvis"]]
    for n in R.TRUNK_JOINTS + ("left_hip", "right_knee", "left_shoulder", "right_ankle", "left_foot"):
        np.testing.assert_allclose(body.joints_m[J[n]], rest[J[n]], atol=1e-9, err_msg=n)
    np.testing.assert_allclose(body.joints_m[J["pelvis"]], 0.0)
    np.testing.assert_allclose(body.root_pos_m, [0.0, 0.0, R.PELVIS_HEIGHT_M], atol=1e-9)
    np.testing.assert_allclose(body.confidence, 1.0)


def test_confidence_is_the_least_visibility_and_unseen_feet_give_the_standing_height():
    lm = R.world_from_mediapipe(person_landmarks())
    vis = np.ones(R.NUM_LANDMARKS)
    vis[R.LM["left_pinky"]] = 0.2
    vis[R.LM["left_foot_index"]] = 0.1
    lm[R.LM["left_foot_index"], 2] -= 0.5  # a hallucinated foot out of the image
    body = R.smpl_from_landmarks(lm, vis)
    assert body.confidence[J["left_hand"]] == pytest.approx(0.2)
    assert body.confidence[J["left_foot"]] == pytest.approx(0.1)
    assert body.confidence[J["left_wrist"]] == 1.0
    assert body.root_pos_m[2] == pytest.approx(R.PELVIS_HEIGHT_M)


def test_non_finite_or_degenerate_landmarks_give_no_body():
    lm = R.world_from_mediapipe(person_landmarks())
    bad = lm.copy()
    bad[R.LM["left_knee"], 1] = math.nan
    assert R.smpl_from_landmarks(bad, np.ones(R.NUM_LANDMARKS)) is None
    assert R.smpl_from_landmarks(np.zeros_like(lm), np.ones(R.NUM_LANDMARKS)) is None
    assert R.smpl_from_landmarks(lm[:20], np.ones(20)) is None


# ---------------------------------------------------------------------------------------------
# The pipeline
# ---------------------------------------------------------------------------------------------


class FakeEstimator:
    def __init__(self, results):
        self.results = list(results)

    def __call__(self, rgb):
        return self.results.pop(0)


def landmarks(world=None) -> R.Landmarks:
    world = person_landmarks() if world is None else world
    return R.Landmarks(world=world, visibility=np.ones(R.NUM_LANDMARKS), image_xy=np.full((R.NUM_LANDMARKS, 2), 0.5))


def image(k: int) -> np.ndarray:
    return np.full((8, 8, 3), k, dtype=np.uint8)


def test_the_pipeline_publishes_people_only():
    nan = person_landmarks()
    nan[3, 0] = math.nan
    out: list[bytes] = []
    est = FakeEstimator([landmarks(), None, R.Landmarks(world=nan, visibility=np.ones(33), image_xy=np.zeros((33, 2))),
                         landmarks(), landmarks()])
    p = R.Pipeline(source="rgb", label="wave", estimator=est, publish=out.append)
    replies = [p.process(image(k), 100.0 + k / 10, 0.0) for k in range(4)]
    assert [r["state"] for r in replies] == ["tracking", "no_person", "no_person", "tracking"]
    assert len(replies[0]["landmarks"]) == 33 and replies[1]["landmarks"] == []
    assert len(out) == 2
    frames = [M.decode(b, M.HumanPoseFrame) for b in out]
    assert [f.seq for f in frames] == [0, 1]
    assert [f.capture_stamp_secs for f in frames] == [100.0, 100.3]
    assert all(f.source == "rgb" and f.label == "wave" and not f.camera_frame and len(f.confidence) == 24
               for f in frames)
    assert p.stats.drops["no_person"] == 1 and p.stats.drops["nan"] == 1
    # The same image again: a frozen camera, nothing published, the estimator not even run.
    r = [p.process(image(3), 200.0 + k, 0.0) for k in range(3)]
    assert len(out) == 2 and r[-1]["state"] == "frozen" and p.stats.drops["frozen"] == 3
    p.process(image(4), 300.0, 0.0)
    assert len(out) == 3 and p.state == "tracking"
    line = p.health()
    assert "state=tracking" in line and "published=3" in line and "frozen=3" in line, line
    # The same report as a SourceHealth for the bus (what the viewers show).
    h = p.last_health
    M.validate(h)
    assert (h.source, h.state, h.drops) == ("rgb", "tracking", 5) and "frozen 3" in h.detail
