"""hybrik_source.py on small synthetic HybrIK outputs: the frames it would send (camera axes,
pelvis-relative, transl as the root) and clear errors for malformed files."""

from __future__ import annotations

import pickle
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "rgb"))

import exbody_msgs as M  # noqa: E402
import hybrik_source as H  # noqa: E402
from human_pose_source import camera_from_world, pose_at  # noqa: E402


def wave_camera(n: int, joints: int = 29) -> tuple[np.ndarray, np.ndarray]:
    """n frames of the synthetic wave in HybrIK's camera frame: (N x joints x 3, N x 3 transl)."""
    xyz = np.zeros((n, joints, 3))
    transl = np.zeros((n, 3))
    for k in range(n):
        _, p = pose_at("wave", k / 30)
        xyz[k, :24] = camera_from_world(p) + 0.01  # not quite pelvis-relative: the source fixes it
        transl[k] = [0.1, 0.2, 3.5]
    xyz[:, 24:] = 0.3
    return xyz, transl


def test_an_npz_with_pred_xyz_29_is_sent_pelvis_relative_in_camera_axes(tmp_path, capsys):
    xyz, transl = wave_camera(5)
    f = tmp_path / "res.npz"
    np.savez(f, pred_xyz_29=xyz, transl=transl)
    joints, tr, key = H.load(f)
    assert key == "pred_xyz_29" and joints.shape == (5, 24, 3) and tr.shape == (5, 3)
    np.testing.assert_allclose(joints[:, 0], 0.0)
    np.testing.assert_allclose(joints[2], xyz[2, :24] - xyz[2, 0])
    assert H.main([str(f), "--dump", "3", "--source", "cam", "--fps", "10"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert len(lines) == 3
    m = H.make_frame(joints[1], tr[1], source="cam", seq=1, stamp=0.1, label=None)
    M.validate(m)
    assert m.camera_frame and m.root_pos_m == [0.1, 0.2, 3.5]
    assert M.decode(M.encode(m), M.HumanPoseFrame) == m


def test_a_pickle_of_per_frame_arrays_with_pred_xyz_24_struct(tmp_path):
    xyz, transl = wave_camera(4, joints=24)
    f = tmp_path / "res.pk"
    # HybrIK's demo appends one (1, J, 3) array per frame; the struct joints win over xyz_29.
    with open(f, "wb") as fh:
        pickle.dump({"pred_xyz_24_struct": [x[None] for x in xyz], "pred_xyz_29": [np.zeros((1, 29, 3))] * 4,
                     "transl": [t[None] for t in transl]}, fh)
    joints, tr, key = H.load(f)
    assert key == "pred_xyz_24_struct" and joints.shape == (4, 24, 3)
    np.testing.assert_allclose(joints[3], xyz[3] - xyz[3, 0])


@pytest.mark.parametrize("content, message", [
    (None, "no such file"),
    (b"not a pickle", "cannot be read as a pickle"),
    ({"transl": np.zeros((3, 3))}, "neither pred_xyz_24_struct nor pred_xyz_29"),
    ({"pred_xyz_29": np.zeros((3, 29, 3))}, "no `transl`"),
    ({"pred_xyz_29": np.zeros((3, 17, 3)), "transl": np.zeros((3, 3))}, "expected N x 24 x 3"),
    ({"pred_xyz_29": np.zeros((3, 29, 3)), "transl": np.zeros((2, 3))}, "3 frames of `pred_xyz_29` but 2 of `transl`"),
    ({"pred_xyz_29": [np.zeros((29, 3)), np.zeros((24, 3))], "transl": np.zeros((2, 3))}, "not a numeric array"),
    ([1, 2, 3], "holds a list"),
])
def test_malformed_files_exit_2_with_a_clear_message(tmp_path, capsys, content, message):
    f = tmp_path / "bad.pkl"
    if isinstance(content, bytes):
        f.write_bytes(content)
    elif content is not None:
        with open(f, "wb") as fh:
            pickle.dump(content, fh)
    assert H.main([str(f), "--dump", "1"]) == 2
    err = capsys.readouterr().err
    assert "hybrik_source: error:" in err and message in err, err
