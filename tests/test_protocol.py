import json

import numpy as np
import pytest

from cds_service.errors import ProtocolError
from cds_service.service.protocol import (
    MAX_JSON_BYTES,
    MAX_JSON_DEPTH,
    Keys,
    decode_grasp,
    decode_joint_command,
    decode_joint_state,
    decode_json,
    decode_reset,
    decode_target,
    encode_joint_command,
    encode_joint_state,
    encode_json,
    excerpt,
    seq_after,
)


def test_joint_streams_round_trip_exactly():
    q, v = np.linspace(-1, 1, 60), np.linspace(0, 2, 60)
    s = decode_joint_state(encode_joint_state(7, 1.25, q, v), 60)
    assert s.seq == 7 and s.time == 1.25
    np.testing.assert_array_equal(s.positions, q)
    np.testing.assert_array_equal(s.velocities, v)
    c = decode_joint_command(encode_joint_command(3, 7, 1.25, q), 60)
    assert (c.seq, c.state_seq, c.time) == (3, 7, 1.25)
    np.testing.assert_array_equal(c.positions, q)
    assert len(encode_joint_state(1, 0.0, q)) == 24 + 16 * 60


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"", "shorter than the 24-byte header"),
        (b"XXXX" + bytes(20), "bad magic"),
        (encode_joint_state(1, 0.0, np.zeros(60))[:-1], "need exactly"),
        (encode_joint_state(1, 0.0, np.zeros(59)), "has 59 joints, the robot has 60"),
        (encode_joint_state(1, float("nan"), np.zeros(60)), "time is NaN"),
        (encode_joint_state(1, 0.0, np.r_[np.zeros(59), np.inf]), r"positions hold NaN or inf \(indices \[59\]\)"),
        ("text", "payload must be bytes"),
    ],
)
def test_bad_joint_states_are_refused_with_the_reason(payload, message):
    with pytest.raises(ProtocolError, match=message) as info:
        decode_joint_state(payload, 60, key="cds/icub/joint_state")
    assert info.value.key == "cds/icub/joint_state"


def test_wrong_version_is_refused():
    raw = bytearray(encode_joint_state(1, 0.0, np.zeros(2)))
    raw[4] = 9
    with pytest.raises(ProtocolError, match="protocol version 9"):
        decode_joint_state(bytes(raw))


def test_target_and_grasp_messages():
    t = decode_target(encode_json({"position": [0.1, 0.2, 0.3], "quat": [0, 0, 0, 1], "seq": 4}))
    np.testing.assert_allclose(t.position, [0.1, 0.2, 0.3])
    assert t.seq == 4 and t.hold is False and t.stamp is None and t.object is None
    t = decode_target(encode_json({"position": [0.1, 0.2, 0.3], "object": [0.1, 0.2, 0.5]}))
    np.testing.assert_allclose(t.object, [0.1, 0.2, 0.5])
    assert decode_grasp(encode_json({"grasp": "pinch"})).grasp == "pinch"


@pytest.mark.parametrize(
    ("message", "reason"),
    [
        ({"position": [0, 0]}, "list of 3 numbers"),
        ({"position": [0, 0, True]}, "numbers only"),
        ({"position": [0, 0, 0], "quat": [0, 0, 0, 0.5]}, "unit quaternion"),
        ({"position": [0, 0, 0], "hold": "yes"}, "'hold' must be true or false"),
        ({"position": [0, 0, 0], "seq": -1}, r"'seq' must be an integer in \[0, 2\*\*53 - 1\]"),
        ({"position": [0, 0, 0], "seq": True}, "'seq' must be an integer"),
        ({"position": [0, 0, 0], "stamp": False}, "'stamp' must be a finite number"),
        ({"position": [0, 0, 0], "sender": ""}, "'sender' must be 1-64 printable ASCII"),
        ({"position": [0, 0, 0], "sender": "a b"}, "'sender' must be 1-64 printable ASCII"),
        ({"position": [0, 0, 101.0]}, r"'position' must lie within \+-100"),
        ({"position": [0, 0, 0], "object": [0, -1e300, 0]}, r"'object' must lie within \+-100"),
        ({"position": [0, 0, 0], "quat": [1e300, 0, 0, 0]}, r"'quat' must lie within"),
        ({"position": [0, 0, 0], "speed": 1}, r"unknown field\(s\) \['speed'\]"),
        ({"position": [0, 0, 0], "object": [0, 0]}, "'object' must be a list of 3 numbers"),
    ],
)
def test_bad_targets_name_the_field(message, reason):
    with pytest.raises(ProtocolError, match=reason):
        decode_target(encode_json(message))


def test_json_needs_an_object_with_the_version():
    with pytest.raises(ProtocolError, match="must be a JSON object"):
        decode_target(b"[1, 2]")
    with pytest.raises(ProtocolError, match="field 'v' must be 1"):
        decode_target(json.dumps({"position": [0, 0, 0]}).encode())
    with pytest.raises(ProtocolError, match="not valid JSON"):
        decode_target(b'{"v": 1, "position": [Infinity, 0, 0]}')


def test_status_encoding_turns_non_finite_into_null():
    assert json.loads(encode_json({"x": np.array([1.0, np.nan]), "y": np.float64(np.inf)})) == {
        "v": 1,
        "x": [1.0, None],
        "y": None,
    }


def test_keys_and_robot_id_validation():
    k = Keys("icub")
    assert k.joint_state == "cds/icub/joint_state" and k.query("health") == "cds/icub/query/health"
    with pytest.raises(ProtocolError, match="one non-empty key chunk"):
        Keys("a/b")


