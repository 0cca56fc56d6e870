"""The Python schema mirror: round trips and every validation rule of the Rust side."""

import math
import random
import struct

import cbor2
import pytest

import exbody_msgs as M
from exbody_msgs import SchemaError


def reencode(payload: bytes, edit) -> bytes:
    """Decodes the envelope, lets `edit(body)` change the body dict, re-encodes."""
    version, kind, body = cbor2.loads(payload)
    edit(body)
    return cbor2.dumps([version, kind, body])


def expect(payload: bytes, category: str, expected_type=None, **attrs) -> SchemaError:
    with pytest.raises(SchemaError) as info:
        M.decode(payload, expected_type)
    err = info.value
    assert err.category == category, str(err)
    for k, v in attrs.items():
        assert getattr(err, k) == v, (k, str(err))
    return err


# ---------------------------------------------------------------- round trips


@pytest.mark.parametrize("msg", M.sample_messages(), ids=lambda m: type(m).KIND)
def test_every_sample_round_trips(msg):
    payload = M.encode(msg)
    assert M.decode(payload) == msg
    assert M.decode(payload, type(msg)) == msg
    assert M.peek_kind(payload) == type(msg).KIND
    # Re-encoding the decoded message gives the same bytes.
    assert M.encode(M.decode(payload)) == payload


def test_all_kinds_and_names():
    assert M.ALL_KINDS == (
        "motion_frame", "human_pose_frame", "velocity_command", "vr_pose_frame", "source_health", "control",
        "twin_state", "link_poses", "session_info",
    )
    assert len(M.EXBODY2_JOINTS) == 23 and len(set(M.EXBODY2_JOINTS)) == 23
    assert len(M.KEY_BODIES) == 12
    assert M.NUM_WRISTS == 6 and M.HUMAN_POSE_JOINTS == 24
    assert len(M.HUMAN_POSE_JOINT_NAMES) == 24 and len(set(M.HUMAN_POSE_JOINT_NAMES)) == 24
    assert (M.MAX_LOOKAHEAD_FRAMES, M.MAX_LOOKAHEAD_SECS) == (16, 5.0)
    # The Rust `samples::all_encoded` order.
    assert [type(m).KIND for m in M.sample_messages()] == (
        ["motion_frame", "human_pose_frame", "velocity_command", "vr_pose_frame", "source_health"] + ["control"] * 13
        + ["twin_state", "link_poses", "session_info"]
    )
    assert M.SCHEMA_VERSION == 1


def test_envelope_layout():
    payload = M.encode(M.sample_velocity_command())
    version, kind, body = cbor2.loads(payload)
    assert (version, kind) == (1, "velocity_command")
    assert body == {"source": "joystick", "seq": 7, "vx_mps": 0.5, "vy_mps": -0.1, "wz_radps": 0.25, "base_height_m": 0.72}
    # An older sender's command without a height decodes with none; a height out of range is refused.
    old = cbor2.dumps([1, "velocity_command", {k: v for k, v in body.items() if k != "base_height_m"}])
    assert M.decode(old, M.VelocityCommand).base_height_m is None
    with pytest.raises(M.SchemaError, match="base_height_m"):
        M.encode(M.replace(M.sample_velocity_command(), base_height_m=2.0), check=True)
    m = cbor2.loads(M.encode(M.replace(M.sample_motion_frame(), label=None, keypoints_m=None)))[2]
    assert m["label"] is None and m["keypoints_m"] is None
    assert list(m) == [name for name, _ in M.MotionFrame.FIELDS]
    # The new fields: Option<[bool; 2]> an array of bools, Vec<LookaheadFrame> an array of
    # maps with every field written (None as null), in the Rust declaration order.
    m = cbor2.loads(M.encode(M.sample_motion_frame()))[2]
    assert m["foot_contact"] == [True, False]
    assert len(m["wrist_pos_rad"]) == 6
    (la,) = m["lookahead"]
    assert list(la) == [name for name, _ in M.LookaheadFrame.FIELDS] == [
        "dt_secs", "root_pos_m", "root_quat_wxyz", "joint_pos_rad", "wrist_pos_rad",
        "root_lin_vel_mps", "root_ang_vel_radps",
    ]
    assert la["dt_secs"] == 0.02 and la["wrist_pos_rad"] is None and la["root_ang_vel_radps"] is None
    m = cbor2.loads(M.encode(M.replace(M.sample_motion_frame(), foot_contact=None, lookahead=[])))[2]
    assert m["foot_contact"] is None and m["lookahead"] == []
    h = cbor2.loads(M.encode(M.sample_human_pose_frame()))[2]
    assert list(h) == [
        "source", "seq", "capture_stamp_secs", "label", "root_pos_m", "joints_m",
        "joint_rot_wxyz", "confidence", "camera_frame",
    ]
    assert h["camera_frame"] is True and h["joint_rot_wxyz"] is None


def test_floats_are_float64_and_exact():
    rng = random.Random(1234)
    joints = [rng.uniform(-3.0, 3.0) for _ in range(23)]
    joints[0] = 0.1 + 0.2  # not representable in fewer bits
    joints[1] = 1.0  # would shorten to a half float if canonical
    m = M.replace(M.sample_motion_frame(), joint_pos_rad=joints, stamp_secs=5e-324)
    payload = M.encode(m)
    for v in joints + [5e-324]:
        assert b"\xfb" + struct.pack(">d", v) in payload
    back = M.decode(payload)
    assert [struct.pack(">d", a) for a in back.joint_pos_rad] == [struct.pack(">d", a) for a in joints]
    assert back.stamp_secs == 5e-324


