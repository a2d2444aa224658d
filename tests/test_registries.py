"""Every registry entry passes one shared conformance test (STYLE.md rule 13)."""

from __future__ import annotations

import contextlib
import dataclasses
import socket
import time

import numpy as np
import pytest

from bus.codec import encode
from bus.messages import Event, JointCommand, SensorFrame
from bus.topics import key
from deploy.clock import CLOCKS
from deploy.stack import BRIDGES, TRANSPORTS, resolve
from tests.samples import sample_message


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def _pair(kind: str):
    """(publisher side, subscriber side) of one transport kind."""
    cls = resolve(TRANSPORTS, "bus", kind)
    if kind == "inproc":
        with cls() as t:
            yield t, t
        return
    from bus.zenoh_transport import ZenohConfig

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with cls(ZenohConfig(listen=(endpoint,))) as a, cls(ZenohConfig(connect=(endpoint,))) as b:
        yield a, b


def _eventually(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.005)
    return True


@pytest.mark.parametrize("kind", sorted(TRANSPORTS))
def test_transport_delivers_counts_malformed_and_closes_twice(kind):
    with _pair(kind) as (tx, rx):
        frames = rx.subscribe(key("a1", "sensors"), SensorFrame, "latest")
        events = rx.subscribe(key("a1", "events"), Event, "all")
        taps: list[str] = []
        rx.tap("locokit/a1", lambda k, p: taps.append(k))
        good = sample_message(SensorFrame)

        def routed() -> bool:  # a Zenoh subscription takes a moment to reach the other session
            tx.publish(key("a1", "sensors"), good)
            return frames.latest() is not None

        assert _eventually(routed)
        payload = encode(sample_message(Event))
        tx.publish_payload(key("a1", "events"), payload[:-5])
        tx.publish_payload(key("a1", "events"), payload)
        assert _eventually(lambda: events.malformed == 1 and events.received == 1)
        np.testing.assert_array_equal(frames.latest().q, good.q)
        assert _eventually(lambda: "locokit/a1/events" in taps and "locokit/a1/sensors" in taps)
    tx.close()
    rx.close()  # a second close is harmless


@pytest.mark.parametrize("kind", sorted(CLOCKS))
def test_clock_reaches_absolute_deadlines_and_calls_listeners(kind):
    clock = resolve(CLOCKS, "clock", kind)()
    seen: list[float] = []
    clock.on_advance(seen.append)
    t0 = clock.now()
    for k in range(1, 6):
        lateness = clock.sleep_until(t0 + k * 0.002)
        assert lateness >= 0.0
        assert clock.now() >= t0 + k * 0.002
    assert len(seen) == 5 and seen == sorted(seen)


@pytest.mark.parametrize("kind", sorted(BRIDGES))
def test_bridge_lifecycle_reads_before_activate_and_refuses_writes(kind):
    from bus.errors import BridgeError
    from deploy.config import load_run_config
    from deploy.stack import make_mujoco_bridge

    done = None
    if kind == "can":   # the CAN bridge on the in-process emulator (python-can `virtual` buses)
        from tests.hw_bridge.rig import Rig

        rig = Rig(shutdown_damping_s=0.05)
        cfg, bridge, done = rig.cfg, rig.bridge, rig.emulator.stop
    else:
        cfg = load_run_config("configs/a1_sim.toml")
        cfg = dataclasses.replace(cfg, bridge=dataclasses.replace(cfg.bridge, kind=kind))
        bridge = make_mujoco_bridge(cfg, seed=0)
    with pytest.raises(BridgeError, match="before open"):
        bridge.read()
    bridge.open()
    frame = bridge.read()
    assert set(frame.joint_names) == set(cfg.robot.joint_names)
    cmd = sample_message(JointCommand)
    with pytest.raises(BridgeError, match="before activate"):
        bridge.write(cmd)
    bridge.activate()
    applied = bridge.write(cmd)
    assert applied.joint_names == frame.joint_names  # returned in the robot's order, as applied
    bridge.close()
    bridge.close()
    if done is not None:
        done()
