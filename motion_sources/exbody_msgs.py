"""Python mirror of the exbody wire schema (``server/schema/src/*.rs``).

Every message on the bus is a CBOR array ``[schema_version, kind, body]``: ``kind`` names
the message type and ``body`` is a CBOR map of its fields (the Rust struct field names).
``Option`` fields are CBOR null when absent, fixed arrays ``[f64; N]`` are CBOR arrays,
a ``Vec`` of structs (``MotionFrame.lookahead``) is a CBOR array of maps,
``Control.command`` is tagged by ``op`` (``{"op": "select_source", "name": "cam0"}``,
``{"op": "pause"}``). Every field is written; on decoding, a missing ``Option`` is None and a
missing field added later with a serde default (``MotionFrame.lookahead``,
``HumanPoseFrame.camera_frame``, ``SessionInfo.clips``) takes that default, so payloads of
older builds still decode.

Decoding is strict and mirrors the Rust side: a wrong version, an unknown kind, a missing
or wrongly typed field, a wrong length, a non-finite or out-of-range number, or a quaternion
whose norm is not 1 raises :class:`SchemaError`, never another exception. The semantic checks
(:func:`validate`) follow each Rust ``Message::validate`` in the same order and with the same
field names, so both sides refuse the same payloads with the same error.

Encoding writes every float field as a CBOR float64 (Python ints given for float fields are
converted), so values round-trip bit for bit; u64 fields are CBOR ints.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import cbor2

SCHEMA_VERSION = 1
"""The schema version written by this module. Decoders refuse any other."""

MAX_ABS_VALUE = 1.0e4
"""Largest absolute value accepted for any physical quantity (m, rad, m/s, N m)."""

MAX_ABS_VELOCITY_CMD = 5.0
"""Largest absolute component of a :class:`VelocityCommand`."""

BASE_HEIGHT_CMD_RANGE_M = (0.2, 1.2)
"""Range of :attr:`VelocityCommand.base_height_m` (m)."""

QUAT_NORM_TOLERANCE = 1.0e-3

EXBODY2_JOINTS: tuple[str, ...] = (
    "left_hip_pitch_joint",
    "left_hip_roll_joint",
    "left_hip_yaw_joint",
    "left_knee_joint",
    "left_ankle_pitch_joint",
    "left_ankle_roll_joint",
    "right_hip_pitch_joint",
    "right_hip_roll_joint",
    "right_hip_yaw_joint",
    "right_knee_joint",
    "right_ankle_pitch_joint",
    "right_ankle_roll_joint",
    "waist_yaw_joint",
    "waist_roll_joint",
    "waist_pitch_joint",
    "left_shoulder_pitch_joint",
    "left_shoulder_roll_joint",
    "left_shoulder_yaw_joint",
    "left_elbow_joint",
    "right_shoulder_pitch_joint",
    "right_shoulder_roll_joint",
    "right_shoulder_yaw_joint",
    "right_elbow_joint",
)

# The six wrist joints (G1 URDF), in the order of ``TwinState.wrist_pos_rad``.
G1_WRIST_JOINTS: tuple[str, ...] = (
    "left_wrist_roll_joint", "left_wrist_pitch_joint", "left_wrist_yaw_joint",
    "right_wrist_roll_joint", "right_wrist_pitch_joint", "right_wrist_yaw_joint",
)
ACTION_DIM = len(EXBODY2_JOINTS)
NUM_WRISTS = len(G1_WRIST_JOINTS)

KEY_BODIES: tuple[str, ...] = (
    "left_hip_roll_link",
    "left_knee_link",
    "left_ankle_roll_link",
    "left_shoulder_roll_link",
    "left_elbow_link",
    "left_rubber_hand",
    "right_hip_roll_link",
    "right_knee_link",
    "right_ankle_roll_link",
    "right_shoulder_roll_link",
    "right_elbow_link",
    "right_rubber_hand",
)
NUM_KEY_BODIES = len(KEY_BODIES)

MAX_LOOKAHEAD_FRAMES = 16
"""Most look-ahead frames a :class:`MotionFrame` may carry."""

MAX_LOOKAHEAD_SECS = 5.0
"""Farthest look-ahead accepted, seconds."""

HUMAN_POSE_JOINTS = 24
"""Number of joints of a :class:`HumanPoseFrame` (SMPL-24, the HybrIK layout)."""

# The SMPL-24 joint order of ``HumanPoseFrame.joints_m`` (as documented on the Rust struct).
HUMAN_POSE_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)

MAX_ABS_HUMAN_JOINT_M = 3.0
#: Farthest a tracked VR device may be from its reference space's origin, metres.
MAX_ABS_XR_POS_M = 50.0
#: Longest ``state`` or ``detail`` text of a SourceHealth (UTF-8 bytes).
MAX_HEALTH_TEXT = 200
"""Largest absolute pelvis-relative coordinate of a :class:`HumanPoseFrame` joint."""

U64_MAX = (1 << 64) - 1
U16_MAX = (1 << 16) - 1


# --------------------------------------------------------------------------------------------
# Errors
# --------------------------------------------------------------------------------------------


class SchemaError(Exception):
    """A payload (or message) the schema refuses.

    ``category`` mirrors the Rust ``SchemaError`` variant: ``"malformed"``, ``"version"``,
    ``"unknown_kind"``, ``"wrong_kind"``, ``"wrong_length"``, ``"bad_value"``, ``"invalid"``.
    ``field``, ``index``, ``value``, ``expected``, ``got`` are set where the variant has them.
    The message text follows the Rust ``Display`` form.
    """

    def __init__(
        self,
        category: str,
        message: str,
        *,
        field: str | None = None,
        index: int | None = None,
        value: Any = None,
        expected: Any = None,
        got: Any = None,
    ) -> None:
        super().__init__(message)
        self.category = category
        self.field = field
        self.index = index
        self.value = value
        self.expected = expected
        self.got = got

    @classmethod
    def malformed(cls, kind: str, reason: str) -> "SchemaError":
        return cls(
            "malformed",
            f"payload is not valid CBOR or does not match `{kind}`: {reason}",
            expected=kind,
        )

    @classmethod
    def version(cls, got: int) -> "SchemaError":
        return cls(
            "version",
            f"schema version {got} is not supported (this build speaks {SCHEMA_VERSION})",
            got=got,
        )

    @classmethod
    def unknown_kind(cls, kind: str) -> "SchemaError":
        return cls("unknown_kind", f"unknown message kind `{kind}`", got=kind)

    @classmethod
    def wrong_kind(cls, expected: str, got: str) -> "SchemaError":
        return cls(
            "wrong_kind",
            f"message kind `{got}` where `{expected}` was expected",
            expected=expected,
            got=got,
        )

    @classmethod
    def wrong_length(cls, field: str, expected: int, got: int) -> "SchemaError":
        return cls(
            "wrong_length",
            f"`{field}` has {got} values, expected {expected}",
            field=field,
            expected=expected,
            got=got,
        )

    @classmethod
    def bad_value(cls, field: str, index: int, value: float) -> "SchemaError":
        return cls(
            "bad_value",
            f"`{field}`[{index}] is not finite or out of range: {_fmt_float(value)}",
            field=field,
            index=index,
            value=value,
        )

    @classmethod
    def invalid(cls, field: str, reason: str) -> "SchemaError":
        return cls("invalid", f"`{field}`: {reason}", field=field)


def _fmt_float(v: float) -> str:
    # Rust's Display for f64: NaN, inf, -inf, shortest round-trip digits otherwise.
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    if v == int(v) and abs(v) < 1e16:
        return str(int(v)) if v != 0 or math.copysign(1.0, v) > 0 else "-0"
    return repr(v)


# --------------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------------

# Field type codes used by the (de)serialiser:
#   ("str",)            text
#   ("opt_str",)        text or null
#   ("u64",), ("u16",)  unsigned ints
#   ("f64",)            float
#   ("bool",)           bool
#   ("farr", n)         fixed-length float array [f64; n]
#   ("opt_farr", n)     Option<[f64; n]>
#   ("fvec",)           Vec<f64>
#   ("opt_fvec",)       Option<Vec<f64>>
#   ("barr", n)         [bool; n]
#   ("opt_barr", n)     Option<[bool; n]>
#   ("svec",)           Vec<String>
#   ("command",)        ControlCommand
#   ("struct", cls)     a nested message struct (its own FIELDS)
#   ("struct_vec", cls) Vec<cls>: a CBOR array of maps (null is refused, as by serde)
#   ("opt_u64",), ("opt_struct", cls)   Options of the above
# A class may name DEFAULTS (field -> factory) for fields added later with a serde default;
# a missing ``opt_*`` field is always None. Nested structs honour their DEFAULTS too.


@dataclass(kw_only=True)
class LookaheadFrame:
    """A reference ``dt_secs`` after its :class:`MotionFrame` (same frames and units)."""

    FIELDS: ClassVar[tuple] = (
        ("dt_secs", ("f64",)),
        ("root_pos_m", ("farr", 3)),
        ("root_quat_wxyz", ("farr", 4)),
        ("joint_pos_rad", ("fvec",)),
        ("wrist_pos_rad", ("opt_fvec",)),
        ("root_lin_vel_mps", ("opt_farr", 3)),
        ("root_ang_vel_radps", ("opt_farr", 3)),
    )

    dt_secs: float
    root_pos_m: list[float]
    root_quat_wxyz: list[float]
    #: 23 joint targets.
    joint_pos_rad: list[float]
    wrist_pos_rad: list[float] | None = None
    #: Heading frame, as in :class:`MotionFrame`.
    root_lin_vel_mps: list[float] | None = None
    root_ang_vel_radps: list[float] | None = None


@dataclass(kw_only=True)
class MotionFrame:
    """One frame of a robot-space motion reference (source -> server)."""

    KIND: ClassVar[str] = "motion_frame"
    FIELDS: ClassVar[tuple] = (
        ("source", ("str",)),
        ("seq", ("u64",)),
        ("stamp_secs", ("f64",)),
        ("label", ("opt_str",)),
        ("root_pos_m", ("farr", 3)),
        ("root_quat_wxyz", ("farr", 4)),
        ("joint_pos_rad", ("fvec",)),
        ("root_lin_vel_mps", ("opt_farr", 3)),
        ("root_ang_vel_radps", ("opt_farr", 3)),
        ("keypoints_m", ("opt_fvec",)),
        ("wrist_pos_rad", ("opt_fvec",)),
        ("foot_contact", ("opt_barr", 2)),
        ("lookahead", ("struct_vec", LookaheadFrame)),
    )
    DEFAULTS: ClassVar[dict] = {"lookahead": list}

    source: str
    seq: int
    stamp_secs: float
    label: str | None = None
    root_pos_m: list[float]
    root_quat_wxyz: list[float]
    joint_pos_rad: list[float]
    root_lin_vel_mps: list[float] | None = None
    root_ang_vel_radps: list[float] | None = None
    keypoints_m: list[float] | None = None
    #: The six wrist targets (``G1_WRIST_JOINTS`` order), when the source has them.
    wrist_pos_rad: list[float] | None = None
    #: Foot contact (left, right) of the reference, when the source knows it.
    foot_contact: list[bool] | None = None
    #: The same reference a little ahead in time, ascending ``dt_secs`` (at most
    #: ``MAX_LOOKAHEAD_FRAMES``, each ``0 < dt_secs <= MAX_LOOKAHEAD_SECS``); live sources
    #: leave it empty.
    lookahead: list[LookaheadFrame] = field(default_factory=list)

    def ahead(self, dt_secs: float, tolerance_secs: float) -> "MotionFrame | None":
        """The frame ``dt_secs`` ahead as a frame of its own (keypoints, contacts and
        look-ahead dropped), when the source sent one within ``tolerance_secs``."""
        for f in self.lookahead:
            if abs(f.dt_secs - dt_secs) <= tolerance_secs:
                return MotionFrame(
                    source=self.source,
                    seq=self.seq,
                    stamp_secs=self.stamp_secs + f.dt_secs,
                    label=self.label,
                    root_pos_m=list(f.root_pos_m),
                    root_quat_wxyz=list(f.root_quat_wxyz),
                    joint_pos_rad=list(f.joint_pos_rad),
                    root_lin_vel_mps=None if f.root_lin_vel_mps is None else list(f.root_lin_vel_mps),
                    root_ang_vel_radps=None if f.root_ang_vel_radps is None else list(f.root_ang_vel_radps),
                    keypoints_m=None,
                    wrist_pos_rad=None if f.wrist_pos_rad is None else list(f.wrist_pos_rad),
                    foot_contact=None,
                    lookahead=[],
                )
        return None


@dataclass(kw_only=True)
class HumanPoseFrame:
    """One frame of a human pose (source -> server), retargeted to the G1 in the server.

    Joints in the SMPL-24 order (:data:`HUMAN_POSE_JOINT_NAMES`), metres, relative to the
    pelvis; ``root_pos_m`` places the pelvis. Axes: a Z-up world frame, or with
    ``camera_frame`` the camera's (X right, Y down, Z forward: HybrIK's output).
    """

    KIND: ClassVar[str] = "human_pose_frame"
    FIELDS: ClassVar[tuple] = (
        ("source", ("str",)),
        ("seq", ("u64",)),
        ("capture_stamp_secs", ("f64",)),
        ("label", ("opt_str",)),
        ("root_pos_m", ("farr", 3)),
        ("joints_m", ("fvec",)),
        ("joint_rot_wxyz", ("opt_fvec",)),
        ("confidence", ("opt_fvec",)),
        ("camera_frame", ("bool",)),
    )
    DEFAULTS: ClassVar[dict] = {"camera_frame": bool}

    source: str
    seq: int
    #: Capture time of the image or sample, source clock, seconds.
    capture_stamp_secs: float
    label: str | None = None
    #: Pelvis position.
    root_pos_m: list[float]
    #: 24 x (x, y, z), pelvis-relative.
    joints_m: list[float]
    #: Optional 24 global joint rotations (w, x, y, z each), flattened.
    joint_rot_wxyz: list[float] | None = None
    #: Optional per-joint confidence in [0, 1].
    confidence: list[float] | None = None
    camera_frame: bool = False


@dataclass(kw_only=True)
class XrPose:
    """A tracked pose in a WebXR reference space: metres and a unit quaternion."""

    FIELDS: ClassVar[tuple] = (
        ("pos_m", ("farr", 3)),
        ("quat_wxyz", ("farr", 4)),
    )

    pos_m: list[float]
    quat_wxyz: list[float]


@dataclass(kw_only=True)
class VrPoseFrame:
    """One frame of a VR headset and its controllers (source -> server, ``<prefix>/vr/<source>``).

    Poses in the page's WebXR ``local-floor`` space (metres, +Y up, -Z forward, floor at
    y = 0); sticks are the ``xr-standard`` thumbstick axes (x right, y towards the user), in
    [-1, 1]: the left stick drives the root velocity, the right stick's x turns.
    """

    KIND: ClassVar[str] = "vr_pose_frame"
    FIELDS: ClassVar[tuple] = (
        ("source", ("str",)),
        ("seq", ("u64",)),
        ("capture_stamp_secs", ("f64",)),
        ("label", ("opt_str",)),
        ("head", ("struct", XrPose)),
        ("left_hand", ("opt_struct", XrPose)),
        ("right_hand", ("opt_struct", XrPose)),
        ("left_stick", ("farr", 2)),
        ("right_stick", ("farr", 2)),
    )

    source: str
    seq: int
    #: Capture time of the XR frame, Unix time, seconds.
    capture_stamp_secs: float
    label: str | None = None
    head: XrPose
    left_hand: XrPose | None = None
    right_hand: XrPose | None = None
    left_stick: list[float] = field(default_factory=lambda: [0.0, 0.0])
    right_stick: list[float] = field(default_factory=lambda: [0.0, 0.0])


@dataclass(kw_only=True)
class SourceHealth:
    """A source's report on itself, about 1 Hz (``<prefix>/health/<source>``)."""

    KIND: ClassVar[str] = "source_health"
    FIELDS: ClassVar[tuple] = (
        ("source", ("str",)),
        ("seq", ("u64",)),
        ("stamp_secs", ("f64",)),
        ("state", ("str",)),
        ("fps", ("f64",)),
        ("latency_ms", ("opt_f64",)),
        ("drops", ("u64",)),
        ("detail", ("opt_str",)),
    )

    source: str
    seq: int
    #: Unix time of the report, seconds.
    stamp_secs: float
    #: One word: running, no_person, several_people, frozen, camera_lost, no_session, ended, ...
    state: str
    fps: float
    #: Median capture-to-publish latency over the period, ms.
    latency_ms: float | None = None
    drops: int
    detail: str | None = None