def test_ints_are_encoded_as_floats():
    m = M.replace(
        M.sample_motion_frame(),
        stamp_secs=3,
        root_pos_m=[0, 0, 1],
        root_quat_wxyz=[1, 0, 0, 0],
        joint_pos_rad=[0] * 23,
    )
    back = M.decode(M.encode(m))
    assert all(type(v) is float for v in back.joint_pos_rad + back.root_pos_m + back.root_quat_wxyz)
    assert type(back.stamp_secs) is float and back.stamp_secs == 3.0


def test_numpy_values_encode():
    np = pytest.importorskip("numpy")
    m = M.replace(M.sample_motion_frame(), joint_pos_rad=np.linspace(-1, 1, 23), seq=np.uint64(9))
    back = M.decode(M.encode(m))
    assert back.joint_pos_rad == list(np.linspace(-1, 1, 23)) and back.seq == 9


def test_shortest_float_widths_decode():
    # ciborium (Rust) writes floats in their shortest lossless width (f16/f32/f64).
    msg = M.sample_twin_state()
    version, kind, body = cbor2.loads(M.encode(msg))
    payload = cbor2.dumps([version, kind, body], canonical=True)
    assert b"\xf9" in payload  # some half floats present
    assert M.decode(payload) == msg
    for msg in M.sample_messages():  # nested look-ahead frames included
        version, kind, body = cbor2.loads(M.encode(msg))
        assert M.decode(cbor2.dumps([version, kind, body], canonical=True)) == msg


def test_u64_limits():
    m = M.replace(M.sample_motion_frame(), seq=M.U64_MAX)
    assert M.decode(M.encode(m)).seq == M.U64_MAX
    with pytest.raises(ValueError):
        M.encode(M.replace(m, seq=-1))
    with pytest.raises(ValueError):
        M.encode(M.replace(m, seq=M.U64_MAX + 1))
    with pytest.raises(TypeError):
        M.encode(M.replace(m, seq=1.0))
    too_big = reencode(M.encode(m), lambda b: b.update(seq=M.U64_MAX + 1))
    expect(too_big, "malformed")
    negative = reencode(M.encode(m), lambda b: b.update(seq=-1))
    expect(negative, "malformed")


def test_encode_check_validates():
    m = M.replace(M.sample_motion_frame(), joint_pos_rad=[0.0] * 22)
    M.encode(m)  # like Rust: encoding does not validate
    with pytest.raises(SchemaError):
        M.encode(m, check=True)


# ---------------------------------------------------------------- values


def test_nan_joint_is_rejected_with_its_index():
    m = M.sample_motion_frame()
    m.joint_pos_rad[5] = math.nan
    err = expect(M.encode(m), "bad_value", field="joint_pos_rad", index=5)
    assert "`joint_pos_rad`[5]" in str(err) and "NaN" in str(err)
    m = M.sample_motion_frame()
    m.root_pos_m[2] = math.inf
    expect(M.encode(m), "bad_value", field="root_pos_m", index=2)
    m = M.sample_motion_frame()
    m.keypoints_m[7] = -math.inf
    expect(M.encode(m), "bad_value", field="keypoints_m", index=7)


def test_out_of_range_values():
    m = M.sample_motion_frame()
    m.joint_pos_rad[3] = 1.0e4
    M.decode(M.encode(m))  # the limit itself is accepted
    m.joint_pos_rad[3] = 1.0e4 + 1e-9
    expect(M.encode(m), "bad_value", field="joint_pos_rad", index=3)
    # Stamps need only be finite: a source running for days is fine.
    M.decode(M.encode(M.replace(M.sample_motion_frame(), stamp_secs=3.0e5)))
    expect(M.encode(M.replace(M.sample_motion_frame(), stamp_secs=math.inf)), "bad_value",
           field="stamp_secs", index=0)
    m = M.sample_motion_frame()
    m.root_ang_vel_radps[1] = math.nan
    expect(M.encode(m), "bad_value", field="root_ang_vel_radps", index=1)
    m = M.sample_motion_frame()
    m.root_lin_vel_mps[0] = 2e4
    expect(M.encode(m), "bad_value", field="root_lin_vel_mps", index=0)


def test_twin_state_values():
    t = M.sample_twin_state()
    t.joint_torque_nm[22] = math.nan
    expect(M.encode(t), "bad_value", field="joint_torque_nm", index=22)
    t = M.sample_twin_state()
    t.base_ang_vel_radps[2] = math.inf
    expect(M.encode(t), "bad_value", field="base_ang_vel_radps", index=2)


def test_session_info_rates():
    s = M.replace(M.sample_session_info(), physics_hz=math.nan)
    expect(M.encode(s), "bad_value", field="rates", index=1)
    s = M.replace(M.sample_session_info(), joint_names=list(M.EXBODY2_JOINTS[:22]))
    expect(M.encode(s), "wrong_length", field="joint_names", expected=23, got=22)
    with pytest.raises(ValueError):
        M.encode(M.replace(M.sample_session_info(), schema_version=70000))


