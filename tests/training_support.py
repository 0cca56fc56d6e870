"""What the training tests share: the training venv's python, the exbody binary run, and the
skip-or-fail rule for prerequisites that are not files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_e2e_serve import exbody_bin  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
TRAINING = REPO / "policies" / "training"


def missing_prerequisite(msg: str) -> None:
    """`require`'s rule for things that are not files (the training venv): skip, or fail under
    EXBODY_REQUIRE_SHARED=1."""
    if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
        pytest.fail(msg)
    pytest.skip(msg)


def run_bin(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    p = subprocess.run([str(exbody_bin()), *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)
    assert p.returncode == 0, f"exbody {' '.join(args)}\n{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    return p


def train_env() -> dict:
    """One thread per library: the smoke runs share two cores with the rest of the suite."""
    return {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def training_python() -> Path:
    """The training venv's python (EXBODY_TRAIN_PYTHON, or made by setup_venv.sh)."""
    env_py = os.environ.get("EXBODY_TRAIN_PYTHON")
    if env_py:
        return Path(env_py)
    timeout = float(os.environ.get("EXBODY_TRAIN_VENV_TIMEOUT", "120"))
    try:
        p = subprocess.run(["bash", str(TRAINING / "setup_venv.sh")], capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        missing_prerequisite(f"the training venv was not made within {timeout:.0f} s (policies/training/setup_venv.sh; "
                             "EXBODY_TRAIN_VENV_TIMEOUT gives it longer)")
    if p.returncode != 0:
        missing_prerequisite(f"policies/training/setup_venv.sh failed: {p.stderr[-2000:]}")
    py = Path(p.stdout.strip().splitlines()[-1])
    assert py.is_file(), p.stdout
    return py
