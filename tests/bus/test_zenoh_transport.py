"""ZenohTransport over real Zenoh sessions on loopback: two sessions in this process."""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh

from bus import messages as m
from bus.codec import encode
from bus.errors import ConfigError, TransportError
from bus.records import build
from bus.topics import TOPICS, key
from bus.zenoh_transport import ZenohConfig, ZenohTransport, zenoh_config
from tests.samples import sample_message
from tests.waiting import wait_for

JOINTS = ("FL_hip_joint", "FL_thigh_joint")
FEET = ("FL", "FR", "RL", "RR")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_routed(tx: ZenohTransport, rx: ZenohTransport) -> None:
    """Block until `rx`'s subscriptions so far are known to `tx`: declarations travel in order on one link,
    so once a probe declared last is reached, every earlier subscription is reached too."""
    seen = threading.Event()
    rx.tap("locokit/probe", lambda _key, _payload: seen.set())
    wait_for(lambda: tx.publish_payload("locokit/probe/ping", b"") or seen.wait(0.01), "the probe to be routed")


@pytest.fixture
def pair() -> Iterator[tuple[ZenohTransport, ZenohTransport]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ZenohTransport(ZenohConfig(listen=(endpoint,))) as a, ZenohTransport(ZenohConfig(connect=(endpoint,))) as b:
        yield a, b


def example(msg_type: type, tick: int = 7) -> object:
    """A small valid message of each type on the bus, stamped with `tick`."""
    return dataclasses.replace(sample_message(msg_type), t=tick * 0.02, tick=tick)


def assert_same(got: object, want: object) -> None:
    assert type(got) is type(want)
    for f in dataclasses.fields(want):
        a, b = getattr(got, f.name), getattr(want, f.name)
        if isinstance(b, np.ndarray):
            np.testing.assert_array_equal(a, b, err_msg=f.name)
        else:
            assert a == b, f.name


def test_round_trip_between_two_sessions(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    sensors = b.subscribe(key("a1", "sensors"), m.SensorFrame, "latest")
    events = b.subscribe(key("a1", "events"), m.Event, "all")
    wait_routed(a, b)
    frame, event = example(m.SensorFrame), example(m.Event)
    a.publish(key("a1", "sensors"), frame)
    a.publish(key("a1", "events"), event)
    wait_for(lambda: sensors.received == 1 and events.received == 1, "both messages")
    assert_same(sensors.latest(), frame)
    assert_same(events.take()[0], event)
    assert sensors.malformed == events.malformed == 0


def test_latest_inbox_keeps_newest(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    inbox = b.subscribe(key("a1", "twist"), m.TwistCommand, "latest")
    wait_routed(a, b)
    for tick in range(20):
        a.publish(key("a1", "twist"), example(m.TwistCommand, tick))
    # A latest inbox decodes only the newest sample when read; superseded ones are never decoded.
    wait_for(lambda: (inbox.latest() is not None and inbox.latest().tick == 19), "the newest twist command")
    assert 1 <= inbox.received <= 20
    assert inbox.latest().tick == 19  # it stays until replaced


def test_latest_inbox_keeps_the_last_valid_message_when_the_newest_is_malformed(
    pair: tuple[ZenohTransport, ZenohTransport],
) -> None:
    a, b = pair
    inbox = b.subscribe(key("a1", "sensors"), m.SensorFrame, "latest")
    wait_routed(a, b)
    a.publish(key("a1", "sensors"), example(m.SensorFrame, 5))
    wait_for(lambda: inbox.latest() is not None, "a sensor frame")
    valid = encode(example(m.SensorFrame, 6))
    a.publish_payload(key("a1", "sensors"), valid[: len(valid) - 9])
    wait_for(lambda: (inbox.latest(), inbox.malformed)[1] == 1, "the truncated frame counted")
    assert inbox.latest().tick == 5
    assert "not valid JSON" in inbox.last_error


def test_all_inbox_keeps_every_message_in_order(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    inbox = b.subscribe(key("a1", "events"), m.Event, "all")
    wait_routed(a, b)
    for tick in range(50):
        a.publish(key("a1", "events"), example(m.Event, tick))
    wait_for(lambda: inbox.received == 50, "50 events")
    assert [e.tick for e in inbox.take()] == list(range(50))
    assert inbox.take() == []


def test_malformed_and_truncated_payloads_are_counted_and_dropped(
    pair: tuple[ZenohTransport, ZenohTransport],
) -> None:
    a, b = pair
    inboxes = {topic: b.subscribe(key("a1", topic), msg_type, "all") for topic, msg_type in TOPICS.items()}
    wait_routed(a, b)
    for topic, msg_type in TOPICS.items():
        valid = encode(example(msg_type))
        a.publish_payload(key("a1", topic), b"\xff\x00 not json")
        a.publish_payload(key("a1", topic), valid[: len(valid) // 2])
    wait_for(lambda: all(i.malformed == 2 for i in inboxes.values()), "garbage and truncation counted on every topic")
    for topic, inbox in inboxes.items():
        assert inbox.last_error.startswith(f"{TOPICS[topic].__name__}: not valid JSON"), (topic, inbox.last_error)
        assert inbox.received == 0 and inbox.take() == [], topic
    for topic, msg_type in TOPICS.items():
        a.publish_payload(key("a1", topic), b'{"t": 0.0, "tick": 1, "surprise": true}')  # JSON, wrong shape
        a.publish_payload(key("a1", topic), encode(example(msg_type)))
    wait_for(lambda: all(i.received == 1 for i in inboxes.values()), "a valid message on every topic")
    for topic, inbox in inboxes.items():
        assert inbox.malformed == 3, topic
        assert inbox.last_error.startswith(TOPICS[topic].__name__) and "surprise" in inbox.last_error, topic
        (got,) = inbox.take()
        assert_same(got, example(TOPICS[topic]))


def test_tap_sees_every_key_under_prefix(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, b = pair
    seen: list[tuple[str, bytes]] = []
    lock = threading.Lock()

    def record(k: str, payload: bytes) -> None:
        with lock:
            seen.append((k, payload))

    b.tap("locokit/a1/", record)
    wait_routed(a, b)
    sent = [(key("a1", topic), f"payload {i}".encode()) for i, topic in enumerate(TOPICS)]
    for k, payload in sent:
        a.publish_payload(k, payload)
    a.publish_payload(key("b2", "sensors"), b"another robot")
    wait_for(lambda: len(seen) >= len(sent), "every topic on the tap")
    time.sleep(0.05)  # give the other robot's key a chance to (wrongly) arrive
    assert sorted(seen) == sorted(sent)


def test_subscriber_receives_its_own_sessions_publications(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, _ = pair
    tapped: list[str] = []
    a.tap("locokit/a1", lambda k, _p: tapped.append(k))
    inbox = a.subscribe(key("a1", "status"), m.Status, "latest")
    a.publish(key("a1", "status"), example(m.Status))
    wait_for(lambda: inbox.received == 1 and tapped == [key("a1", "status")], "own publication")


def test_heartbeat_and_mode_go_real_time_express_and_never_dropped(
    pair: tuple[ZenohTransport, ZenohTransport],
) -> None:
    a, _ = pair
    samples: dict[str, tuple] = {}
    with zenoh.open(zenoh_config(ZenohConfig(connect=a.config.listen))) as raw:
        raw.declare_subscriber("locokit/a1/**", lambda s: samples.setdefault(
            str(s.key_expr), (s.priority, s.express, s.congestion_control)))

        def publish_all() -> bool:
            for topic in ("heartbeat", "mode", "sensors"):
                a.publish(key("a1", topic), example(TOPICS[topic]))
            return len(samples) == 3

        wait_for(publish_all, "a sample on each of three keys")
    urgent = (zenoh.Priority.REAL_TIME, True, zenoh.CongestionControl.BLOCK)
    assert samples[key("a1", "heartbeat")] == urgent
    assert samples[key("a1", "mode")] == urgent
    assert samples[key("a1", "sensors")] == (zenoh.Priority.DATA, False, zenoh.CongestionControl.DROP)


def test_connect_to_a_peer_not_up_yet_keeps_retrying() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    start = time.monotonic()
    with ZenohTransport(ZenohConfig(connect=(endpoint,))) as late_for:
        assert time.monotonic() - start < 1.5  # open() does not wait for the missing peer
        with ZenohTransport(ZenohConfig(listen=(endpoint,))) as arrives:
            inbox = arrives.subscribe(key("a1", "heartbeat"), m.Heartbeat, "latest")
            wait_for(lambda: late_for.publish(key("a1", "heartbeat"), example(m.Heartbeat))
                     or inbox.received > 0, "the retried connection", timeout_s=3.0)


def test_client_works_through_a_peer_and_fails_to_open_without_it(
    pair: tuple[ZenohTransport, ZenohTransport],
) -> None:
    a, _ = pair
    with ZenohTransport(ZenohConfig(mode="client", connect=a.config.listen)) as client:
        inbox = a.subscribe(key("a1", "twist"), m.TwistCommand, "latest")
        wait_for(lambda: client.publish(key("a1", "twist"), example(m.TwistCommand)) or inbox.received > 0,
                 "the client's twist")
    start = time.monotonic()
    with pytest.raises(TransportError, match=r"client session .* could not open: Unable to connect"):
        ZenohTransport(ZenohConfig(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",)))
    assert time.monotonic() - start < 1.5


def test_open_on_busy_port_raises_transport_error() -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        endpoint = f"tcp/127.0.0.1:{busy.getsockname()[1]}"
        with pytest.raises(TransportError) as err:
            ZenohTransport(ZenohConfig(listen=(endpoint,)))
    assert endpoint in str(err.value) and "in use" in str(err.value), str(err.value)
    assert ".rs:" not in str(err.value)  # Zenoh's source locations are noise to an operator


def test_config_refuses_peer_with_no_way_to_find_anyone() -> None:
    with pytest.raises(ConfigError, match=r"run\.toml \[bus\.daemon\]: a peer .* could never find anyone"):
        build(ZenohConfig, {"mode": "peer"}, "run.toml [bus.daemon]")
    with pytest.raises(ConfigError, match=r"a client .* could never find anyone"):
        build(ZenohConfig, {"mode": "client", "multicast_scouting": False}, "run.toml [bus.sim]")
    assert build(ZenohConfig, {"multicast_scouting": True}, "run.toml").multicast_scouting
    assert build(ZenohConfig, {"connect": ["tcp/127.0.0.1:7447"], "lease_ms": 1000}, "run.toml").lease_ms == 1000


@pytest.mark.parametrize(("table", "message"), [
    ({"listen": ["127.0.0.1:7447"]}, r"listen\[0\]: expected an endpoint '<proto>/<address>'"),
    ({"connect": ["tcp/127.0.0.1"]}, r"connect\[0\]: expected 'tcp/<host>:<port>' with port 1\.\.65535"),
    ({"connect": ["tcp/127.0.0.1:0"]}, r"connect\[0\]: expected 'tcp/<host>:<port>'"),
    ({"mode": "client", "connect": ["tcp/127.0.0.1:7447"], "listen": ["tcp/127.0.0.1:0"]}, "a client does not"),
    ({"listen": ["tcp/127.0.0.1:0"], "lease_ms": 10}, r"lease_ms: expected >= 100 ms"),
    ({"listen": ["tcp/127.0.0.1:0"], "leese_ms": 1000}, r"unknown key\(s\) \['leese_ms'\]"),
])
def test_config_refuses_bad_values(table: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        build(ZenohConfig, table, "run.toml [bus.daemon]")


def test_close_is_idempotent(pair: tuple[ZenohTransport, ZenohTransport]) -> None:
    a, _ = pair
    a.subscribe(key("a1", "sensors"), m.SensorFrame)
    a.publish(key("a1", "sensors"), example(m.SensorFrame))
    a.close()
    a.close()
    a.publish(key("a1", "sensors"), example(m.SensorFrame))  # like in-process: a no-op after close
    with pytest.raises(TransportError, match="closed"):
        a.subscribe(key("a1", "events"), m.Event)


def test_bad_keys_and_payloads_are_transport_errors_and_the_publisher_cache_is_bounded(
        pair: tuple[ZenohTransport, ZenohTransport], monkeypatch) -> None:
    # found by fuzzing (2026-12-25): a wildcard key fanned out to every inbox, a 65k-character key panicked in
    # Rust (a BaseException), a lone surrogate raised UnicodeEncodeError, non-bytes payloads a bare TypeError, and
    # 20,000 distinct keys grew the publisher cache and each later declaration without bound
    import bus.zenoh_transport as zt

    a, _ = pair
    for bad_key, payload in (("locokit/a1/**", b"{}"), ("locokit/a1/" + "x" * 70_000, b"{}"),
                             ("locokit/a1/\udc80", b"{}"), ("locokit/a1/twist", "text"),
                             ("locokit/a1/twist", None)):
        with pytest.raises(TransportError):
            a.publish_payload(bad_key, payload)
    monkeypatch.setattr(zt, "MAX_PUBLISHERS", 8)
    for k in range(20):
        a.publish_payload(f"locokit/a1/k{k}", b"{}")
    assert len(a._publishers) <= 8