def test_velocity_command_limits():
    v = M.replace(M.sample_velocity_command(), vy_mps=-5.0)
    M.decode(M.encode(v))
    v = M.replace(M.sample_velocity_command(), vy_mps=-5.01)
    err = expect(M.encode(v), "bad_value", field="velocity", index=1)
    assert "`velocity`[1]" in str(err)
    v = M.replace(M.sample_velocity_command(), wz_radps=math.nan)
    expect(M.encode(v), "bad_value", field="velocity", index=2)
    # Like the Rust validate, an empty source is accepted for velocity commands.
    M.decode(M.encode(M.replace(M.sample_velocity_command(), source="")))


def test_empty_motion_source_is_rejected():
    err = expect(M.encode(M.replace(M.sample_motion_frame(), source="")), "invalid", field="source")
    assert "empty" in str(err)


# ---------------------------------------------------------------- lengths


def test_wrong_joint_count_is_rejected():
    m = M.sample_motion_frame()
    m.joint_pos_rad = m.joint_pos_rad[:22]
    err = expect(M.encode(m), "wrong_length", field="joint_pos_rad", expected=23, got=22)
    assert str(err) == "`joint_pos_rad` has 22 values, expected 23"
    m = M.replace(M.sample_motion_frame(), keypoints_m=[0.0] * 35)
    expect(M.encode(m), "wrong_length", field="keypoints_m", expected=36, got=35)
    t = M.sample_twin_state()
    t.joint_vel_radps.append(0.0)
    expect(M.encode(t), "wrong_length", field="joint_vel_radps", expected=23, got=24)


def test_fixed_arrays_of_wrong_length_are_malformed():
    # `[f64; 3]` is a type on the Rust side: a wrong length fails deserialisation.
    m = M.replace(M.sample_motion_frame(), root_pos_m=[0.0, 0.0])
    err = expect(M.encode(m), "malformed")
    assert "root_pos_m" in str(err)
    m = M.replace(M.sample_motion_frame(), root_quat_wxyz=[1.0, 0.0, 0.0, 0.0, 0.0])
    expect(M.encode(m), "malformed")
    t = M.replace(M.sample_twin_state(), foot_contact=[True])
    expect(M.encode(t), "malformed")


# ---------------------------------------------------------------- quaternions


def test_bad_quaternion_is_rejected():
    m = M.replace(M.sample_motion_frame(), root_quat_wxyz=[0.0, 0.0, 0.0, 0.0])
    err = expect(M.encode(m), "invalid", field="root_quat_wxyz")
    assert "norm 0.000000" in str(err)
    m = M.replace(M.sample_motion_frame(), root_quat_wxyz=[1.002, 0.0, 0.0, 0.0])
    expect(M.encode(m), "invalid", field="root_quat_wxyz")
    m = M.replace(M.sample_motion_frame(), root_quat_wxyz=[1.0009, 0.0, 0.0, 0.0])
    M.decode(M.encode(m))
    m = M.replace(M.sample_motion_frame(), root_quat_wxyz=[0.5, 0.5, 0.5, 0.5])
    M.decode(M.encode(m))
    m = M.replace(M.sample_motion_frame(), root_quat_wxyz=[1.0, math.nan, 0.0, 0.0])
    expect(M.encode(m), "bad_value", field="root_quat_wxyz", index=1)
    t = M.replace(M.sample_twin_state(), base_quat_wxyz=[0.0, 0.0, 0.0, 2.0])
    expect(M.encode(t), "invalid", field="base_quat_wxyz")


# ---------------------------------------------------------------- envelope


def test_version_and_kind_are_checked():
    m = M.sample_motion_frame()
    body = M.to_body(m)
    err = expect(cbor2.dumps([2, "motion_frame", body]), "version", got=2)
    assert "schema version 2" in str(err)
    expect(cbor2.dumps([0, "motion_frame", body]), "version", got=0)
    expect(cbor2.dumps([1, "teleport", body]), "unknown_kind", got="teleport")
    expect(cbor2.dumps([1, "teleport", body]), "unknown_kind", M.MotionFrame, got="teleport")
    expect(M.encode(m), "wrong_kind", M.TwinState, expected="twin_state", got="motion_frame")
    expect(cbor2.dumps(["1", "motion_frame", body]), "malformed")
    expect(cbor2.dumps([1.0, "motion_frame", body]), "malformed")
    expect(cbor2.dumps([-1, "motion_frame", body]), "malformed")
    expect(cbor2.dumps([1, 5, body]), "malformed")
    expect(cbor2.dumps([1, "motion_frame"]), "malformed")
    expect(cbor2.dumps({"v": 1}), "malformed")
    expect(cbor2.dumps([1, "motion_frame", [1, 2, 3]]), "malformed")
    with pytest.raises(SchemaError):
        M.peek_kind(cbor2.dumps([1, "teleport", {}]))
    with pytest.raises(SchemaError):
        M.peek_kind(cbor2.dumps([3, "control", {}]))


@pytest.mark.parametrize("msg", M.sample_messages(), ids=lambda m: type(m).KIND)
def test_truncated_payloads_are_schema_errors(msg):
    good = M.encode(msg)
    for n in range(len(good)):
        with pytest.raises(SchemaError):
            M.decode(good[:n])
        with pytest.raises(SchemaError):
            M.decode(good[:n], type(msg))


