"""Golden values in the Rust tests are reproduced by their committed scripts (independent
implementations), so a golden constant is never just what the code under test once printed.

- the Isaac Lab velocity policy's action on a hand-made observation
  (`tests/golden/isaaclab_velocity_action.py`: the ONNX read by the `onnx` package, evaluated in
  numpy) equals the `GOLDEN` array of `server/policy/src/tests.rs` within 1e-6;
- the same policy's observation after two steps (`tests/golden/isaaclab_velocity_obs.py`: the
  layout read from the policy's `deploy.yaml` and the URDF's joint order, in numpy) equals the
  committed `tests/golden/isaaclab_velocity_obs.json` the Rust test compares against.
"""

from __future__ import annotations

import os
import re
import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "golden"))

import isaaclab_velocity_action as golden  # noqa: E402
import isaaclab_velocity_obs as golden_obs  # noqa: E402


def rust_constant(name: str, path: Path) -> np.ndarray:
    text = path.read_text()
    m = re.search(rf"const {name}: \[f64; (\d+)\] = \[(.*?)\];", text, re.S)
    assert m, f"no const {name} in {path}"
    values = [float(v) for v in m.group(2).replace("\n", " ").split(",") if v.strip()]
    assert len(values) == int(m.group(1))
    return np.array(values)


def needs_shared(path: Path) -> None:
    """Skip (with the path) without ../shared; fail where it is required (CI)."""
    if not path.exists():
        msg = f"{path} not found (../shared)"
        if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)


def test_isaaclab_velocity_golden_action_is_reproduced():
    needs_shared(golden.DEFAULT_ONNX)
    ours = golden.forward(golden.DEFAULT_ONNX, golden.observation())
    rust = rust_constant("GOLDEN", REPO / "server" / "policy" / "src" / "tests.rs")
    assert ours.shape == rust.shape == (29,)
    worst = float(np.abs(ours - rust).max())
    assert worst < 1e-6, f"numpy {ours} vs the Rust test's golden {rust}: max diff {worst}"
    # The comparison can fail: a different observation gives a different action.
    other = golden.observation()
    other[30] = 0.0
    assert np.abs(golden.forward(golden.DEFAULT_ONNX, other) - rust).max() > 1e-3


def test_isaaclab_velocity_golden_observation_is_reproduced():
    needs_shared(golden_obs.DEFAULT_DEPLOY)
    import json

    ours = golden_obs.observation(golden_obs.DEFAULT_DEPLOY)
    committed = np.array(json.loads(golden_obs.OUT.read_text())["obs"])
    assert ours.shape == committed.shape == (480,)
    worst = float(np.abs(ours - committed).max())
    assert worst < 1e-8, f"the script no longer makes the committed observation: max diff {worst}"
    # It can fail: the deploy file's joint order reversed gives another observation.
    text = golden_obs.DEFAULT_DEPLOY.read_text()
    ids, _ = golden_obs.flow_list(text, "joint_ids_map")
    import re
    swapped = re.sub(r"joint_ids_map:\s*\[.*?\]", "joint_ids_map: [" + ", ".join(str(int(i)) for i in reversed(ids)) + "]",
                     text, count=1, flags=re.S)
    tmp = Path(os.environ.get("TMPDIR", "/tmp")) / f"deploy_swapped_{os.getpid()}.yaml"
    tmp.write_text(swapped)
    try:
        assert np.abs(golden_obs.observation(tmp) - committed).max() > 1e-3
    finally:
        tmp.unlink()
