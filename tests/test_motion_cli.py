"""`exbody motion` end to end with the real binary on the shared mocap data:

- import 3 CMU clips and a DeepMimic clip (summary per file);
- retarget them into a tmp folder, then again: the second run comes from the cache;
- inspect one with --rrd, verified by the rerun CLI;
- a truncated AMC fails with a non-zero exit and an error naming the file and line.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
MOCAP = SHARED / "data" / "mocap"
CMU_CLIPS = ["amc/02/02_01.amc", "amc/02/02_03.amc", "amc/16/16_15.amc"]
DM_CLIP = "humanoid3d_walk.txt"


sys.path.insert(0, str(REPO / "tests"))
from test_e2e_serve import exbody_bin  # noqa: E402


def run(*args: str, timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run([str(exbody_bin()), *args], capture_output=True, text=True, timeout=timeout, cwd=REPO)


@pytest.fixture(scope="module")
def clips() -> list[Path]:
    paths = [MOCAP / "cmu" / c for c in CMU_CLIPS] + [MOCAP / "deepmimic" / DM_CLIP]
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        msg = f"../shared not found: {', '.join(missing)}"
        if os.environ.get("EXBODY_REQUIRE_SHARED") == "1":
            pytest.fail(msg)
        pytest.skip(msg)
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")
    return paths


def test_import(clips: list[Path]) -> None:
    r = run("motion", "import", *map(str, clips))
    assert r.returncode == 0, r.stderr
    lines = [l for l in r.stdout.splitlines() if "frames" in l]
    assert len(lines) == 4, r.stdout
    for p, line in zip(clips, lines):
        assert str(p) in line
    assert "format cmu" in lines[0] and "label walk (from clips.csv)" in lines[0], lines[0]
    assert "(guessed from the file name)" in lines[3], lines[3]
    assert "format deepmimic" in lines[3], lines[3]
    for line in lines:
        m = re.search(r"(\d+) frames, ([\d.]+) fps", line)
        assert m and int(m.group(1)) > 0 and float(m.group(2)) > 0, line


def test_retarget_then_cache(clips: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "lib"
    cache = tmp_path / "cache"
    args = ("motion", "retarget", *map(str, clips), "-o", str(out), "--cache-dir", str(cache))
    first = run(*args)
    assert first.returncode == 0, first.stdout + first.stderr
    names = ["02_01", "02_03", "16_15", "humanoid3d_walk"]
    for n in names:
        f = out / f"{n}.exmotion"
        assert f.exists() and f.stat().st_size > 1000, f
    assert "cached" not in first.stdout.replace("0 cached", ""), first.stdout
    assert "| **total** (4 clips, 0 cached)" in first.stdout, first.stdout
    assert len(list(cache.glob("*.exmotion"))) == 4

    mtimes = {n: (out / f"{n}.exmotion").read_bytes() for n in names}
    second = run(*args)
    assert second.returncode == 0, second.stdout + second.stderr
    assert "cached" in second.stdout
    assert "| **total** (4 clips, 4 cached)" in second.stdout, second.stdout
    for n in names:
        assert (out / f"{n}.exmotion").read_bytes() == mtimes[n]


def test_inspect_rrd(clips: list[Path], tmp_path: Path) -> None:
    rrd = tmp_path / "inspect.rrd"
    r = run("motion", "inspect", str(clips[0]), "--rrd", str(rrd))
    assert r.returncode == 0, r.stdout + r.stderr
    assert rrd.exists() and rrd.stat().st_size > 10_000
    rerun = Path(sys.executable).parent / "rerun"
    if not rerun.exists():
        pytest.fail(f"rerun CLI not found at {rerun}")
    v = subprocess.run([str(rerun), "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=300)
    assert v.returncode == 0, v.stdout + v.stderr


def test_truncated_amc_fails(clips: list[Path], tmp_path: Path) -> None:
    src = clips[0]
    lines = src.read_text().splitlines(keepends=True)
    bad = tmp_path / "02_99.amc"
    # Cut mid-frame: keep the header and some frames, end on half a bone line.
    cut = lines[: len(lines) // 2]
    cut[-1] = cut[-1].split()[0] + "\n"
    bad.write_text("".join(cut))
    (tmp_path / "02.asf").write_bytes((src.parent / "02.asf").read_bytes())
    r = run("motion", "import", str(clips[1]), str(bad))
    assert r.returncode != 0
    assert str(clips[1]) in r.stdout, "the good file is still reported"
    m = re.search(re.escape(str(bad)) + r" line (\d+)", r.stderr)
    assert m, r.stderr


def test_a_renamed_copy_hits_the_cache_under_its_own_name_and_label(clips: list[Path], tmp_path: Path) -> None:
    """The cache is keyed by the input's bytes: a renamed copy of a walk (no clips.csv beside it)
    comes from the cache but keeps its own name and label, not the original's."""
    import shutil

    import cbor2

    cache = tmp_path / "cache"
    walk = clips[0]  # CMU 02_01, labelled walk by the clips.csv above it
    first = run("motion", "retarget", str(walk), "-o", str(tmp_path / "a"), "--cache-dir", str(cache))
    assert first.returncode == 0, first.stdout + first.stderr
    copy_dir = tmp_path / "renamed"
    copy_dir.mkdir()
    shutil.copy(walk, copy_dir / "clip_0001.amc")
    shutil.copy(walk.parent / "02.asf", copy_dir / "02.asf")
    second = run("motion", "retarget", str(copy_dir / "clip_0001.amc"), "-o", str(tmp_path / "b"), "--cache-dir", str(cache))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "| **total** (1 clips, 1 cached)" in second.stdout, second.stdout
    head = cbor2.loads((tmp_path / "b" / "clip_0001.exmotion").read_bytes())
    assert head["name"] == "clip_0001", head["name"]
    assert head["label"] == "other", head["label"]  # the file-name rule: no clips.csv beside the copy
    assert head["source_file"].endswith("clip_0001.amc"), head["source_file"]