def test_garbage_is_a_schema_error():
    err = expect(b"hello", "malformed", M.MotionFrame)
    assert "motion_frame" in str(err)
    for junk in [b"", b"\xff", b"\x00", b"\x9f", b"\xbf\xff", b"\x7f\xff", b"\xc0\x00",
                 b"\x1b\xff\xff\xff\xff\xff\xff\xff\xff", b"\x5b\xff\xff\xff\xff\xff\xff\xff\xff",
                 b"\x83\x01\x6cmotion_frame\xa1\x63seq\x62\xff\xfe"]:
        with pytest.raises(SchemaError):
            M.decode(junk)
    rng = random.Random(7)
    good = M.encode(M.sample_motion_frame())
    for _ in range(300):
        n = rng.randrange(1, 64)
        with pytest.raises(SchemaError):
            M.decode(bytes(rng.randrange(256) for _ in range(n)))
        # Flip one byte of a good payload: either still valid or a SchemaError.
        b = bytearray(good)
        b[rng.randrange(len(b))] = rng.randrange(256)
        try:
            M.decode(bytes(b))
        except SchemaError:
            pass


def test_deep_nesting_is_a_schema_error():
    with pytest.raises(SchemaError):
        M.decode(b"\x81" * 100_000)


# ---------------------------------------------------------------- field types


def test_wrong_field_types_are_malformed():
    good = M.encode(M.sample_motion_frame())
    cases = {
        "seq": "x",
        "joint_pos_rad": "q",
        "stamp_secs": 1,  # an integer where a float belongs (Rust refuses it)
        "label": 3,
        "source": b"bytes",
        "root_pos_m": [0.0, 0.0, "z"],
        "keypoints_m": {"a": 1},
    }
    for name, value in cases.items():
        err = expect(reencode(good, lambda b: b.update({name: value})), "malformed")
        assert name in str(err), str(err)
    err = expect(reencode(good, lambda b: b["joint_pos_rad"].__setitem__(4, True)), "malformed")
    assert "joint_pos_rad[4]" in str(err)
    tgood = M.encode(M.sample_twin_state())
    expect(reencode(tgood, lambda b: b.update(paused=1)), "malformed")
    expect(reencode(tgood, lambda b: b.update(tick=True)), "malformed")
    expect(reencode(tgood, lambda b: b.update(foot_contact=[1, 0])), "malformed")
    sgood = M.encode(M.sample_session_info())
    expect(reencode(sgood, lambda b: b.update(joint_names=list(range(23)))), "malformed")
    expect(reencode(sgood, lambda b: b.update(schema_version=70000)), "malformed")


def test_missing_and_extra_fields():
    good = M.encode(M.sample_motion_frame())
    err = expect(reencode(good, lambda b: b.pop("seq")), "malformed")
    assert "missing field `seq`" in str(err)
    expect(reencode(good, lambda b: b.pop("joint_pos_rad")), "malformed")
    # Missing Option fields are None and unknown fields are ignored, as with serde.
    m = M.decode(reencode(good, lambda b: (b.pop("keypoints_m"), b.pop("label"), b.update(extra=1))))
    assert m.keypoints_m is None and m.label is None
    # A non-text key is refused.
    expect(reencode(good, lambda b: b.update({7: 1.0})), "malformed")


# ---------------------------------------------------------------- wrists, contacts, look-ahead


def _lookahead(dt: float, **changes) -> "M.LookaheadFrame":
    f = M.replace(M.sample_motion_frame().lookahead[0], dt_secs=dt)
    return M.replace(f, **changes)


def test_wrist_targets_length_and_values():
    m = M.replace(M.sample_motion_frame(), wrist_pos_rad=[0.0] * 5)
    err = expect(M.encode(m), "wrong_length", field="wrist_pos_rad", expected=6, got=5)
    assert str(err) == "`wrist_pos_rad` has 5 values, expected 6"
    expect(M.encode(M.replace(m, wrist_pos_rad=[0.0] * 7)), "wrong_length", field="wrist_pos_rad",
           expected=6, got=7)
    m = M.sample_motion_frame()
    m.wrist_pos_rad[4] = math.nan
    expect(M.encode(m), "bad_value", field="wrist_pos_rad", index=4)
    M.decode(M.encode(M.replace(M.sample_motion_frame(), wrist_pos_rad=None)))


def test_foot_contact_types():
    good = M.encode(M.sample_motion_frame())
    assert M.decode(good).foot_contact == [True, False]
    expect(M.encode(M.replace(M.sample_motion_frame(), foot_contact=[True])), "malformed")
    err = expect(reencode(good, lambda b: b.update(foot_contact=[1, 0])), "malformed")
    assert "foot_contact[0]" in str(err)
    expect(reencode(good, lambda b: b.update(foot_contact=True)), "malformed")
    assert M.decode(reencode(good, lambda b: b.update(foot_contact=None))).foot_contact is None


def test_lookahead_frame_count():
    frames = [_lookahead(0.02 * (i + 1)) for i in range(M.MAX_LOOKAHEAD_FRAMES)]
    m = M.replace(M.sample_motion_frame(), lookahead=frames)
    assert M.decode(M.encode(m)) == m  # 16 is the limit itself
    m = M.replace(m, lookahead=frames + [_lookahead(0.02 * 17)])
    err = expect(M.encode(m), "wrong_length", field="lookahead", expected=16, got=17)
    assert str(err) == "`lookahead` has 17 values, expected 16"


