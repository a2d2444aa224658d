"""The wire encoding: round trips, refusals with reasons, and schemas for every topic."""

import numpy as np
import orjson
import pytest

from bus.codec import decode, encode, schema_bytes
from bus.errors import DecodeError
from bus.messages import AttackFrame, Event, SensorFrame
from bus.topics import TOPICS, key, split_key
from tests.samples import sample_message


def test_every_topic_round_trips_its_message():
    for topic, msg_type in TOPICS.items():
        msg = sample_message(msg_type)
        back = decode(msg_type, encode(msg))
        for name in msg.__dataclass_fields__:
            a, b = getattr(msg, name), getattr(back, name)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b, err_msg=f"{topic}.{name}")
            else:
                assert a == b, f"{topic}.{name}"


def test_non_finite_values_survive_as_nan():
    frame = sample_message(SensorFrame)
    frame.q[3] = np.inf
    assert np.isnan(decode(SensorFrame, encode(frame)).q[3])


def test_joint_arrays_must_match_joint_names():
    data = orjson.loads(encode(sample_message(SensorFrame)))
    data["dq"] = data["dq"][:-1]
    with pytest.raises(DecodeError, match=r"SensorFrame.dq: expected shape \(12,\), got \(11,\)"):
        decode(SensorFrame, orjson.dumps(data))


@pytest.mark.parametrize("element", ["25", "1e2", True, False, [1.0], {"x": 1}])
def test_an_array_element_that_is_not_a_number_is_refused(element):
    # numpy's float conversion took "25" as 25.0 and true as 1.0 (found by fuzzing, 2026-12-25): a scalar "25"
    # was refused, the same in an array was applied
    data = orjson.loads(encode(sample_message(SensorFrame)))
    data["q"][4] = element
    with pytest.raises(DecodeError, match=r"SensorFrame.q: expected an array of float64.*not numbers|shape"):
        decode(SensorFrame, orjson.dumps(data))
    data["q"][4] = None   # null stays what a non-finite number is sent as
    assert np.isnan(decode(SensorFrame, orjson.dumps(data)).q[4])


def test_missing_unknown_and_mistyped_fields_are_named():
    data = orjson.loads(encode(sample_message(Event)))
    with pytest.raises(DecodeError, match="missing required field 'kind'"):
        decode(Event, orjson.dumps({k: v for k, v in data.items() if k != "kind"}))
    with pytest.raises(DecodeError, match=r"unknown key\(s\) \['colour'\]"):
        decode(Event, orjson.dumps(data | {"colour": "red"}))
    with pytest.raises(DecodeError, match=r"Event\.kind: expected one of"):
        decode(Event, orjson.dumps(data | {"kind": "explosion"}))
    with pytest.raises(DecodeError, match=r"Event\.tick: expected an integer"):
        decode(Event, orjson.dumps(data | {"tick": "3"}))


def test_truncated_and_garbage_payloads_are_decode_errors():
    payload = encode(sample_message(AttackFrame))
    with pytest.raises(DecodeError, match="not valid JSON"):
        decode(AttackFrame, payload[: len(payload) // 2])
    with pytest.raises(DecodeError, match="not valid JSON"):
        decode(AttackFrame, b"\x00\xff garbage")
    with pytest.raises(DecodeError, match="expected a table of fields"):
        decode(AttackFrame, b"[1, 2, 3]")


def test_schema_describes_every_field_and_refuses_extras():
    for msg_type in TOPICS.values():
        schema = orjson.loads(schema_bytes(msg_type))
        assert schema["title"] == f"locokit.{msg_type.__name__}"
        assert set(schema["properties"]) == set(msg_type.__dataclass_fields__)
        assert schema["additionalProperties"] is False
    frame = orjson.loads(schema_bytes(SensorFrame))
    assert frame["properties"]["imu_quat"]["minItems"] == 4


def test_keys_follow_the_contract():
    assert key("a1", "sensors") == "locokit/a1/sensors"
    assert split_key("locokit/anymal_c/attack/applied") == ("anymal_c", "attack/applied")
    with pytest.raises(Exception, match="expected one of"):
        key("a1", "sensor")