def test_labels_flag_errors_are_clear(clips: list[Path], tmp_path: Path) -> None:
    missing = run("motion", "import", str(clips[0]), "--labels", str(tmp_path / "nope.csv"))
    assert missing.returncode != 0 and "nope.csv" in missing.stderr, missing.stderr
    dm = run("motion", "import", str(clips[3]), "--labels", str(tmp_path / "nope.csv"))
    assert dm.returncode != 0 and "CMU clips only" in dm.stderr, dm.stderr


TWO_LEGS = REPO / "server" / "motion" / "tests" / "data" / "two_legs.bvh"
CANON = ["pelvis", "spine", "chest", "neck", "head", "left_hip", "left_knee", "left_ankle", "left_foot",
         "right_hip", "right_knee", "right_ankle", "right_foot", "left_shoulder", "left_elbow", "left_wrist",
         "right_shoulder", "right_elbow", "right_wrist"]


def test_export_human_writes_the_canonical_joints(clips: list[Path], tmp_path: Path) -> None:
    import json
    r = run("motion", "export-human", str(clips[0]), str(clips[3]), "--out", str(tmp_path / "h"))
    assert r.returncode == 0, r.stderr
    cmu = json.loads((tmp_path / "h" / "02_01.human.json").read_text())
    dm = json.loads((tmp_path / "h" / "humanoid3d_walk.human.json").read_text())
    imported = run("motion", "import", str(clips[0]))
    frames = int(re.search(r"(\d+) frames", imported.stdout).group(1))
    assert cmu["joints"] == CANON and len(cmu["positions_m"]) == frames and cmu["fps"] == 120.0
    assert cmu["label"] == "walk" and cmu["format"] == "cmu"
    assert all(p is not None and len(p) == 3 for row in cmu["positions_m"] for p in row)
    start, end = cmu["positions_m"][0][0], cmu["positions_m"][-1][0]
    assert ((end[0] - start[0]) ** 2 + (end[1] - start[1]) ** 2) ** 0.5 > 1.0, "a walk travels"
    assert 0.7 < start[2] < 1.2, f"pelvis height {start[2]} m: metres, Z up"
    missing = {CANON[j] for j, p in enumerate(dm["positions_m"][0]) if p is None}
    assert missing == {"spine", "head", "left_foot", "right_foot"}, missing
    # A robot-space clip has no human joints: refused by name, the others still written.
    run("motion", "retarget", str(clips[0]), "--out", str(tmp_path / "lib"))
    bad = run("motion", "export-human", str(tmp_path / "lib" / "02_01.exmotion"), str(clips[3]),
              "--out", str(tmp_path / "h2"))
    assert bad.returncode != 0 and "robot-space" in bad.stderr and "1 of 2" in bad.stderr, bad.stderr
    assert (tmp_path / "h2" / "humanoid3d_walk.human.json").exists()