@dataclass(kw_only=True)
class SourceHealthSeen:
    """A source's latest health report and its age when the server sent this."""

    FIELDS: ClassVar[tuple] = (
        ("health", ("struct", SourceHealth)),
        ("age_secs", ("f64",)),
    )

    health: SourceHealth
    age_secs: float


@dataclass(kw_only=True)
class VelocityCommand:
    """A base velocity command in the robot's heading frame (source -> server)."""

    KIND: ClassVar[str] = "velocity_command"
    FIELDS: ClassVar[tuple] = (
        ("source", ("str",)),
        ("seq", ("u64",)),
        ("vx_mps", ("f64",)),
        ("vy_mps", ("f64",)),
        ("wz_radps", ("f64",)),
        ("base_height_m", ("opt_f64",)),
    )

    source: str
    seq: int
    vx_mps: float
    vy_mps: float
    wz_radps: float
    #: Base height command (m) for policies with a height command; None: the policy's default.
    base_height_m: float | None = None


CONTROL_OPS: tuple[str, ...] = (
    "resume",
    "pause",
    "reset",
    "select_source",
    "select_policy",
    "shutdown",
    "start_recording",
    "stop_recording",
    "seek",
    "set_speed",
    "estop",
    "release",
    "set_registry",
)
"""Every ``op`` of ``ControlCommand`` (Rust variant names in snake_case)."""

