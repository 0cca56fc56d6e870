#!/usr/bin/env python3
"""The golden action of `server/policy/src/tests.rs`
`isaaclab_velocity_policy_from_shared_builds_the_hand_computed_obs_and_acts`, made
independently of the Rust runtime: the ONNX file read with the `onnx` package, its graph
(Gemm and Elu only; anything else is refused) evaluated in numpy on the test's hand-made
observation (480 values: 5 steps of history of gravity (0, 0, -1), command vx 0.5, the left
knee 0.1 rad above its default, everything else 0).

    python tests/golden/isaaclab_velocity_action.py [policy.onnx]   # prints the 29 values
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

DEFAULT_ONNX = Path(__file__).resolve().parents[3] / "shared" / "data" / "policies" / "unitree_rl_lab_g1_29dof_velocity" / "policy.onnx"


def observation() -> np.ndarray:
    obs = np.zeros(480)
    for k in range(5):
        obs[15 + 3 * k + 2] = -1.0  # projected gravity z
        obs[30 + 3 * k] = 0.5  # command vx
        obs[45 + 29 * k + 9] = 0.1  # joint 9 (left knee) 0.1 rad above default
    return obs


def forward(path: Path, obs: np.ndarray) -> np.ndarray:
    import onnx
    from onnx import numpy_helper

    model = onnx.load(str(path))
    g = model.graph
    values = {t.name: numpy_helper.to_array(t).astype(np.float64) for t in g.initializer}
    values[g.input[0].name] = obs.reshape(1, -1)
    for n in g.node:
        attrs = {a.name: onnx.helper.get_attribute_value(a) for a in n.attribute}
        if n.op_type == "Gemm":
            a, b = values[n.input[0]], values[n.input[1]]
            if attrs.get("transA", 0):
                a = a.T
            if attrs.get("transB", 0):
                b = b.T
            y = attrs.get("alpha", 1.0) * a @ b
            if len(n.input) > 2:
                y = y + attrs.get("beta", 1.0) * values[n.input[2]]
        elif n.op_type == "Elu":
            x = values[n.input[0]]
            y = np.where(x > 0, x, attrs.get("alpha", 1.0) * np.expm1(x))
        else:
            raise SystemExit(f"op {n.op_type} is not implemented here")
        values[n.output[0]] = y
    return values[g.output[0].name].reshape(-1)


def main(argv: list[str]) -> int:
    path = Path(argv[0]) if argv else DEFAULT_ONNX
    for v in forward(path, observation()):
        print(f"{v:.7f}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
