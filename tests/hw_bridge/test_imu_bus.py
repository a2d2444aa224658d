"""BusImu over a real in-process transport and over Zenoh on loopback (hw_bridge/imu_bus.py)."""

from __future__ import annotations

import dataclasses
import socket
import time

import numpy as np
import pytest

from bus.codec import encode
from bus.inproc import InProcessTransport
from bus.messages import ImuSample
from bus.topics import key
from hw_bridge.imu_bus import BusImu
from tests.samples import sample_message

KEY = key("a1", "imu")


class FakeClock:
    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def sample(seq: int, **changes) -> ImuSample:
    level = dict(t=5.0 + seq * 0.005, tick=seq, quat=np.array([1.0, 0.0, 0.0, 0.0]), gyro=np.array([0.0, 0.0, 0.1]),
                 accel=np.array([0.0, 0.0, 9.81]), source="test", seq=seq)
    return ImuSample(**(level | changes))


def test_bus_imu_keeps_the_newest_sample_stamped_on_arrival():
    clock = FakeClock()
    with InProcessTransport() as bus, BusImu(bus, "a1", stale_timeout_s=0.05, clock=clock) as imu:
        assert imu.latest() is None and imu.is_stale() and imu.age_s() == float("inf")
        bus.publish(KEY, sample(1))
        clock.t = 100.01
        bus.publish(KEY, sample(2, gyro=np.array([0.2, 0.0, 0.0])))
        t, quat, gyro, accel = imu.latest()
        assert t == 100.01                               # this process's clock, not the sender's 5.01
        np.testing.assert_array_equal(gyro, [0.2, 0.0, 0.0])
        np.testing.assert_array_equal(accel, [0.0, 0.0, 9.81])
        np.testing.assert_array_equal(quat, [1.0, 0.0, 0.0, 0.0])
        assert not imu.is_stale() and imu.stats().received == 2


def test_staleness_follows_the_clock():
    clock = FakeClock()
    with InProcessTransport() as bus, BusImu(bus, "a1", stale_timeout_s=0.05, clock=clock) as imu:
        bus.publish(KEY, sample(1))
        clock.t += 0.04
        assert not imu.is_stale() and imu.age_s() == pytest.approx(0.04)
        clock.t += 0.02
        assert imu.is_stale() and imu.stats().stale
        bus.publish(KEY, sample(2))
        assert not imu.is_stale()


def test_malformed_payloads_are_counted_not_raised():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        bus.publish(KEY, sample(1))
        good = imu.latest()
        bus.publish_payload(KEY, b"not json")
        short_quat = encode(sample(2)).replace(b"[1.0,0.0,0.0,0.0]", b"[1.0,0.0,0.0]")
        bus.publish_payload(KEY, short_quat)
        bus.publish(KEY, sample(3, quat=np.array([0.5, 0.0, 0.0, 0.0])))   # decodes, but is no rotation
        stats = imu.stats()
        assert stats.malformed == 3 and stats.received == 1
        assert "not a rotation" in stats.last_error
        assert imu.latest() is good                      # the last valid sample stays


def test_nonfinite_values_are_passed_on_and_counted():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        bus.publish(KEY, sample(1, accel=np.array([0.0, np.nan, 9.81])))
        assert np.isnan(imu.latest()[3][1])
        assert imu.stats().nonfinite == 1 and imu.stats().malformed == 0


def test_sequence_gaps_count_lost_samples_and_a_restart_is_accepted():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        for seq in (1, 2, 5, 6, 0, 1):
            bus.publish(KEY, sample(seq))
        assert (imu.stats().lost, imu.restarts, imu.stats().received) == (2, 1, 6)


def test_a_refused_sample_is_counted_once_as_refused_not_also_as_lost():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        bus.publish(KEY, sample(1))
        bus.publish(KEY, sample(2, quat=np.array([2.0, 0.0, 0.0, 0.0])))
        bus.publish(KEY, sample(3))
        stats = imu.stats()
        assert (stats.malformed, stats.lost, stats.received, imu.restarts) == (1, 0, 2, 0)


def test_a_repeated_seq_is_a_dropped_duplicate_not_a_restart():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        for seq in (1, 2, 2, 3):
            bus.publish(KEY, sample(seq))
        assert (imu.duplicates, imu.restarts, imu.stats().lost, imu.stats().received) == (1, 0, 0, 3)


def test_a_seq_jump_no_sender_could_make_is_a_restart_not_lost_samples():
    clock = FakeClock()
    with InProcessTransport() as bus, BusImu(bus, "a1", clock=clock) as imu:
        bus.publish(KEY, sample(1))
        bus.publish(KEY, sample(2**62))
        assert (imu.stats().lost, imu.restarts) == (0, 1)
        clock.t += 1.0                 # a second away: up to 10 kHz x 1 s (+ slack) may have been lost
        bus.publish(KEY, sample(2**62 + 5001))
        assert (imu.stats().lost, imu.restarts, imu.stats().received) == (5000, 1, 3)


def test_last_error_is_the_newest_refusal_whoever_refused_it():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        bus.publish(KEY, sample(1, quat=np.array([2.0, 0.0, 0.0, 0.0])))
        assert "not a rotation" in imu.stats().last_error
        bus.publish_payload(KEY, b"not json")
        assert "not valid JSON" in imu.stats().last_error
        bus.publish(KEY, sample(2, quat=np.array([0.0, 0.0, 0.0, 0.0])))
        assert "seq 2: quaternion of norm 0.0000" in imu.stats().last_error


def test_a_slightly_unnormalised_quaternion_is_normalised():
    with InProcessTransport() as bus, BusImu(bus, "a1") as imu:
        bus.publish(KEY, sample(1, quat=np.array([1.004, 0.0, 0.0, 0.0])))
        np.testing.assert_allclose(imu.latest()[1], [1.0, 0.0, 0.0, 0.0])


def test_close_stops_taking_samples():
    with InProcessTransport() as bus:
        imu = BusImu(bus, "a1")
        bus.publish(KEY, sample(1))
        imu.close()
        imu.close()
        bus.publish(KEY, sample(2))
        assert imu.stats().received == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_bus_imu_over_zenoh_loopback():
    from bus.zenoh_transport import ZenohConfig, ZenohTransport

    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    with ZenohTransport(ZenohConfig(listen=(endpoint,))) as driver, \
            ZenohTransport(ZenohConfig(connect=(endpoint,))) as bridge, BusImu(bridge, "a1") as imu:
        deadline = time.monotonic() + 5.0
        seq = 0
        while imu.latest() is None:                      # until the subscription has reached the publisher
            assert time.monotonic() < deadline, "no ImuSample over Zenoh within 5 s"
            seq += 1
            driver.publish(KEY, dataclasses.replace(sample_message(ImuSample), seq=seq))
            time.sleep(0.01)
        driver.publish_payload(KEY, b"{}")
        while imu.stats().malformed == 0:
            assert time.monotonic() < deadline, "the malformed payload did not arrive"
            time.sleep(0.005)
        _, quat, gyro, accel = imu.latest()
        want = sample_message(ImuSample)
        np.testing.assert_allclose(quat, want.quat / np.linalg.norm(want.quat))
        np.testing.assert_array_equal(gyro, want.gyro)
        np.testing.assert_array_equal(accel, want.accel)
