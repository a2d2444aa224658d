"""The in-process transport: delivery, inbox semantics and malformed payloads."""

from bus.inproc import InProcessTransport
from bus.messages import Event, TwistCommand
from bus.topics import TOPICS, key
from tests.samples import sample_message


def test_latest_inbox_keeps_only_the_newest():
    with InProcessTransport() as bus:
        inbox = bus.subscribe(key("a1", "twist"), TwistCommand, "latest")
        assert inbox.latest() is None
        for vx in (0.1, 0.2, 0.3):
            bus.publish(key("a1", "twist"), TwistCommand(t=vx, tick=0, vx=vx, vy=0.0, wz=0.0))
        assert inbox.latest().vx == 0.3
        assert inbox.received == 3


def test_all_inbox_keeps_every_message_in_order():
    with InProcessTransport() as bus:
        inbox = bus.subscribe(key("a1", "events"), Event, "all")
        for i in range(5):
            bus.publish(key("a1", "events"), Event(t=float(i), tick=i, kind="marker"))
        assert [e.tick for e in inbox.take()] == [0, 1, 2, 3, 4]
        assert inbox.take() == []


def test_malformed_and_truncated_payloads_are_counted_and_dropped_on_every_topic():
    with InProcessTransport() as bus:
        for topic, msg_type in TOPICS.items():
            k = key("a1", topic)
            inbox = bus.subscribe(k, msg_type, "all")
            good = sample_message(msg_type)
            from bus.codec import encode

            payload = encode(good)
            bus.publish_payload(k, b"\xde\xad\xbe\xef")
            bus.publish_payload(k, payload[: len(payload) - 7])
            bus.publish(k, good)
            assert inbox.malformed == 2, topic
            assert "not valid JSON" in inbox.last_error, topic
            assert [m.tick for m in inbox.take()] == [good.tick], topic


def test_tap_sees_payloads_under_its_prefix_only():
    seen = []
    with InProcessTransport() as bus:
        bus.tap("locokit/a1", lambda k, p: seen.append(k))
        bus.publish(key("a1", "twist"), sample_message(TwistCommand))
        bus.publish(key("go1", "twist"), sample_message(TwistCommand))
    assert seen == ["locokit/a1/twist"]


def test_a_subscriber_or_tap_added_after_publishing_starts_receives_from_then_on():
    seen = []
    with InProcessTransport() as bus:
        twist = key("a1", "twist")
        bus.publish(twist, sample_message(TwistCommand))   # nobody listens: the route is empty
        inbox = bus.subscribe(twist, TwistCommand, keep="all")
        bus.publish(twist, sample_message(TwistCommand))
        bus.tap("locokit/a1", lambda k, p: seen.append(k))
        bus.publish(twist, sample_message(TwistCommand))
        bus.publish_payload(twist, b"{")
    assert len(inbox.take()) == 2 and inbox.malformed == 1
    assert seen == [twist, twist]


def test_a_payload_that_is_not_bytes_is_refused_and_a_recorder_tap_keeps_working():
    # a str payload broke every later publish of a recording daemon (found by fuzzing, 2026-12-25)
    import pytest

    from bus.errors import TransportError
    from bus.inproc import InProcessTransport

    seen = []
    with InProcessTransport() as bus:
        bus.tap("locokit/a1", lambda key, payload: seen.append(payload))
        for bad in ("text", 5, None, [1]):
            with pytest.raises(TransportError, match="expected a bytes payload"):
                bus.publish_payload("locokit/a1/twist", bad)
        bus.publish_payload("locokit/a1/twist", b"{}")
    assert seen == [b"{}"]