def test_lookahead_dt_must_ascend_within_the_horizon():
    def with_dts(*dts):
        return M.replace(M.sample_motion_frame(), lookahead=[_lookahead(dt) for dt in dts])

    M.decode(M.encode(with_dts(0.02, 0.1, M.MAX_LOOKAHEAD_SECS)))
    err = expect(M.encode(with_dts(0.02, 0.1, 0.1)), "bad_value", field="lookahead.dt_secs",
                 index=2, value=0.1)
    assert "`lookahead.dt_secs`[2]" in str(err)
    expect(M.encode(with_dts(0.1, 0.05)), "bad_value", field="lookahead.dt_secs", index=1)
    expect(M.encode(with_dts(0.0)), "bad_value", field="lookahead.dt_secs", index=0)
    expect(M.encode(with_dts(-0.02)), "bad_value", field="lookahead.dt_secs", index=0)
    expect(M.encode(with_dts(0.02, 5.0 + 1e-9)), "bad_value", field="lookahead.dt_secs", index=1)
    expect(M.encode(with_dts(math.nan)), "bad_value", field="lookahead.dt_secs", index=0)
    expect(M.encode(with_dts(0.02, math.inf)), "bad_value", field="lookahead.dt_secs", index=1)


def test_lookahead_frame_values():
    def one(**changes):
        return M.encode(M.replace(M.sample_motion_frame(), lookahead=[_lookahead(0.02, **changes)]))

    err = expect(one(root_quat_wxyz=[0.0, 0.0, 0.0, 0.0]), "invalid", field="lookahead.root_quat_wxyz")
    assert "norm 0.000000" in str(err)
    expect(one(root_quat_wxyz=[1.0, 0.0, math.nan, 0.0]), "bad_value",
           field="lookahead.root_quat_wxyz", index=2)
    M.decode(one(root_quat_wxyz=[0.5, 0.5, 0.5, 0.5]))
    expect(one(joint_pos_rad=[0.0] * 22), "wrong_length", field="lookahead.joint_pos_rad",
           expected=23, got=22)
    expect(one(wrist_pos_rad=[0.0] * 3), "wrong_length", field="lookahead.wrist_pos_rad",
           expected=6, got=3)
    expect(one(root_pos_m=[0.0, math.inf, 0.0]), "bad_value", field="lookahead.root_pos_m", index=1)
    expect(one(root_lin_vel_mps=[0.0, 0.0, 2e4]), "bad_value", field="lookahead.root_lin_vel_mps",
           index=2)
    expect(one(root_ang_vel_radps=[math.nan, 0.0, 0.0]), "bad_value",
           field="lookahead.root_ang_vel_radps", index=0)
    # `[f64; 3]` inside a look-ahead frame is a type too.
    err = expect(one(root_pos_m=[0.0, 0.0]), "malformed")
    assert "lookahead[0].root_pos_m" in str(err)


def test_lookahead_wire_types():
    good = M.encode(M.sample_motion_frame())
    # A Vec is never null (only a missing key takes the default).
    expect(reencode(good, lambda b: b.update(lookahead=None)), "malformed")
    expect(reencode(good, lambda b: b.update(lookahead={"dt_secs": 0.1})), "malformed")
    expect(reencode(good, lambda b: b.update(lookahead=[1.0])), "malformed")
    err = expect(reencode(good, lambda b: b["lookahead"][0].pop("dt_secs")), "malformed")
    assert "missing field `dt_secs`" in str(err) and "lookahead[0]" in str(err)
    expect(reencode(good, lambda b: b["lookahead"][0].update(dt_secs=1)), "malformed")
    # The Option fields of a look-ahead frame may be missing; unknown keys are ignored.
    m = M.decode(reencode(good, lambda b: [b["lookahead"][0].pop(k) for k in
                                           ("wrist_pos_rad", "root_lin_vel_mps", "root_ang_vel_radps")]
                          + [b["lookahead"][0].update(extra=1)]))
    f = m.lookahead[0]
    assert (f.wrist_pos_rad, f.root_lin_vel_mps, f.root_ang_vel_radps) == (None, None, None)
    with pytest.raises(TypeError):
        M.encode(M.replace(M.sample_motion_frame(), lookahead=[{"dt_secs": 0.1}]))
    with pytest.raises(TypeError):
        M.encode(M.replace(M.sample_motion_frame(), lookahead=[{"dt_secs": 0.1}]), check=True)
    with pytest.raises(TypeError):
        M.encode(M.replace(M.sample_motion_frame(), lookahead=M.sample_motion_frame().lookahead[0]))