CONTROL_OPS_WITH_NAME: frozenset[str] = frozenset({"select_source", "select_policy"})

MAX_REGISTRY_BYTES = 64 * 1024
"""Longest registry text a ``set_registry`` may carry (bytes, UTF-8)."""

MAX_REPLAY_SPEED = 16.0

#: Most links a LinkPoses may carry.
MAX_LINKS = 256
"""Fastest replay speed a viewer may ask for (``set_speed``)."""


@dataclass
class ControlCommand:
    """What a control request asks for: ``op`` and, for ``select_*``, ``name``; ``tick`` for
    ``seek``, ``factor`` for ``set_speed``, ``toml`` for ``set_registry``."""

    op: str
    name: str | None = None
    tick: int | None = None
    factor: float | None = None
    toml: str | None = None

    @classmethod
    def start_recording(cls) -> "ControlCommand":
        return cls("start_recording")

    @classmethod
    def stop_recording(cls) -> "ControlCommand":
        return cls("stop_recording")

    @classmethod
    def seek(cls, tick: int) -> "ControlCommand":
        return cls("seek", tick=tick)

    @classmethod
    def set_speed(cls, factor: float) -> "ControlCommand":
        return cls("set_speed", factor=factor)

    @classmethod
    def estop(cls) -> "ControlCommand":
        """The twin stands whatever the sources send, until ``release``."""
        return cls("estop")

    @classmethod
    def release(cls) -> "ControlCommand":
        return cls("release")

    @classmethod
    def set_registry(cls, toml: str) -> "ControlCommand":
        return cls("set_registry", toml=toml)

    @classmethod
    def resume(cls) -> "ControlCommand":
        return cls("resume")

    @classmethod
    def pause(cls) -> "ControlCommand":
        return cls("pause")

    @classmethod
    def reset(cls) -> "ControlCommand":
        return cls("reset")

    @classmethod
    def shutdown(cls) -> "ControlCommand":
        return cls("shutdown")

    @classmethod
    def select_source(cls, name: str) -> "ControlCommand":
        return cls("select_source", name)

    @classmethod
    def select_policy(cls, name: str) -> "ControlCommand":
        return cls("select_policy", name)


@dataclass(kw_only=True)
class Control:
    """One control request (viewer -> server)."""

    KIND: ClassVar[str] = "control"
    FIELDS: ClassVar[tuple] = (
        ("sender", ("str",)),
        ("seq", ("u64",)),
        ("command", ("command",)),
    )

    sender: str
    seq: int
    command: ControlCommand


@dataclass(kw_only=True)
class TwinState:
    """The twin's state after one control tick (server -> viewer)."""

    KIND: ClassVar[str] = "twin_state"
    FIELDS: ClassVar[tuple] = (
        ("tick", ("u64",)),
        ("sim_time_secs", ("f64",)),
        ("base_pos_m", ("farr", 3)),
        ("base_quat_wxyz", ("farr", 4)),
        ("base_lin_vel_mps", ("farr", 3)),
        ("base_ang_vel_radps", ("farr", 3)),
        ("joint_pos_rad", ("fvec",)),
        ("joint_vel_radps", ("fvec",)),
        ("joint_torque_nm", ("fvec",)),
        ("joint_target_rad", ("fvec",)),
        ("ref_joint_pos_rad", ("fvec",)),
        ("foot_contact", ("barr", 2)),
        ("source", ("str",)),
        ("controller", ("str",)),
        ("label", ("opt_str",)),
        ("paused", ("bool",)),
        ("fallen", ("bool",)),
        ("rejected_msgs", ("u64",)),
        ("wrist_pos_rad", ("opt_fvec",)),
        ("reference_mode", ("opt_str",)),
        ("recognised_label", ("opt_str",)),
        ("recognised_confidence", ("opt_f64",)),
        ("switch_blend", ("opt_f64",)),
    )

    tick: int
    sim_time_secs: float
    base_pos_m: list[float]
    base_quat_wxyz: list[float]
    base_lin_vel_mps: list[float]
    base_ang_vel_radps: list[float]
    joint_pos_rad: list[float]
    joint_vel_radps: list[float]
    joint_torque_nm: list[float]
    joint_target_rad: list[float]
    ref_joint_pos_rad: list[float]
    foot_contact: list[bool]
    source: str
    controller: str
    label: str | None = None
    paused: bool
    fallen: bool
    rejected_msgs: int
    #: The six wrist angles (G1 order) when the twin simulates them; None when welded.
    wrist_pos_rad: list[float] | None = None
    #: What the loop does with the reference (tracking, blending, standing ...); None: unshaped.
    reference_mode: str | None = None
    #: The action recogniser's label at its last run and its probability (with a recogniser).
    recognised_label: str | None = None
    recognised_confidence: float | None = None
    #: A controller cross-fade in progress: how far (0..1); None: none.
    switch_blend: float | None = None


@dataclass(kw_only=True)
class ReplayStatus:
    """Where a replay stands (``SessionInfo.replay``)."""

    FIELDS: ClassVar[tuple] = (
        ("tick", ("u64",)),
        ("first_tick", ("u64",)),
        ("total_ticks", ("u64",)),
        ("speed", ("f64",)),
        ("paused", ("bool",)),
        ("seeking_to", ("opt_u64",)),
    )

    tick: int
    first_tick: int
    total_ticks: int
    speed: float
    paused: bool
    #: A seek is being stepped to this tick; ``tick`` is still the state shown before it.
    seeking_to: int | None = None


