"""Writes the fuzz targets' seed corpus (server/fuzz/corpus/<target>/), committed: small valid
inputs of every format, made here or taken from this repository's own files (never from
../shared), so libFuzzer starts from inputs that reach deep into each parser.

    .venv/bin/python server/fuzz/seed_corpus.py

The recording seeds come from a 10-tick session of the built server ($EXBODY_BIN, default
$CARGO_TARGET_DIR/release/exbody).
"""

from __future__ import annotations

import io
import math
import os
import struct
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

FUZZ = Path(__file__).resolve().parent
REPO = FUZZ.parents[1]
CORPUS = FUZZ / "corpus"

ASF = """:version 1.10
:name test
:units
  mass 1.0
  length 1.0
  angle deg
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 0 1 0
     length 10
     axis 0 0 0 XYZ
     dof rx ry rz
     limits (-180.0 180.0)
            (-180.0 180.0)
            (-inf inf)
  end
  begin
     id 2
     name b
     direction 1 0 0
     length 10
     axis 0 0 90 XYZ
     dof rx
     limits (-180 180)
  end
:hierarchy
  begin
    root a
    a b
  end
"""

AMC = """:FULLY-SPECIFIED
:DEGREES
1
root 1 2 3 0 0 0
a 0 0 90
b 0
2
root 0 0 0 0 0 0
a 0 0 0
b 90
"""

BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT LeftUpLeg
  {
    OFFSET 10 -5 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.033333
0 90 0 0 0 0 10 0 0
1 90 0 5 0 0 20 0 0
"""

CHARACTER = """{"Skeleton": {"Joints": [
 {"ID": 0, "Name": "root", "Type": "none", "Parent": -1, "AttachX": 0, "AttachY": 0, "AttachZ": 0},
 {"ID": 1, "Name": "chest", "Type": "spherical", "Parent": 0, "AttachX": 0, "AttachY": 0.2, "AttachZ": 0},
 {"ID": 2, "Name": "right_knee", "Type": "revolute", "Parent": 0, "AttachX": 0, "AttachY": -0.4, "AttachZ": 0.1}
]}}"""

MOTION = """{"Loop": "wrap", "Frames": [
[0.5, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0],
[0.5, 1, 0.9, 2, 1, 0, 0, 0, 1, 0, 0, 0, 0.5]]}"""


def g1_csv(rows: int = 3) -> str:
    out = []
    for r in range(rows):
        v = [0.1 * r, -0.2, 0.78, 0.0, 0.0, 0.0, 1.0] + [0.01 * r] * 29
        out.append(",".join(f"{x}" for x in v))
    return "\n".join(out) + "\n"


def npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def write(target: str, name: str, data: bytes) -> None:
    d = CORPUS / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def recording_seeds() -> None:
    """A real 10-tick recording: whole (mode 0), cut inside its last block (mode 0), and as
    its blocks without length and checksum (mode 1: the target frames them)."""
    exe = Path(os.environ.get("EXBODY_BIN") or Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target")) / "release/exbody")
    with tempfile.TemporaryDirectory() as tmp:
        subprocess.run([str(exe), "serve", "--no-viewer", "--fast", "--duration-secs", "0.2", "--recordings-dir", tmp],
                       check=True, capture_output=True, timeout=120)
        (rec,) = Path(tmp).glob("*.exrec")
        raw = rec.read_bytes()
    magic = b"EXREC\0v1"
    assert raw.startswith(magic), "not a recording"
    blocks, pos = bytearray(), len(magic)
    while pos < len(raw):
        kind, length = raw[pos], struct.unpack_from("<I", raw, pos + 1)[0]
        blocks += bytes([kind]) + struct.pack("<I", length) + raw[pos + 9:pos + 9 + length]
        pos += 9 + length
    write("recording", "whole", b"\x00" + raw)
    write("recording", "cut", b"\x00" + raw[:len(raw) - 40])
    write("recording", "blocks", b"\x01" + bytes(blocks))


def main() -> int:
    # wire: the Rust samples' encodings (tests/golden/schema_rust.txt).
    for i, line in enumerate((REPO / "tests/golden/schema_rust.txt").read_text().splitlines()):
        kind, hexed = line.split(" ", 1)
        write("wire", f"{i:02d}_{kind}", bytes.fromhex(hexed))
    # text importers: the first byte picks the importer; NUL splits skeleton and motion.
    write("text_importers", "bvh", b"\x00" + BVH.encode())
    write("text_importers", "cmu", b"\x01" + ASF.encode() + b"\x00" + AMC.encode())
    write("text_importers", "deepmimic", b"\x02" + CHARACTER.encode() + b"\x00" + MOTION.encode())
    write("text_importers", "g1_csv", b"\x03" + g1_csv().encode())
    # npz importers: a G1 npz and SMPL-style ones.
    n = 4
    write("npz_importers", "g1", npz(joint_pos=np.zeros((n, 29)), root_pos=np.tile([0, 0, 0.78], (n, 1)),
                                      root_rot=np.tile([0, 0, 0, 1.0], (n, 1)), fps=np.array(30.0)))
    write("npz_importers", "amass", npz(poses=np.zeros((n, 156)), trans=np.zeros((n, 3)), betas=np.zeros(16),
                                         gender=np.array("neutral"), mocap_framerate=np.array(30.0)))
    write("npz_importers", "hybrik", npz(pred_xyz_24_struct=np.zeros((n, 24, 3)), fps=np.array(30.0)))
    # library: a synthetic three-frame clip in the motion library's format (format 1).
    import cbor2
    frames = bytearray()
    for k in range(3):
        x = np.zeros(72, dtype="<f4")
        x[2], x[3], x[7] = 0.78, 1.0, 0.1 * k  # root height, identity quaternion, a joint
        frames += x.tobytes() + bytes([3])
    clip = {"magic": "exbody-motion-clip", "format": 1, "name": "seed", "label": "walk", "source_file": "seed",
            "source_fps": 50.0, "fps": 50.0, "retarget_version": 4, "num_frames": 3,
            "frame_layout": "f32le root_pos_m[3] root_quat_wxyz[4] joint_pos_rad[23] keypoints_local_m[12][3] "
                            "root_lin_vel_local_mps[3] root_ang_vel_local_radps[3]; u8 contact(1=left,2=right)",
            "frames": bytes(frames)}
    write("library", "seed.exmotion", cbor2.dumps(clip))
    # manifests: the first byte picks the parser.
    write("manifests", "policy", b"\x00" + (REPO / "policies/exbody2_generalist.toml").read_bytes())
    write("manifests", "policy_nan", b"\x00" + (REPO / "policies/test_models/nan_policy.toml").read_bytes())
    write("manifests", "registry", b"\x01" + (REPO / "policies/registry.toml").read_bytes())
    write("manifests", "recogniser", b"\x02" + (REPO / "policies/recogniser/recogniser.toml").read_bytes())
    write("manifests", "twin", b"\x03" + (REPO / "server/config/g1_twin.toml").read_bytes())
    recording_seeds()
    print(f"seed corpus in {CORPUS}: " + ", ".join(f"{d.name} {len(list(d.iterdir()))}" for d in sorted(CORPUS.iterdir())))
    return 0


if __name__ == "__main__":
    sys.exit(main())
