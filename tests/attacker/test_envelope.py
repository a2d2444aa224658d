"""The envelope clamps to its range and rate-limits toward each proposal, and counts both."""

from __future__ import annotations

import math

import numpy as np
import pytest

from attacker.envelope import AttackVector, Envelope, EnvelopeConfig
from attacker.spaces import rpy_quat, with_orientation_error

CFG = EnvelopeConfig(command_max=(0.5, 0.5, 0.5), orientation_max_deg=3.0, base_force_max_n=100.0,
                     foot_force_max_n=15.0, rate_fraction=0.1)


def test_a_wild_proposal_is_clamped_to_the_range_and_approached_at_the_rate():
    env = Envelope(CFG)
    wild = AttackVector(command=np.array([5.0, -5.0, 5.0]), orientation_error=np.full(3, math.pi / 2),
                        base_force=np.array([1e4, -1e4, 1e4]), foot_forces=np.full((4, 3), -1e4))
    out = env.step(wild)
    assert out.base_force == pytest.approx([10.0, -10.0, 0.0])      # 0.1 x 100 N per tick, fz has no range
    assert out.orientation_error == pytest.approx(np.full(3, math.radians(0.3)))
    for _ in range(20):
        out = env.step(wild)
    assert out.base_force == pytest.approx([100.0, -100.0, 0.0]) and out.command == pytest.approx([0.5, -0.5, 0.5])
    assert np.all(out.foot_forces == -15.0)
    assert env.counts.clamped == 21 and env.counts.rate_limited == 9   # the 10th step arrives


def test_none_ramps_to_zero_within_the_rate_and_nan_proposes_nothing():
    env = Envelope(CFG)
    full = CFG.limits()
    for _ in range(10):
        env.step(full)
    assert env.step(None).base_force[0] == pytest.approx(90.0)
    for _ in range(9):
        env.step(None)
    assert not env.active
    nan = AttackVector(base_force=np.array([np.nan, 50.0, 0.0]))
    out = env.step(nan)
    assert out.base_force == pytest.approx([0.0, 10.0, 0.0]) and env.counts.clamped == 1


def test_a_closed_space_has_no_range():
    env = Envelope(CFG, spaces=("command", "observation"))   # e.g. a hardware bridge: no external forces
    out = env.step(CFG.limits())
    assert not out.base_force.any() and not out.foot_forces.any() and out.command.any()
    with pytest.raises(ValueError, match="attack spaces"):
        Envelope(CFG, spaces=("forces",))


def test_scaled_envelope_and_config_checks():
    half = CFG.scaled(0.5)
    assert half.base_force_max_n == 50.0 and half.orientation_max_deg == 1.5 and half.rate_fraction == 0.1
    with pytest.raises(ValueError, match="rate_fraction"):
        EnvelopeConfig(rate_fraction=0.0)
    with pytest.raises(ValueError, match="orientation_max_deg"):
        EnvelopeConfig(orientation_max_deg=90.0)


def test_orientation_error_rotates_in_the_base_frame():
    q = np.array(rpy_quat(0.0, 0.0, 1.0))                 # yawed
    err = with_orientation_error(q, np.array([0.05, 0.0, 0.0]))
    w, x, y, z = err
    roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    assert roll == pytest.approx(0.05) and yaw == pytest.approx(1.0)
    assert with_orientation_error(q, np.zeros(3)) is q