@dataclass(kw_only=True)
class SessionInfo:
    """Session metadata (server -> viewer), on change, at 1 Hz and on query."""

    KIND: ClassVar[str] = "session_info"
    FIELDS: ClassVar[tuple] = (
        ("session_id", ("str",)),
        ("started_unix_secs", ("f64",)),
        ("schema_version", ("u16",)),
        ("joint_names", ("svec",)),
        ("sources", ("svec",)),
        ("controllers", ("svec",)),
        ("active_source", ("str",)),
        ("active_controller", ("str",)),
        ("paused", ("bool",)),
        ("control_hz", ("f64",)),
        ("physics_hz", ("f64",)),
        ("recording_path", ("opt_str",)),
        ("viewer_url", ("opt_str",)),
        ("clip_from_tick", ("opt_u64",)),
        ("clips", ("svec",)),
        ("replay", ("opt_struct", ReplayStatus)),
        ("selection", ("opt_str",)),
        ("source_health", ("struct_vec", SourceHealthSeen)),
    )
    DEFAULTS: ClassVar[dict] = {"clips": list, "source_health": list}

    session_id: str
    started_unix_secs: float
    schema_version: int = SCHEMA_VERSION
    joint_names: list[str] = field(default_factory=lambda: list(EXBODY2_JOINTS))
    sources: list[str]
    controllers: list[str]
    active_source: str
    active_controller: str
    paused: bool
    control_hz: float
    physics_hz: float
    recording_path: str | None = None
    viewer_url: str | None = None
    clip_from_tick: int | None = None
    clips: list[str] = field(default_factory=list)
    replay: ReplayStatus | None = None
    selection: str | None = None
    source_health: list[SourceHealthSeen] = field(default_factory=list)


@dataclass(kw_only=True)
class LinkPoses:
    """Where the robot's drawn links are, from the server's forward kinematics, with every twin
    state on ``<prefix>/twin/links``: a viewer places each URDF link's meshes at these poses and
    needs no kinematic model of its own. Links: the URDF links with a visual mesh."""

    KIND: ClassVar[str] = "link_poses"
    FIELDS: ClassVar[tuple] = (
        ("tick", ("u64",)),
        ("links", ("svec",)),
        ("twin", ("fvec",)),
        ("reference", ("fvec",)),
    )

    #: The TwinState tick these poses belong to.
    tick: int
    #: URDF link names.
    links: list[str]
    #: The twin's links in the world: per link x, y, z (m) then w, x, y, z, flattened.
    twin: list[float]
    #: The reference pose's links (wrists at 0) at the twin's base pose: the ghost. Same layout.
    reference: list[float]

    def pose(self, which: str, i: int) -> tuple[list[float], list[float]]:
        """(position, wxyz) of link ``i`` in ``twin`` or ``reference``."""
        p = getattr(self, which)[7 * i: 7 * i + 7]
        return p[:3], p[3:]


MESSAGE_TYPES: tuple[type, ...] = (
    MotionFrame, HumanPoseFrame, VelocityCommand, VrPoseFrame, SourceHealth, Control, TwinState, LinkPoses, SessionInfo
)
ALL_KINDS: tuple[str, ...] = tuple(t.KIND for t in MESSAGE_TYPES)
TYPE_BY_KIND: dict[str, type] = {t.KIND: t for t in MESSAGE_TYPES}


# --------------------------------------------------------------------------------------------
# Validation (mirrors each Rust `Message::validate`)
# --------------------------------------------------------------------------------------------


def check_values(field: str, values: list[float], expected_len: int | None = None) -> None:
    """Exact length (when given), then every value finite and ``|v| <= MAX_ABS_VALUE``."""
    if expected_len is not None and len(values) != expected_len:
        raise SchemaError.wrong_length(field, expected_len, len(values))
    for index, value in enumerate(values):
        if not math.isfinite(value) or abs(value) > MAX_ABS_VALUE:
            raise SchemaError.bad_value(field, index, value)


def check_quat(field: str, q: list[float]) -> None:
    """A unit quaternion (w, x, y, z): finite and of norm within 1 +- 1e-3."""
    check_values(field, q, 4)
    norm = math.sqrt(sum(v * v for v in q))
    if abs(norm - 1.0) > QUAT_NORM_TOLERANCE:
        raise SchemaError.invalid(field, f"quaternion norm {norm:.6f} is not 1")


def _validate_motion_frame(m: MotionFrame) -> None:
    if not m.source:
        raise SchemaError.invalid("source", "empty")
    # Time stamps are only required finite: a long-running source's clock has no bound.
    if not math.isfinite(m.stamp_secs):
        raise SchemaError.bad_value("stamp_secs", 0, m.stamp_secs)
    check_values("root_pos_m", m.root_pos_m)
    check_quat("root_quat_wxyz", m.root_quat_wxyz)
    check_values("joint_pos_rad", m.joint_pos_rad, ACTION_DIM)
    if m.root_lin_vel_mps is not None:
        check_values("root_lin_vel_mps", m.root_lin_vel_mps)
    if m.root_ang_vel_radps is not None:
        check_values("root_ang_vel_radps", m.root_ang_vel_radps)
    if m.keypoints_m is not None:
        check_values("keypoints_m", m.keypoints_m, 3 * NUM_KEY_BODIES)
    if m.wrist_pos_rad is not None:
        check_values("wrist_pos_rad", m.wrist_pos_rad, NUM_WRISTS)
    if len(m.lookahead) > MAX_LOOKAHEAD_FRAMES:
        raise SchemaError.wrong_length("lookahead", MAX_LOOKAHEAD_FRAMES, len(m.lookahead))
    last_dt = 0.0
    for i, f in enumerate(m.lookahead):
        if not isinstance(f, LookaheadFrame):
            raise TypeError(f"`lookahead[{i}]`: expected a LookaheadFrame, got {type(f).__name__}")
        if not (math.isfinite(f.dt_secs) and last_dt < f.dt_secs <= MAX_LOOKAHEAD_SECS):
            raise SchemaError.bad_value("lookahead.dt_secs", i, f.dt_secs)
        last_dt = f.dt_secs
        check_values("lookahead.root_pos_m", f.root_pos_m)
        check_quat("lookahead.root_quat_wxyz", f.root_quat_wxyz)
        check_values("lookahead.joint_pos_rad", f.joint_pos_rad, ACTION_DIM)
        if f.wrist_pos_rad is not None:
            check_values("lookahead.wrist_pos_rad", f.wrist_pos_rad, NUM_WRISTS)
        if f.root_lin_vel_mps is not None:
            check_values("lookahead.root_lin_vel_mps", f.root_lin_vel_mps)
        if f.root_ang_vel_radps is not None:
            check_values("lookahead.root_ang_vel_radps", f.root_ang_vel_radps)


def _validate_human_pose_frame(h: HumanPoseFrame) -> None:
    if not h.source:
        raise SchemaError.invalid("source", "empty")
    if not math.isfinite(h.capture_stamp_secs):
        raise SchemaError.bad_value("capture_stamp_secs", 0, h.capture_stamp_secs)
    check_values("root_pos_m", h.root_pos_m)
    check_values("joints_m", h.joints_m, 3 * HUMAN_POSE_JOINTS)
    # A body is at most a few metres across: anything else is a broken estimate.
    for i, v in enumerate(h.joints_m):
        if abs(v) > MAX_ABS_HUMAN_JOINT_M:
            raise SchemaError.bad_value("joints_m", i, v)
    if h.joint_rot_wxyz is not None:
        check_values("joint_rot_wxyz", h.joint_rot_wxyz, 4 * HUMAN_POSE_JOINTS)
    if h.confidence is not None:
        check_values("confidence", h.confidence, HUMAN_POSE_JOINTS)
        for i, v in enumerate(h.confidence):
            if not 0.0 <= v <= 1.0:
                raise SchemaError.bad_value("confidence", i, v)


def _validate_velocity_command(v: VelocityCommand) -> None:
    # Note: like the Rust side, an empty `source` is accepted here.
    comps = [v.vx_mps, v.vy_mps, v.wz_radps]
    check_values("velocity", comps)
    for i, c in enumerate(comps):
        if abs(c) > MAX_ABS_VELOCITY_CMD:
            raise SchemaError.bad_value("velocity", i, c)
    if v.base_height_m is not None:
        lo, hi = BASE_HEIGHT_CMD_RANGE_M
        if not (isinstance(v.base_height_m, (int, float)) and lo <= v.base_height_m <= hi):
            raise SchemaError.bad_value("base_height_m", 0, v.base_height_m)


