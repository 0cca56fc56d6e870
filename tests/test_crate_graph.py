"""The crate graph stays as ARCHITECTURE.md draws it: the core crates do no I/O, so none of
them may depend (directly or through another crate) on zenoh, rerun or the ONNX runtime except
where the table below allows; only the `exbody` binary crate holds the I/O stacks.

Read from `cargo metadata` (normal dependencies, this platform), not from the manifests' text,
so a dependency that comes in through another crate counts too.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]

# Packages each workspace crate must not reach. The physics engine (rapier3d) is the twin's
# alone: controllers, the policy runtime and the retargeter share `exbody-control` (config,
# G1 model, kinematics, sensors, the `Controller` trait), which does not build it.
IO_STACKS = {"zenoh", "rerun", "re_sdk", "tonic", "tokio"}
FORBIDDEN = {
    "exbody-schema": IO_STACKS | {"rapier3d", "tract-onnx", "nalgebra"},
    "exbody-control": IO_STACKS | {"rapier3d", "rapier3d-urdf", "tract-onnx"},
    "exbody-twin": IO_STACKS | {"tract-onnx"},
    "exbody-motion": IO_STACKS | {"tract-onnx", "rapier3d", "rapier3d-urdf"},
    "exbody-policy": IO_STACKS | {"rapier3d", "rapier3d-urdf"},
    # The recording format: the loop options it records name the policy crate's selector
    # settings, so it reaches tract through it, never the physics or an I/O stack.
    "exbody-recording": IO_STACKS | {"rapier3d", "rapier3d-urdf"},
    # The fuzz targets' bodies (every decoder and importer of the core crates) and the smoke.
    "exbody-fuzz-targets": IO_STACKS | {"rapier3d", "rapier3d-urdf"},
}


def metadata() -> dict:
    target = f"{platform.machine()}-unknown-linux-gnu"
    out = subprocess.run(
        ["cargo", "metadata", "--format-version", "1", "--filter-platform", target],
        cwd=REPO, capture_output=True, text=True, timeout=600, env={**os.environ},
    )
    if out.returncode != 0 and os.environ.get("EXBODY_REQUIRE_SHARED") != "1":
        # Offline, cargo cannot fetch the manifests of other platforms' crates it resolves.
        pytest.skip(f"cargo metadata failed (offline?): {out.stderr.strip().splitlines()[-1:]}")
    assert out.returncode == 0, out.stderr[-2000:]
    return json.loads(out.stdout)


def closure(meta: dict) -> dict[str, set[str]]:
    """For each workspace crate, the names of every package it reaches by normal dependencies."""
    pkgs = {p["id"]: p["name"] for p in meta["packages"]}
    nodes = {n["id"]: n for n in meta["resolve"]["nodes"]}

    def normal(node_id: str) -> list[str]:
        return [d["pkg"] for d in nodes[node_id]["deps"] if any(k["kind"] is None for k in d["dep_kinds"])]

    out = {}
    for member in meta["workspace_members"]:
        seen: set[str] = set()
        stack = normal(member)
        while stack:
            n = stack.pop()
            if n in seen:
                continue
            seen.add(n)
            stack.extend(normal(n))
        out[pkgs[member]] = {pkgs[n] for n in seen}
    return out


def test_core_crates_reach_no_io_stack():
    reach = closure(metadata())
    assert set(FORBIDDEN) | {"exbody"} == set(reach), sorted(reach)
    for crate, banned in FORBIDDEN.items():
        bad = sorted(reach[crate] & banned)
        assert not bad, f"{crate} depends on {bad} (ARCHITECTURE.md: the core crates do no I/O)"
    # And the binary crate is where the stacks are.
    assert {"zenoh", "rerun", "tract-onnx", "rapier3d"} <= reach["exbody"]
    # The twin is where the physics engine is, and nothing but the twin and the binary has it.
    assert "rapier3d" in reach["exbody-twin"]
    assert {c for c, r in reach.items() if "rapier3d" in r} == {"exbody-twin", "exbody"}, reach