def test_motion_frame_from_an_older_build_still_decodes():
    """Recordings and sources from before wrists, contacts and look-ahead."""
    old = reencode(M.encode(M.sample_motion_frame()),
                   lambda b: [b.pop(k) for k in ("wrist_pos_rad", "foot_contact", "lookahead")])
    assert set(cbor2.loads(old)[2]) == {
        "source", "seq", "stamp_secs", "label", "root_pos_m", "root_quat_wxyz", "joint_pos_rad",
        "root_lin_vel_mps", "root_ang_vel_radps", "keypoints_m",
    }
    m = M.decode(old, M.MotionFrame)
    assert (m.wrist_pos_rad, m.foot_contact, m.lookahead) == (None, None, [])
    assert m == M.replace(M.sample_motion_frame(), wrist_pos_rad=None, foot_contact=None, lookahead=[])
    # A default-constructed frame has the same defaults.
    assert M.MotionFrame(source="s", seq=0, stamp_secs=0.0, root_pos_m=[0.0] * 3,
                         root_quat_wxyz=[1.0, 0.0, 0.0, 0.0], joint_pos_rad=[0.0] * 23).lookahead == []


def test_ahead():
    m = M.sample_motion_frame()
    a = m.ahead(0.02, 1e-6)
    la = m.lookahead[0]
    assert a.stamp_secs == m.stamp_secs + 0.02 and a.seq == m.seq and a.label == m.label
    assert (a.root_pos_m, a.joint_pos_rad, a.root_lin_vel_mps) == (
        la.root_pos_m, la.joint_pos_rad, la.root_lin_vel_mps)
    assert (a.keypoints_m, a.foot_contact, a.lookahead, a.wrist_pos_rad) == (None, None, [], None)
    M.validate(a)
    assert m.ahead(0.04, 1e-3) is None
    assert m.ahead(0.021, 2e-3) is not None


# ---------------------------------------------------------------- human pose


def test_human_pose_frame_joint_count():
    h = M.replace(M.sample_human_pose_frame(), joints_m=[0.0] * 69)
    err = expect(M.encode(h), "wrong_length", M.HumanPoseFrame, field="joints_m", expected=72, got=69)
    assert str(err) == "`joints_m` has 69 values, expected 72"
    h = M.replace(M.sample_human_pose_frame(), joint_rot_wxyz=[1.0, 0.0, 0.0, 0.0] * 23)
    expect(M.encode(h), "wrong_length", field="joint_rot_wxyz", expected=96, got=92)
    M.decode(M.encode(M.replace(h, joint_rot_wxyz=[1.0, 0.0, 0.0, 0.0] * 24)))
    h = M.replace(M.sample_human_pose_frame(), confidence=[0.5] * 25)
    expect(M.encode(h), "wrong_length", field="confidence", expected=24, got=25)


def test_human_pose_frame_values():
    h = M.sample_human_pose_frame()
    h.joints_m[10] = 3.0
    M.decode(M.encode(h))  # 3 m itself is accepted
    h.joints_m[10] = -3.0001
    err = expect(M.encode(h), "bad_value", field="joints_m", index=10, value=-3.0001)
    assert "`joints_m`[10]" in str(err)
    h = M.sample_human_pose_frame()
    h.joints_m[4] = math.nan
    expect(M.encode(h), "bad_value", field="joints_m", index=4)
    h = M.sample_human_pose_frame()
    h.confidence[7] = 1.01
    expect(M.encode(h), "bad_value", field="confidence", index=7, value=1.01)
    h.confidence[7] = -0.1
    expect(M.encode(h), "bad_value", field="confidence", index=7)
    h.confidence[7] = math.nan
    expect(M.encode(h), "bad_value", field="confidence", index=7)
    h.confidence[7] = 0.0
    h.confidence[8] = 1.0
    M.decode(M.encode(h))
    h = M.sample_human_pose_frame()
    h.joint_rot_wxyz = [1.0, 0.0, 0.0, 0.0] * 24
    h.joint_rot_wxyz[9] = math.inf
    expect(M.encode(h), "bad_value", field="joint_rot_wxyz", index=9)
    # The root is a world position: only finite and within MAX_ABS_VALUE.
    M.decode(M.encode(M.replace(M.sample_human_pose_frame(), root_pos_m=[50.0, -20.0, 1.0])))
    expect(M.encode(M.replace(M.sample_human_pose_frame(), root_pos_m=[0.0, math.nan, 0.0])),
           "bad_value", field="root_pos_m", index=1)
    expect(M.encode(M.replace(M.sample_human_pose_frame(), capture_stamp_secs=math.inf)),
           "bad_value", field="capture_stamp_secs", index=0)
    err = expect(M.encode(M.replace(M.sample_human_pose_frame(), source="")), "invalid", field="source")
    assert "empty" in str(err)


def test_human_pose_frame_wire():
    good = M.encode(M.sample_human_pose_frame())
    assert M.peek_kind(good) == "human_pose_frame"
    expect(good, "wrong_kind", M.MotionFrame, expected="motion_frame", got="human_pose_frame")
    expect(M.encode(M.sample_motion_frame()), "wrong_kind", M.HumanPoseFrame,
           expected="human_pose_frame", got="motion_frame")
    # Fields with a serde default may be missing: camera_frame false, the Options None.
    h = M.decode(reencode(
        good, lambda b: [b.pop(k) for k in ("camera_frame", "joint_rot_wxyz", "confidence")]))
    assert (h.camera_frame, h.joint_rot_wxyz, h.confidence) == (False, None, None)
    err = expect(reencode(good, lambda b: b.pop("joints_m")), "malformed")
    assert "missing field `joints_m`" in str(err) and "human_pose_frame" in str(err)
    expect(reencode(good, lambda b: b.update(camera_frame=1)), "malformed")
    expect(reencode(good, lambda b: b.update(capture_stamp_secs=12)), "malformed")
    expect(reencode(good, lambda b: b.update(root_pos_m=[0.0, 0.0])), "malformed")