def _check_xr_pose(p: XrPose, pos: str, quat: str) -> None:
    check_values(pos, p.pos_m)
    for i, v in enumerate(p.pos_m):
        if abs(v) > MAX_ABS_XR_POS_M:
            raise SchemaError.bad_value(pos, i, v)
    check_quat(quat, p.quat_wxyz)


def _validate_vr_pose_frame(f: VrPoseFrame) -> None:
    if not f.source:
        raise SchemaError.invalid("source", "empty")
    if not math.isfinite(f.capture_stamp_secs):
        raise SchemaError.bad_value("capture_stamp_secs", 0, f.capture_stamp_secs)
    _check_xr_pose(f.head, "head.pos_m", "head.quat_wxyz")
    if f.left_hand is not None:
        _check_xr_pose(f.left_hand, "left_hand.pos_m", "left_hand.quat_wxyz")
    if f.right_hand is not None:
        _check_xr_pose(f.right_hand, "right_hand.pos_m", "right_hand.quat_wxyz")
    for name, stick in (("left_stick", f.left_stick), ("right_stick", f.right_stick)):
        check_values(name, stick)
        for i, v in enumerate(stick):
            if abs(v) > 1.0 + 1e-6:
                raise SchemaError.bad_value(name, i, v)


def _validate_source_health(h: SourceHealth) -> None:
    if not h.source:
        raise SchemaError.invalid("source", "empty")
    if not math.isfinite(h.stamp_secs):
        raise SchemaError.bad_value("stamp_secs", 0, h.stamp_secs)
    if not h.state or len(h.state.encode()) > MAX_HEALTH_TEXT:
        raise SchemaError.invalid("state", "empty or too long")
    if h.detail is not None and len(h.detail.encode()) > MAX_HEALTH_TEXT:
        raise SchemaError.invalid("detail", "too long")
    if not (math.isfinite(h.fps) and 0.0 <= h.fps <= 10_000.0):
        raise SchemaError.bad_value("fps", 0, h.fps)
    if h.latency_ms is not None and not (math.isfinite(h.latency_ms) and 0.0 <= h.latency_ms <= 3.6e6):
        raise SchemaError.bad_value("latency_ms", 0, h.latency_ms)


def _validate_control(c: Control) -> None:
    if c.command.op == "select_source" and not c.command.name:
        raise SchemaError.invalid("command.name", "empty source")
    if c.command.op == "set_speed":
        f = c.command.factor
        if not (math.isfinite(f) and 0.0 < f <= MAX_REPLAY_SPEED):
            raise SchemaError.invalid(
                "command.factor", f"speed factor {_fmt_float(f)} is not in (0, {_fmt_float(MAX_REPLAY_SPEED)}]")
    if c.command.op == "set_registry" and len(c.command.toml.encode()) > MAX_REGISTRY_BYTES:
        n = len(c.command.toml.encode())
        raise SchemaError.invalid("command.toml", f"{n} bytes of registry text, at most {MAX_REGISTRY_BYTES}")


def _validate_twin_state(t: TwinState) -> None:
    check_values("base_pos_m", t.base_pos_m)
    check_quat("base_quat_wxyz", t.base_quat_wxyz)
    check_values("base_lin_vel_mps", t.base_lin_vel_mps)
    check_values("base_ang_vel_radps", t.base_ang_vel_radps)
    check_values("joint_pos_rad", t.joint_pos_rad, ACTION_DIM)
    check_values("joint_vel_radps", t.joint_vel_radps, ACTION_DIM)
    check_values("joint_torque_nm", t.joint_torque_nm, ACTION_DIM)
    check_values("joint_target_rad", t.joint_target_rad, ACTION_DIM)
    check_values("ref_joint_pos_rad", t.ref_joint_pos_rad, ACTION_DIM)
    if t.wrist_pos_rad is not None:
        check_values("wrist_pos_rad", t.wrist_pos_rad, NUM_WRISTS)
    for name, v in (("recognised_confidence", t.recognised_confidence), ("switch_blend", t.switch_blend)):
        if v is not None and not (0.0 <= v <= 1.0):
            raise SchemaError.invalid(name, f"{_fmt_float(v)} is not in [0, 1]")


def _validate_link_poses(p: LinkPoses) -> None:
    n = len(p.links)
    if n > MAX_LINKS:
        raise SchemaError.invalid("links", f"{n} links (at most {MAX_LINKS})")
    if any(not name or len(name.encode()) > 128 for name in p.links):
        raise SchemaError.invalid("links", "a link name is empty or longer than 128 bytes")
    for name in ("twin", "reference"):
        poses = getattr(p, name)
        check_values(name, poses, 7 * n)
        for i in range(n):
            check_quat(name, poses[7 * i + 3: 7 * i + 7])


def _validate_session_info(s: SessionInfo) -> None:
    if len(s.joint_names) != ACTION_DIM:
        raise SchemaError.wrong_length("joint_names", ACTION_DIM, len(s.joint_names))
    check_values("rates", [s.control_hz, s.physics_hz])
    if s.replay is not None:
        check_values("replay.speed", [s.replay.speed])
    for h in s.source_health:
        _validate_source_health(h.health)
        check_values("source_health.age_secs", [h.age_secs])


_VALIDATORS = {
    MotionFrame: _validate_motion_frame,
    HumanPoseFrame: _validate_human_pose_frame,
    VelocityCommand: _validate_velocity_command,
    VrPoseFrame: _validate_vr_pose_frame,
    SourceHealth: _validate_source_health,
    Control: _validate_control,
    TwinState: _validate_twin_state,
    LinkPoses: _validate_link_poses,
    SessionInfo: _validate_session_info,
}


def validate(msg: Any) -> None:
    """Semantic checks of a decoded (or about to be sent) message; raises SchemaError."""
    validator = _VALIDATORS.get(type(msg))
    if validator is None:
        raise TypeError(f"not an exbody message: {type(msg).__name__}")
    validator(msg)


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------


def _enc_float(name: str, v: Any) -> float:
    if isinstance(v, bool) or isinstance(v, (str, bytes)):
        raise TypeError(f"`{name}`: expected a float, got {type(v).__name__}")
    try:
        return float(v)
    except (TypeError, ValueError) as e:
        raise TypeError(f"`{name}`: expected a float, got {type(v).__name__}") from e


def _enc_uint(name: str, v: Any, maximum: int) -> int:
    if isinstance(v, bool) or isinstance(v, float):
        raise TypeError(f"`{name}`: expected an unsigned int, got {type(v).__name__}")
    try:
        i = v.__index__()
    except AttributeError as e:
        raise TypeError(f"`{name}`: expected an unsigned int, got {type(v).__name__}") from e
    if not 0 <= i <= maximum:
        raise ValueError(f"`{name}`: {i} is out of range 0..={maximum}")
    return int(i)


def _enc_str(name: str, v: Any) -> str:
    if not isinstance(v, str):
        raise TypeError(f"`{name}`: expected a str, got {type(v).__name__}")
    return v


def _enc_bool(name: str, v: Any) -> bool:
    # numpy.bool_ is not a bool subclass; accept it via its exact truth value.
    if isinstance(v, bool):
        return v
    if type(v).__name__ in ("bool_", "bool") and hasattr(v, "item"):
        return bool(v.item())
    raise TypeError(f"`{name}`: expected a bool, got {type(v).__name__}")


def _enc_float_list(name: str, v: Any) -> list[float]:
    if isinstance(v, (str, bytes, dict)):
        raise TypeError(f"`{name}`: expected a sequence of floats, got {type(v).__name__}")
    return [_enc_float(f"{name}[{i}]", x) for i, x in enumerate(v)]