def test_bvh_units_and_up_axis_are_said_when_guessed_and_can_be_set(tmp_path: Path) -> None:
    import json
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")
    guessed = run("motion", "export-human", str(TWO_LEGS), "--out", str(tmp_path / "g"))
    assert guessed.returncode == 0, guessed.stderr
    assert "guessed units Centimetres (--units to set), up axis Y (--up-axis to set)" in guessed.stderr, guessed.stderr
    told = run("motion", "export-human", str(TWO_LEGS), "--units", "m", "--up-axis", "y", "--out", str(tmp_path / "m"))
    assert told.returncode == 0 and "guessed" not in told.stderr, told.stderr
    hip = lambda d: json.loads((tmp_path / d / "two_legs.human.json").read_text())["positions_m"][0][CANON.index("left_hip")]
    assert abs(hip("m")[2] - 100 * hip("g")[2]) < 1e-9, (hip("m"), hip("g"))
    # The flags belong to BVH: a CMU clip states its own units (refused before it is read).
    amc = tmp_path / "clip.amc"
    amc.write_text(":FULLY-SPECIFIED\n")
    r = run("motion", "import", str(amc), "--units", "cm")
    assert r.returncode != 0 and "apply to BVH files" in r.stderr, r.stderr


def test_printing_into_a_closed_pipe_ends_quietly(tmp_path: Path) -> None:
    """`exbody motion import ... | head -1`: no panic, the process ends on SIGPIPE as `ls` does."""
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")
    files = [str(TWO_LEGS)] * 3000
    p = subprocess.Popen([str(exbody_bin()), "motion", "import", *files], stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, cwd=REPO)
    first = p.stdout.readline()
    p.stdout.close()
    _, err = p.communicate(timeout=60)
    assert b"two_legs.bvh: format bvh" in first, first
    assert b"panicked" not in err, err.decode(errors="replace")[-2000:]
    assert p.returncode in (-13, 0), (p.returncode, err.decode(errors="replace")[-500:])


def test_an_implausible_root_position_is_refused_at_import(tmp_path: Path) -> None:
    """A root at 1e30 (a corrupt number, or wrong units) is refused by the importer, naming the
    frame and joint, not later by a field deep in the retargeter."""
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")
    lines = TWO_LEGS.read_text().rstrip("\n").split("\n")
    values = lines[-1].split()
    values[0] = "1e30"
    bad = tmp_path / "huge.bvh"
    bad.write_text("\n".join(lines[:-1] + [" ".join(values)]) + "\n")
    r = run("motion", "import", str(bad))
    assert r.returncode != 0, r.stdout
    assert "frame 1: joint `Hips`" in r.stderr and "not a plausible position" in r.stderr, r.stderr


def test_a_json_that_is_not_a_deepmimic_motion_is_not_taken_for_one(tmp_path: Path) -> None:
    if not exbody_bin().exists():
        pytest.fail(f"exbody binary not found at {exbody_bin()} (build it or set EXBODY_BIN)")
    ann = tmp_path / "annotations.json"
    ann.write_text('{"annotations": [{"t": 1.0, "label": "wave"}]}')
    r = run("motion", "import", str(ann))
    assert r.returncode != 0 and "not a DeepMimic motion" in r.stderr and "character" not in r.stderr, r.stderr