# ---------------------------------------------------------------- control


def test_control_wire_form_is_tagged_by_op():
    c = M.Control(sender="v", seq=1, command=M.ControlCommand.select_policy("p"))
    assert cbor2.loads(M.encode(c))[2]["command"] == {"op": "select_policy", "name": "p"}
    c = M.Control(sender="v", seq=1, command=M.ControlCommand.pause())
    assert cbor2.loads(M.encode(c))[2]["command"] == {"op": "pause"}
    # A plain dict is accepted as the command when encoding.
    c = M.Control(sender="v", seq=2, command={"op": "select_source", "name": "cam0"})
    assert M.decode(M.encode(c)).command == M.ControlCommand("select_source", "cam0")


def test_control_validation():
    good = M.encode(M.sample_controls()[3])
    err = expect(reencode(good, lambda b: b["command"].update(name="")), "invalid",
                 field="command.name")
    assert "empty source" in str(err)
    # An empty policy name means "automatic choice": accepted.
    M.decode(M.encode(M.Control(sender="v", seq=0, command=M.ControlCommand.select_policy(""))))
    expect(reencode(good, lambda b: b["command"].update(op="teleport")), "malformed")
    expect(reencode(good, lambda b: b["command"].pop("name")), "malformed")
    expect(reencode(good, lambda b: b["command"].pop("op")), "malformed")
    expect(reencode(good, lambda b: b["command"].update(name=5)), "malformed")
    expect(reencode(good, lambda b: b.update(command="pause")), "malformed")
    # Extra entries on a unit variant are ignored (serde's internally tagged enums).
    pause = M.encode(M.sample_controls()[0])
    c = M.decode(reencode(pause, lambda b: b["command"].update(name="x")))
    assert c.command == M.ControlCommand.pause()
    with pytest.raises(ValueError):
        M.encode(M.Control(sender="v", seq=0, command=M.ControlCommand("teleport")))
    with pytest.raises(ValueError):
        M.encode(M.Control(sender="v", seq=0, command=M.ControlCommand("pause", "x")))



def _ctl(command) -> bytes:
    return M.encode(M.Control(sender="v", seq=0, command=command))


def test_recording_and_replay_controls():
    """The same rules as `set_speed_is_checked` in server/schema/src/tests.rs."""
    assert cbor2.loads(_ctl(M.ControlCommand.seek(7)))[2]["command"] == {"op": "seek", "tick": 7}
    assert cbor2.loads(_ctl(M.ControlCommand.set_speed(2)))[2]["command"] == {"op": "set_speed", "factor": 2.0}
    assert cbor2.loads(_ctl(M.ControlCommand.start_recording()))[2]["command"] == {"op": "start_recording"}
    for ok in (0.01, 1.0, 2.5, M.MAX_REPLAY_SPEED):
        assert M.decode(_ctl(M.ControlCommand.set_speed(ok))).command.factor == ok
    for bad in (0.0, -1.0, M.MAX_REPLAY_SPEED + 0.001, math.nan, math.inf):
        err = expect(_ctl(M.ControlCommand.set_speed(bad)), "invalid", field="command.factor")
        assert M._fmt_float(bad) in str(err), str(err)
    seek = _ctl(M.ControlCommand.seek(7))
    expect(reencode(seek, lambda b: b["command"].pop("tick")), "malformed")
    expect(reencode(seek, lambda b: b["command"].update(tick=-3)), "malformed")
    expect(reencode(seek, lambda b: b["command"].update(tick=1.5)), "malformed")
    with pytest.raises(ValueError):
        _ctl(M.ControlCommand("pause", tick=3))
    with pytest.raises(ValueError):
        _ctl(M.ControlCommand.seek(-1))


def test_session_info_from_an_older_build_still_decodes():
    old = reencode(M.encode(M.sample_session_info()),
                   lambda b: [b.pop(k) for k in ("clip_from_tick", "clips", "replay")])
    s = M.decode(old, M.SessionInfo)
    assert (s.clip_from_tick, s.clips, s.replay) == (None, [], None)
    bad = M.sample_session_info()
    bad.replay.speed = math.nan
    expect(M.encode(bad), "bad_value", field="replay.speed")
    expect(reencode(M.encode(M.sample_session_info()), lambda b: b["replay"].pop("tick")), "malformed")


# ---------------------------------------------------------------- keys


def test_keys():
    k = M.Keys("exbody/")
    assert k.prefix == "exbody"
    assert k.motion("cam0") == "exbody/motion/cam0"
    assert k.motion_all() == "exbody/motion/*"
    assert k.human("webcam") == "exbody/human/webcam"
    assert k.human_all() == "exbody/human/*"
    assert k.source_of("exbody/human/webcam") == "webcam"
    assert k.cmd_vel("joy") == "exbody/cmd_vel/joy"
    assert k.cmd_vel_all() == "exbody/cmd_vel/*"
    assert k.control() == "exbody/control"
    assert k.twin_state() == "exbody/twin/state"
    assert k.session_info() == "exbody/session/info"
    assert k.source_of("exbody/motion/cam0") == "cam0"
    assert k.source_of("exbody/cmd_vel/joy") == "joy"
    assert k.source_of("exbody/motion/a/b") is None
    assert k.source_of("exbody/motion/") is None
    assert k.source_of("other/motion/cam0") is None
    assert k.source_of("exbodyx/motion/cam0") is None
    assert M.Keys() == M.Keys("exbody")