def _enc_command(name: str, v: Any) -> dict[str, Any]:
    if isinstance(v, dict):
        v = ControlCommand(v.get("op"), v.get("name"))
    if not isinstance(v, ControlCommand):
        raise TypeError(f"`{name}`: expected a ControlCommand, got {type(v).__name__}")
    if v.op not in CONTROL_OPS:
        raise ValueError(f"`{name}.op`: unknown op {v.op!r} (expected one of {CONTROL_OPS})")
    if v.op not in CONTROL_OPS_WITH_NAME and v.name is not None:
        raise ValueError(f"`{name}`: op `{v.op}` takes no name")
    if v.op != "seek" and v.tick is not None:
        raise ValueError(f"`{name}`: op `{v.op}` takes no tick")
    if v.op != "set_speed" and v.factor is not None:
        raise ValueError(f"`{name}`: op `{v.op}` takes no factor")
    if v.op != "set_registry" and v.toml is not None:
        raise ValueError(f"`{name}`: op `{v.op}` takes no toml")
    if v.op == "set_registry":
        return {"op": v.op, "toml": _enc_str(f"{name}.toml", v.toml)}
    if v.op in CONTROL_OPS_WITH_NAME:
        return {"op": v.op, "name": _enc_str(f"{name}.name", v.name)}
    if v.op == "seek":
        return {"op": v.op, "tick": _enc_uint(f"{name}.tick", v.tick, U64_MAX)}
    if v.op == "set_speed":
        return {"op": v.op, "factor": _enc_float(f"{name}.factor", v.factor)}
    return {"op": v.op}


def _enc_field(name: str, spec: tuple, v: Any) -> Any:
    t = spec[0]
    if t.startswith("opt_"):
        if v is None:
            return None
        t = t[4:]
    if t == "str":
        return _enc_str(name, v)
    if t == "u64":
        return _enc_uint(name, v, U64_MAX)
    if t == "u16":
        return _enc_uint(name, v, U16_MAX)
    if t == "f64":
        return _enc_float(name, v)
    if t == "bool":
        return _enc_bool(name, v)
    if t in ("farr", "fvec"):
        # A fixed array of the wrong length is written as is: the decoder refuses it.
        return _enc_float_list(name, v)
    if t == "barr":
        return [_enc_bool(f"{name}[{i}]", x) for i, x in enumerate(v)]
    if t == "svec":
        return [_enc_str(f"{name}[{i}]", x) for i, x in enumerate(v)]
    if t == "command":
        return _enc_command(name, v)
    if t == "struct":
        return _enc_struct(name, spec[1], v)
    if t == "struct_vec":
        if isinstance(v, (str, bytes, dict)) or isinstance(v, spec[1]):
            raise TypeError(f"`{name}`: expected a sequence of {spec[1].__name__}, got {type(v).__name__}")
        return [_enc_struct(f"{name}[{i}]", spec[1], x) for i, x in enumerate(v)]
    raise AssertionError(f"unknown field spec {spec}")


def _enc_struct(name: str, cls: type, v: Any) -> dict[str, Any]:
    # Every field is written, Options as null (the Rust structs have no skip_serializing_if).
    if not isinstance(v, cls):
        raise TypeError(f"`{name}`: expected a {cls.__name__}, got {type(v).__name__}")
    return {n: _enc_field(f"{name}.{n}", sp, getattr(v, n)) for n, sp in cls.FIELDS}


def to_body(msg: Any) -> dict[str, Any]:
    """The CBOR body map of a message (plain Python values, floats as float)."""
    cls = type(msg)
    if cls not in _VALIDATORS:
        raise TypeError(f"not an exbody message: {cls.__name__}")
    return {name: _enc_field(name, spec, getattr(msg, name)) for name, spec in cls.FIELDS}


def encode(msg: Any, *, check: bool = False) -> bytes:
    """Encodes ``msg`` as ``[SCHEMA_VERSION, kind, body]``.

    Like the Rust ``encode``, values are not validated unless ``check=True`` (then an invalid
    message raises SchemaError instead of being sent). Type errors (a string where a float
    belongs, a negative seq) raise TypeError/ValueError.
    """
    if check:
        validate(msg)
    envelope = [SCHEMA_VERSION, type(msg).KIND, to_body(msg)]
    # Non-canonical cbor2 writes every finite float as float64 (major 7, 0xfb): exact.
    return cbor2.dumps(envelope)


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------


def _untag(v: Any) -> Any:
    # ciborium (Rust) looks through semantic tags it does not interpret; do the same for
    # the tags cbor2 leaves as CBORTag.
    while isinstance(v, cbor2.CBORTag):
        v = v.value
    return v