def test_joint_states_carry_the_senders_epoch_and_seq_wraps():
    q = np.zeros(3)
    s = decode_joint_state(encode_joint_state(2**32 + 5, 0.5, q, epoch=0xDEADBEEF))
    assert (s.seq, s.epoch) == (5, 0xDEADBEEF)
    assert decode_joint_state(encode_joint_state(1, 0.5, q)).epoch == 0  # the former padding: 0 names no session
    assert seq_after(1, 0) and seq_after(0, 2**32 - 1) and seq_after(5, 2**32 - 5)
    assert not seq_after(2**32 - 1, 5590) and not seq_after(7, 7) and not seq_after(6, 7)


def test_json_is_capped_in_size_and_nesting_before_it_is_parsed():
    with pytest.raises(ProtocolError, match=f"over the {MAX_JSON_BYTES}-byte limit"):
        decode_json(b" " * (MAX_JSON_BYTES + 1))
    deep = b'{"v": 1, "x": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    with pytest.raises(ProtocolError, match="over the"):
        decode_json(deep)
    nested = b'{"v": 1, "x": ' + b"[" * MAX_JSON_DEPTH + b"]" * MAX_JSON_DEPTH + b"}"
    with pytest.raises(ProtocolError, match=f"nested {MAX_JSON_DEPTH + 1} levels deep"):
        decode_json(nested)
    # Brackets inside strings are text, not nesting.
    assert decode_json(b'{"v": 1, "x": "' + b"[[[[[[[[[[[[" + b'\\"[[[["}')["x"].startswith("[[[")


@pytest.mark.parametrize(
    ("payload", "reason"),
    [
        (b'{"v": 1, "seq": ' + b"9" * 400 + b"}", "400 digits"),
        (b'{"v": 1, "seq": 9007199254740992}', "beyond"),
        (b'{"v": 1, "x": -1e999}', "beyond the range of a float"),
        (b'{"v": true}', "field 'v' must be 1, got True"),
        (b'{"v": 1.0}', "field 'v' must be 1, got 1.0"),
        (b'{"v": 1, "x": "\\ud800"}', None),  # a lone surrogate escape decodes (it is valid JSON)
        (b"\xff\xfe", "not valid JSON"),
    ],
)
def test_json_numbers_and_versions_are_bounded_and_only_rejections_escape(payload, reason):
    if reason is None:
        decode_json(payload)
        return
    with pytest.raises(ProtocolError, match=reason):
        decode_json(payload)


def test_errors_name_the_seq_of_the_message_they_reject():
    with pytest.raises(ProtocolError) as info:
        decode_target(encode_json({"position": [0, 0], "seq": 12}))
    assert info.value.seq == 12
    with pytest.raises(ProtocolError) as info:
        decode_joint_state(encode_joint_state(77, 0.0, np.r_[0.0, np.nan]), key="k")
    assert info.value.seq == 77
    assert decode_reset(encode_json({"seq": 3, "sender": "op"})).sender == "op"


def test_excerpts_say_what_they_leave_off():
    assert excerpt("abc", 5) == "abc"
    assert excerpt("x" * 1000, 10) == "x" * 10 + "... (990 more characters)"


def test_the_service_replies_are_read_past_the_input_cap():
    from cds_service.service.protocol import decode_reply

    big = encode_json({"joints": [f"joint_{i}" for i in range(1024)], "velocity_limits": [1.2345678] * 1024})
    assert len(big) > MAX_JSON_BYTES
    assert len(decode_reply(big)["joints"]) == 1024  # a query reply of a 1024-joint robot
    with pytest.raises(ProtocolError, match="over the 4096-byte limit"):
        decode_json(big)  # an input message of that size is refused


def test_typed_messages_take_what_a_user_has_and_check_it_as_the_decoder_does():
    from cds_service.service.protocol import GraspMsg, ResetMsg, TargetMsg

    t = TargetMsg([-0.37, 0.1, -0.035])
    assert isinstance(t.position, np.ndarray) and t.position.tolist() == [-0.37, 0.1, -0.035]
    assert (t.quat, t.hold, t.seq, t.stamp, t.object, t.sender) == (None, False, None, None, None, None)
    np.testing.assert_allclose(TargetMsg((0, 0, 0), quat=(0, 0, 0, 1.0005)).quat, [0, 0, 0, 1])  # normalised
    assert GraspMsg("pinch").seq is None and ResetMsg().seq is None
    for bad, field in [
        (lambda: TargetMsg([1.0, 2.0]), "'position' must be a list of 3 numbers"),
        (lambda: TargetMsg("abc"), "'position' must be a list of 3 numbers"),
        (lambda: TargetMsg([0.0, float("nan"), 0.0]), "'position' holds NaN or inf"),
        (lambda: TargetMsg([0, 0, 0], quat=[0, 0, 0, 2]), "'quat' must lie within"),
        (lambda: TargetMsg([0, 0, 0], quat=[0, 0, 0.5, 0.5]), "'quat' must be a unit quaternion"),
        (lambda: TargetMsg([0, 0, 0], hold=1), "'hold' must be true or false"),
        (lambda: TargetMsg([0, 0, 0], object=[0, 0]), "'object' must be a list of 3 numbers"),
        (lambda: GraspMsg(""), "'grasp' must be a non-empty string"),
    ]:
        with pytest.raises(ProtocolError, match=field):
            bad()
    # The decoder's errors still name the key and the message's seq.
    with pytest.raises(ProtocolError, match="'grasp' must be a non-empty string") as got:
        decode_grasp(encode_json({"grasp": 3, "seq": 7}), "cds/icub/grasp")
    assert (got.value.key, got.value.seq) == ("cds/icub/grasp", 7)
