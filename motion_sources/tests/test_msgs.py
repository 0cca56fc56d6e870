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
        "motion_frame", "velocity_command", "control", "twin_state", "session_info"
    )
    assert len(M.EXBODY2_JOINTS) == 23 and len(set(M.EXBODY2_JOINTS)) == 23
    assert len(M.KEY_BODIES) == 12
    assert M.SCHEMA_VERSION == 1


def test_envelope_layout():
    payload = M.encode(M.sample_velocity_command())
    version, kind, body = cbor2.loads(payload)
    assert (version, kind) == (1, "velocity_command")
    assert body == {"source": "joystick", "seq": 7, "vx_mps": 0.5, "vy_mps": -0.1, "wz_radps": 0.25}
    m = cbor2.loads(M.encode(M.replace(M.sample_motion_frame(), label=None, keypoints_m=None)))[2]
    assert m["label"] is None and m["keypoints_m"] is None
    assert list(m) == [name for name, _ in M.MotionFrame.FIELDS]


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