def _type_desc(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return f"boolean `{str(v).lower()}`"
    if isinstance(v, int):
        return f"integer `{v}`"
    if isinstance(v, float):
        return f"floating point `{_fmt_float(v)}`"
    if isinstance(v, str):
        return f"string {v!r}"
    if isinstance(v, (bytes, bytearray)):
        return "byte array"
    if isinstance(v, (list, tuple)):
        return "sequence"
    if isinstance(v, dict):
        return "map"
    return type(v).__name__


class _Malformed(Exception):
    """Internal: a type mismatch, turned into SchemaError.malformed by the caller."""


def _invalid_type(path: str, v: Any, expected: str) -> _Malformed:
    return _Malformed(f"`{path}`: invalid type: {_type_desc(v)}, expected {expected}")


def _dec_str(path: str, v: Any) -> str:
    v = _untag(v)
    if not isinstance(v, str):
        raise _invalid_type(path, v, "a string")
    return v


def _dec_uint(path: str, v: Any, maximum: int, what: str) -> int:
    v = _untag(v)
    if isinstance(v, bool) or not isinstance(v, int):
        raise _invalid_type(path, v, what)
    if not 0 <= v <= maximum:
        raise _Malformed(f"`{path}`: invalid value: integer `{v}`, expected {what}")
    return v


def _dec_float(path: str, v: Any) -> float:
    v = _untag(v)
    # Rust reads f64 from a CBOR float of any width, never from an integer.
    if not isinstance(v, float):
        raise _invalid_type(path, v, "f64")
    return v


def _dec_bool(path: str, v: Any) -> bool:
    v = _untag(v)
    if not isinstance(v, bool):
        raise _invalid_type(path, v, "a boolean")
    return v


def _dec_array(path: str, v: Any) -> list:
    v = _untag(v)
    if not isinstance(v, (list, tuple)):
        raise _invalid_type(path, v, "an array")
    return list(v)


def _dec_command(path: str, v: Any) -> ControlCommand:
    v = _untag(v)
    if not isinstance(v, dict):
        raise _invalid_type(path, v, "internally tagged enum ControlCommand")
    _check_keys(path, v)
    if "op" not in v:
        raise _Malformed(f"`{path}`: missing field `op`")
    op = _dec_str(f"{path}.op", v["op"])
    if op not in CONTROL_OPS:
        expected = ", ".join(f"`{o}`" for o in CONTROL_OPS)
        raise _Malformed(f"`{path}.op`: unknown variant `{op}`, expected one of {expected}")
    if op in CONTROL_OPS_WITH_NAME:
        if "name" not in v:
            raise _Malformed(f"`{path}`: missing field `name`")
        return ControlCommand(op, _dec_str(f"{path}.name", v["name"]))
    if op == "seek":
        if "tick" not in v:
            raise _Malformed(f"`{path}`: missing field `tick`")
        return ControlCommand(op, tick=_dec_uint(f"{path}.tick", v["tick"], U64_MAX, "u64"))
    if op == "set_speed":
        if "factor" not in v:
            raise _Malformed(f"`{path}`: missing field `factor`")
        return ControlCommand(op, factor=_dec_float(f"{path}.factor", v["factor"]))
    if op == "set_registry":
        if "toml" not in v:
            raise _Malformed(f"`{path}`: missing field `toml`")
        return ControlCommand(op, toml=_dec_str(f"{path}.toml", v["toml"]))
    # Unit variants ignore any other entries, as serde does.
    return ControlCommand(op)


def _dec_field(name: str, spec: tuple, v: Any) -> Any:
    t = spec[0]
    if t.startswith("opt_"):
        if v is None:  # CBOR null only (undefined is not None)
            return None
        t = t[4:]
    if t == "str":
        return _dec_str(name, v)
    if t == "u64":
        return _dec_uint(name, v, U64_MAX, "u64")
    if t == "u16":
        return _dec_uint(name, v, U16_MAX, "u16")
    if t == "f64":
        return _dec_float(name, v)
    if t == "bool":
        return _dec_bool(name, v)
    if t == "farr":
        items = _dec_array(name, v)
        if len(items) != spec[1]:
            raise _Malformed(
                f"`{name}`: invalid length {len(items)}, expected an array of length {spec[1]}"
            )
        return [_dec_float(f"{name}[{i}]", x) for i, x in enumerate(items)]
    if t == "fvec":
        return [_dec_float(f"{name}[{i}]", x) for i, x in enumerate(_dec_array(name, v))]
    if t == "barr":
        items = _dec_array(name, v)
        if len(items) != spec[1]:
            raise _Malformed(
                f"`{name}`: invalid length {len(items)}, expected an array of length {spec[1]}"
            )
        return [_dec_bool(f"{name}[{i}]", x) for i, x in enumerate(items)]
    if t == "svec":
        return [_dec_str(f"{name}[{i}]", x) for i, x in enumerate(_dec_array(name, v))]
    if t == "command":
        return _dec_command(name, v)
    if t == "struct":
        return _dec_struct(name, spec[1], v)
    if t == "struct_vec":
        # A Vec is never null on the Rust side (only a missing key takes the serde default).
        return [_dec_struct(f"{name}[{i}]", spec[1], x) for i, x in enumerate(_dec_array(name, v))]
    raise AssertionError(f"unknown field spec {spec}")


def _dec_fields(path: str | None, cls: type, body: dict) -> dict[str, Any]:
    """The constructor kwargs of ``cls`` from a (key-checked) map; ``path`` prefixes the
    field names in errors (None at the top level)."""
    kwargs = {}
    defaults = getattr(cls, "DEFAULTS", {})
    for name, spec in cls.FIELDS:
        if name not in body:
            if spec[0].startswith("opt_"):
                kwargs[name] = None
                continue
            if name in defaults:  # a field added later, with a serde default
                kwargs[name] = defaults[name]()
                continue
            where = f"`{path}`: " if path is not None else ""
            raise _Malformed(f"{where}missing field `{name}`")
        kwargs[name] = _dec_field(name if path is None else f"{path}.{name}", spec, body[name])
    return kwargs


def _dec_struct(path: str, cls: type, v: Any) -> Any:
    v = _untag(v)
    if not isinstance(v, dict):
        raise _invalid_type(path, v, f"struct {cls.__name__}")
    _check_keys(path, v)
    return cls(**_dec_fields(path, cls, v))


def _check_keys(path: str, body: dict) -> None:
    for k in body:
        if not isinstance(_untag(k), str):
            raise _Malformed(f"`{path}`: invalid type: {_type_desc(k)}, expected a field name")


def from_body(cls: type, body: Any) -> Any:
    """Builds a message of type ``cls`` from its decoded body (types checked, not validated).

    Unknown fields are ignored (serde's default on the Rust side); a missing field that is
    not an ``Option`` is an error, a missing ``Option`` field is ``None`` (as in serde), and
    a missing field with a serde default (the class's ``DEFAULTS``) takes that default.
    """
    body = _untag(body)
    try:
        if not isinstance(body, dict):
            raise _invalid_type("body", body, f"struct {cls.__name__}")
        _check_keys("body", body)
        kwargs = _dec_fields(None, cls, body)
    except _Malformed as e:
        raise SchemaError.malformed(cls.KIND, str(e)) from None
    return cls(**kwargs)


def _loads_envelope(payload: bytes, kind_for_errors: str) -> tuple[int, str, Any]:
    if not isinstance(payload, (bytes, bytearray, memoryview)):
        raise TypeError(f"payload must be bytes, got {type(payload).__name__}")
    try:
        obj = cbor2.loads(bytes(payload))
    except Exception as e:  # noqa: BLE001 - any decoder failure is a malformed payload
        reason = str(e) or type(e).__name__
        raise SchemaError.malformed(kind_for_errors, reason) from None
    obj = _untag(obj)
    if not isinstance(obj, (list, tuple)) or len(obj) != 3:
        desc = f"array of length {len(obj)}" if isinstance(obj, (list, tuple)) else _type_desc(obj)
        raise SchemaError.malformed(
            kind_for_errors, f"envelope: expected [version, kind, body], got {desc}"
        )
    version, kind, body = (_untag(x) for x in obj)
    if isinstance(version, bool) or not isinstance(version, int) or not 0 <= version <= U64_MAX:
        raise SchemaError.malformed(
            kind_for_errors, f"envelope version: invalid type: {_type_desc(version)}, expected u64"
        )
    if not isinstance(kind, str):
        raise SchemaError.malformed(
            kind_for_errors, f"envelope kind: invalid type: {_type_desc(kind)}, expected a string"
        )
    if version != SCHEMA_VERSION:
        raise SchemaError.version(version)
    return version, kind, body


def peek_kind(payload: bytes) -> str:
    """Reads the envelope only and returns the kind (checks version and known kind)."""
    _, kind, _ = _loads_envelope(payload, "envelope")
    if kind not in TYPE_BY_KIND:
        raise SchemaError.unknown_kind(kind)
    return kind


def decode(payload: bytes, expected_type: type | None = None) -> Any:
    """Decodes and validates one payload.

    With ``expected_type`` (e.g. ``MotionFrame``) a payload of another known kind raises a
    ``wrong_kind`` SchemaError; without it the kind selects the type.
    """
    if expected_type is not None and expected_type not in _VALIDATORS:
        raise TypeError(f"not an exbody message type: {expected_type!r}")
    err_kind = expected_type.KIND if expected_type is not None else "envelope"
    _, kind, body = _loads_envelope(payload, err_kind)
    if expected_type is not None:
        if kind != expected_type.KIND:
            if kind in TYPE_BY_KIND:
                raise SchemaError.wrong_kind(expected_type.KIND, kind)
            raise SchemaError.unknown_kind(kind)
        cls = expected_type
    else:
        cls = TYPE_BY_KIND.get(kind)
        if cls is None:
            raise SchemaError.unknown_kind(kind)
    msg = from_body(cls, body)
    validate(msg)
    return msg


# --------------------------------------------------------------------------------------------
# Keys
# --------------------------------------------------------------------------------------------

DEFAULT_PREFIX = "exbody"


class Keys:
    """Zenoh key expressions of one server, all under one prefix (default ``exbody``).

    Mirrors ``server/schema/src/keys.rs``.
    """

    def __init__(self, prefix: str = DEFAULT_PREFIX) -> None:
        self.prefix = prefix.rstrip("/")

    def __repr__(self) -> str:
        return f"Keys({self.prefix!r})"

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Keys) and other.prefix == self.prefix

    def __hash__(self) -> int:
        return hash(self.prefix)

    def motion(self, source: str) -> str:
        return f"{self.prefix}/motion/{source}"

    def motion_all(self) -> str:
        return f"{self.prefix}/motion/*"

    def human(self, source: str) -> str:
        """Human pose frames from the named source (retargeted in the server)."""
        return f"{self.prefix}/human/{source}"

    def human_all(self) -> str:
        return f"{self.prefix}/human/*"

    def cmd_vel(self, source: str) -> str:
        return f"{self.prefix}/cmd_vel/{source}"

    def cmd_vel_all(self) -> str:
        return f"{self.prefix}/cmd_vel/*"

    def vr(self, source: str) -> str:
        """VR headset frames from the named source (turned into a reference in the server)."""
        return f"{self.prefix}/vr/{source}"

    def vr_all(self) -> str:
        return f"{self.prefix}/vr/*"

    def health(self, source: str) -> str:
        """Health reports of the named source (about 1 Hz)."""
        return f"{self.prefix}/health/{source}"

    def health_all(self) -> str:
        return f"{self.prefix}/health/*"

    def control(self) -> str:
        return f"{self.prefix}/control"

    def twin_state(self) -> str:
        return f"{self.prefix}/twin/state"

    def twin_links(self) -> str:
        """The twin's and the reference's link poses (LinkPoses)."""
        return f"{self.prefix}/twin/links"

    def session_info(self) -> str:
        return f"{self.prefix}/session/info"

    def source_of(self, key: str) -> str | None:
        """The source name from ``<prefix>/<motion|human|cmd_vel|...>/<source>``, else None."""
        if not key.startswith(self.prefix):
            return None
        rest = key[len(self.prefix):]
        if not rest.startswith("/"):
            return None
        rest = rest[1:]
        if "/" not in rest:
            return None
        _, source = rest.split("/", 1)
        if not source or "/" in source:
            return None
        return source