# ---------------------------------------------------------------- the Rust schema, field by field

GOLDEN = __import__("pathlib").Path(__file__).resolve().parents[2] / "tests" / "golden"


def _golden(name: str) -> list[tuple[str, bytes]]:
    return [(k, bytes.fromhex(h)) for k, h in (line.split(" ", 1) for line in (GOLDEN / name).read_text().splitlines())]


def _field_names(cls) -> set[str]:
    return {name for name, _ in cls.FIELDS}


def test_golden_rust_samples_decode_to_ours_field_by_field():
    """`tests/golden/schema_rust.txt` is the Rust samples' encoding (its test keeps it current):
    every key of each Rust body is a field of the mirror and every mirror field is in the body
    (nothing added on one side only), recursively for nested structs, and the decoded message
    equals the mirror's own sample."""
    import os
    ours = M.sample_messages()
    if os.environ.get("EXBODY_WRITE_GOLDEN") == "1":
        (GOLDEN / "schema_python.txt").write_text("".join(f"{type(m).KIND} {M.encode(m).hex()}\n" for m in ours))
    rust = _golden("schema_rust.txt")
    assert [k for k, _ in rust] == [type(m).KIND for m in ours], "the two sides' sample lists differ"

    def same_keys(path: str, body, cls) -> None:
        assert isinstance(body, dict), path
        keys = set(body)
        if cls is M.ControlCommand:
            return
        assert keys == _field_names(cls), f"{path}: Rust has {sorted(keys - _field_names(cls))} only, " \
                                          f"the mirror {sorted(_field_names(cls) - keys)} only"
        for name, spec in cls.FIELDS:
            t = spec[0].removeprefix("opt_")
            if t == "struct" and body[name] is not None:
                same_keys(f"{path}.{name}", body[name], spec[1])
            if t == "struct_vec":
                for i, item in enumerate(body[name]):
                    same_keys(f"{path}.{name}[{i}]", item, spec[1])

    for (kind, payload), mine in zip(rust, ours):
        _, k, body = cbor2.loads(payload)
        assert k == kind
        same_keys(kind, body, type(mine))
        assert M.decode(payload, type(mine)) == mine, kind


def test_golden_python_samples_are_committed_for_the_rust_side():
    """The mirror's own encodings, which the Rust test decodes to its samples."""
    committed = _golden("schema_python.txt")
    assert [(type(m).KIND, M.encode(m)) for m in M.sample_messages()] == committed, \
        "regenerate: EXBODY_WRITE_GOLDEN=1 pytest motion_sources/tests/test_msgs.py -k golden"


def test_vr_frames_and_health_reports_are_checked_like_the_rust_side():
    ok = M.sample_vr_pose_frame()
    assert M.decode(M.encode(ok, check=True), M.VrPoseFrame) == ok
    bad_frames = [
        M.replace(ok, head=M.XrPose(pos_m=[0.0, math.nan, 0.0], quat_wxyz=[1.0, 0.0, 0.0, 0.0])),
        M.replace(ok, left_hand=M.XrPose(pos_m=[0.0, 1.0, -80.0], quat_wxyz=[1.0, 0.0, 0.0, 0.0])),
        M.replace(ok, right_hand=M.XrPose(pos_m=[0.0, 1.0, 0.0], quat_wxyz=[0.0, 0.0, 0.0, 0.0])),
        M.replace(ok, left_stick=[0.0, -1.5]),
        M.replace(ok, source=""),
    ]
    for bad in bad_frames:
        with pytest.raises(M.SchemaError):
            M.validate(bad)
    h = M.sample_source_health()
    assert M.decode(M.encode(h, check=True), M.SourceHealth) == h
    for bad in [M.replace(h, state=""), M.replace(h, detail="x" * 500), M.replace(h, fps=-1.0),
                M.replace(h, latency_ms=math.nan), M.replace(h, stamp_secs=math.inf)]:
        with pytest.raises(M.SchemaError):
            M.validate(bad)
    assert M.Keys().vr("quest") == "exbody/vr/quest" and M.Keys().health("cam0") == "exbody/health/cam0"


def test_link_poses_are_checked_like_the_rust_side():
    ok = M.sample_link_poses()
    assert M.decode(M.encode(ok, check=True), M.LinkPoses) == ok
    assert ok.pose("twin", 1) == ([0.1, -0.12, 0.7], [0.6, 0.8, 0.0, 0.0])
    bad = [
        M.replace(ok, twin=ok.twin[:-1]),
        M.replace(ok, reference=ok.reference[:2] + [math.nan] + ok.reference[3:]),
        M.replace(ok, twin=ok.twin[:10] + [0.0] + ok.twin[11:]),  # a quaternion of norm 0.8
        M.replace(ok, links=["pelvis", ""]),
        M.replace(ok, links=["l"] * (M.MAX_LINKS + 1), twin=[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0] * (M.MAX_LINKS + 1),
                  reference=[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0] * (M.MAX_LINKS + 1)),
    ]
    for msg in bad:
        with pytest.raises(M.SchemaError):
            M.decode(M.encode(msg))