# --------------------------------------------------------------------------------------------
# Samples (same values as server/schema/src/samples.rs)
# --------------------------------------------------------------------------------------------


def _ramp(n: int, scale: float) -> list[float]:
    return [scale * (i + 0.5) / n - 0.5 * scale for i in range(n)]


def sample_motion_frame() -> MotionFrame:
    return MotionFrame(
        source="builtin",
        seq=42,
        stamp_secs=0.84,
        label="idle/gesture",
        root_pos_m=[0.1, -0.2, 0.79],
        root_quat_wxyz=[1.0, 0.0, 0.0, 0.0],
        joint_pos_rad=_ramp(ACTION_DIM, 0.6),
        root_lin_vel_mps=[0.3, 0.0, 0.0],
        root_ang_vel_radps=[0.0, 0.0, 0.1],
        keypoints_m=_ramp(3 * NUM_KEY_BODIES, 1.2),
        wrist_pos_rad=_ramp(NUM_WRISTS, 0.3),
        foot_contact=[True, False],
        lookahead=[
            LookaheadFrame(
                dt_secs=0.02,
                root_pos_m=[0.11, -0.2, 0.79],
                root_quat_wxyz=[1.0, 0.0, 0.0, 0.0],
                joint_pos_rad=_ramp(ACTION_DIM, 0.7),
                wrist_pos_rad=None,
                root_lin_vel_mps=[0.3, 0.0, 0.0],
                root_ang_vel_radps=None,
            )
        ],
    )


def sample_human_pose_frame() -> HumanPoseFrame:
    return HumanPoseFrame(
        source="webcam",
        seq=3,
        capture_stamp_secs=12.5,
        label="wave",
        root_pos_m=[0.0, 0.0, 0.95],
        joints_m=_ramp(3 * HUMAN_POSE_JOINTS, 1.0),
        joint_rot_wxyz=None,
        confidence=[0.9] * HUMAN_POSE_JOINTS,
        camera_frame=True,
    )


def sample_vr_pose_frame() -> VrPoseFrame:
    return VrPoseFrame(
        source="quest",
        seq=9,
        capture_stamp_secs=1_797_090_361.25,
        label=None,
        head=XrPose(pos_m=[0.02, 1.62, -0.05], quat_wxyz=[1.0, 0.0, 0.0, 0.0]),
        left_hand=XrPose(pos_m=[-0.25, 1.0, -0.2], quat_wxyz=[0.0, 0.0, 1.0, 0.0]),
        right_hand=None,
        left_stick=[0.0, -0.75],
        right_stick=[0.5, 0.0],
    )


def sample_source_health() -> SourceHealth:
    return SourceHealth(
        source="webcam",
        seq=4,
        stamp_secs=1_797_090_362.0,
        state="no_person",
        fps=24.5,
        latency_ms=31.25,
        drops=17,
        detail="no person in view for 3.2 s",
    )


def sample_velocity_command() -> VelocityCommand:
    return VelocityCommand(source="joystick", seq=7, vx_mps=0.5, vy_mps=-0.1, wz_radps=0.25, base_height_m=0.72)


def sample_controls() -> list[Control]:
    commands = [
        ControlCommand.pause(),
        ControlCommand.resume(),
        ControlCommand.reset(),
        ControlCommand.select_source("builtin"),
        ControlCommand.select_policy("reference_pd"),
        ControlCommand.shutdown(),
        ControlCommand.start_recording(),
        ControlCommand.stop_recording(),
        ControlCommand.seek(321),
        ControlCommand.set_speed(2.5),
        ControlCommand.estop(),
        ControlCommand.release(),
        ControlCommand.set_registry('[[policy]]\nname = "g"\nmanifest = "g.toml"\nrole = "generalist"\n'),
    ]
    return [Control(sender="viewer-1", seq=i, command=c) for i, c in enumerate(commands)]


def sample_twin_state() -> TwinState:
    return TwinState(
        tick=1234,
        sim_time_secs=24.68,
        base_pos_m=[0.01, 0.02, 0.78],
        base_quat_wxyz=[0.0, 0.0, 0.0, 1.0],
        base_lin_vel_mps=[0.1, 0.0, -0.01],
        base_ang_vel_radps=[0.0, 0.02, 0.0],
        joint_pos_rad=_ramp(ACTION_DIM, 0.5),
        joint_vel_radps=_ramp(ACTION_DIM, 2.0),
        joint_torque_nm=_ramp(ACTION_DIM, 40.0),
        joint_target_rad=_ramp(ACTION_DIM, 0.4),
        ref_joint_pos_rad=_ramp(ACTION_DIM, 0.45),
        foot_contact=[True, False],
        source="builtin",
        controller="reference_pd",
        label=None,
        paused=False,
        fallen=False,
        rejected_msgs=3,
        wrist_pos_rad=_ramp(NUM_WRISTS, 0.3),
        reference_mode="tracking",
        recognised_label="walk",
        recognised_confidence=0.875,
        switch_blend=0.25,
    )


def sample_link_poses() -> LinkPoses:
    return LinkPoses(
        tick=1234,
        links=["pelvis", "left_hip_pitch_link"],
        twin=[0.1, -0.2, 0.79, 1.0, 0.0, 0.0, 0.0, 0.1, -0.12, 0.7, 0.6, 0.8, 0.0, 0.0],
        reference=[0.1, -0.2, 0.79, 0.0, 0.0, 0.6, 0.8, 0.11, -0.1, 0.69, 1.0, 0.0, 0.0, 0.0],
    )


def sample_session_info() -> SessionInfo:
    return SessionInfo(
        session_id="20261212-154600-abcd",
        started_unix_secs=1_797_090_360.5,
        schema_version=SCHEMA_VERSION,
        joint_names=list(EXBODY2_JOINTS),
        sources=["builtin", "cam0"],
        controllers=["reference_pd"],
        active_source="builtin",
        active_controller="reference_pd",
        paused=False,
        control_hz=50.0,
        physics_hz=500.0,
        recording_path="recordings/20261212-154600-abcd.rrd",
        viewer_url=None,
        clip_from_tick=200,
        clips=["recordings/20261212-154600-abcd-clip1.exrec"],
        replay=ReplayStatus(tick=450, first_tick=100, total_ticks=600, speed=0.5, paused=True, seeking_to=520),
        selection="exbody2_walk: label `walk` held 0.50 s (dwell 0.50 s)",
        source_health=[SourceHealthSeen(health=sample_source_health(), age_secs=0.5)],
    )


def sample_messages() -> list[Any]:
    """One of every message (every control), in the Rust ``samples::all_encoded`` order."""
    return [
        sample_motion_frame(),
        sample_human_pose_frame(),
        sample_velocity_command(),
        sample_vr_pose_frame(),
        sample_source_health(),
        *sample_controls(),
        sample_twin_state(),
        sample_link_poses(),
        sample_session_info(),
    ]


def replace(msg: Any, **changes: Any) -> Any:
    """``dataclasses.replace`` re-exported for convenience."""
    return dataclasses.replace(msg, **changes)
