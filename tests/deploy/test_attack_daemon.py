"""The daemon enforces the attack envelope on whatever it receives, applies attacks only while armed,
and lets an attack whose sender went quiet expire."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus import topics
from bus.messages import AttackFrame, GroundTruth, OperatorRequest, TickRecord
from deploy.config import load_run_config
from deploy.policy_eval import DaemonSession
from tests.deploy.processes import ROOT

A1 = ROOT / "configs" / "a1_sim.toml"


def session(seed: int = 0, watchdog: str = "on") -> DaemonSession:
    cfg = load_run_config(A1, estimator="truth", watchdog=watchdog)
    s = DaemonSession(cfg, seed)
    s.twist((0.3, 0.0, 0.0))
    s.run(cfg.robot.stand.ramp_s + 0.5, keep=False)
    return s


def send(s: DaemonSession, topic: str, msg_type, **fields) -> None:
    s.stack.transport.publish(topics.key(s.cfg.robot_id, topic),
                              msg_type(t=s.now(), tick=s.daemon.tick_count, **fields))


def attack(s: DaemonSession, base=(0.0, 0.0, 0.0), rpy=(0.0, 0.0, 0.0), command=(0.0, 0.0, 0.0), feet=0.0) -> None:
    send(s, "attack", AttackFrame, armed=True, command=np.array(command, float), orientation_error=np.array(rpy, float),
         base_force=np.array(base, float), foot_forces=np.full((4, 3), feet))


def applied(s: DaemonSession):
    return s.stack.transport.subscribe(topics.key(s.cfg.robot_id, "attack/applied"), AttackFrame, "all")


def test_a_wild_sender_at_1_khz_never_moves_the_applied_attack_outside_the_envelope_or_faster_than_its_rate():
    with session(watchdog="off") as s:
        env = s.cfg.robot.attack
        out = applied(s)
        send(s, "operator", OperatorRequest, action="arm_attack", source="test")
        rng = np.random.default_rng(0)
        for _ in range(500):                      # 500 ticks x 20 frames = 10,000 frames at 1 kHz
            for _ in range(20):
                attack(s, base=rng.uniform(-1e4, 1e4, 3), rpy=rng.uniform(-1, 1, 3) * math.pi / 2,
                       command=rng.uniform(-10, 10, 3), feet=float(rng.uniform(-1e4, 1e4)))
            s.daemon.run(s.cfg.daemon.control_period_s)
        frames = out.take()
        assert len(frames) == 500 and all(f.armed for f in frames)
        v = np.array([np.concatenate([f.command, f.orientation_error, f.base_force, f.foot_forces.ravel()])
                      for f in frames])
        limit = np.concatenate([env.command_max, np.full(3, math.radians(env.orientation_max_deg)),
                                [env.base_force_max_n, env.base_force_max_n, 0.0], np.full(12, env.foot_force_max_n)])
        assert np.all(np.abs(v) <= limit + 1e-9)
        assert np.all(np.abs(np.diff(v, axis=0)) <= limit * env.rate_fraction * (1 + 1e-6))
        assert np.abs(v).max(axis=0) == pytest.approx(limit)       # and it does use the whole envelope
        assert s.daemon.envelope.counts.clamped == 500


def test_unarmed_attacks_do_nothing():
    def trajectory(with_frames: bool) -> np.ndarray:
        with session(seed=4) as s:
            truth = s.stack.transport.subscribe(topics.key(s.cfg.robot_id, "truth"), GroundTruth, "all")
            for _ in range(50):
                if with_frames:
                    attack(s, base=(0, 25.0, 0), rpy=(0.05, 0, 0), command=(0.5, 0, 0))
                s.daemon.run(s.cfg.daemon.control_period_s)
            return np.array([m.base_pos for m in truth.take()])

    assert np.array_equal(trajectory(True), trajectory(False))


def test_an_attack_whose_sender_dies_expires_and_the_robot_walks_on():
    with session(seed=5) as s:
        out = applied(s)
        send(s, "operator", OperatorRequest, action="arm_attack", source="test")
        for _ in range(25):
            attack(s, base=(0.0, 20.0, 0.0))
            s.daemon.run(s.cfg.daemon.control_period_s)
        assert out.take()[-1].base_force[1] == pytest.approx(20.0)
        s.daemon.run(0.5)                                  # the sender stopped
        frames = out.take()
        expiry_ticks = round(s.cfg.robot.attack.expiry_s / s.cfg.daemon.control_period_s)
        assert frames[expiry_ticks + 10].base_force[1] == 0.0        # expired, then ramped down at the rate
        assert s.daemon.mode == "walk" and not s.daemon.stats.fell and s.daemon.attack_armed


def test_disarming_ramps_the_attack_to_zero_within_the_rate_limit():
    with session(seed=6) as s:
        out = applied(s)
        send(s, "operator", OperatorRequest, action="arm_attack", source="test")
        for _ in range(15):
            attack(s, base=(25.0, 0.0, 0.0))
            s.daemon.run(s.cfg.daemon.control_period_s)
        out.take()
        send(s, "operator", OperatorRequest, action="disarm_attack", source="test")
        for _ in range(12):
            attack(s, base=(25.0, 0.0, 0.0))               # still sending: disarmed means nothing applies
            s.daemon.run(s.cfg.daemon.control_period_s)
        fx = [f.base_force[0] for f in out.take()]
        assert fx[:10] == pytest.approx([25.0 - 2.5 * (i + 1) for i in range(10)]) and fx[10:] == [0.0, 0.0]


def test_the_orientation_attack_reaches_only_the_observed_gravity():
    def first_attacked_obs(roll: float) -> np.ndarray:
        with session(seed=7) as s:
            s.stack.record_ticks = True
            ticks = s.stack.transport.subscribe(topics.key(s.cfg.robot_id, "tick"), TickRecord, "all")
            send(s, "operator", OperatorRequest, action="arm_attack", source="test")
            attack(s, rpy=(roll, 0.0, 0.0))
            s.daemon.run(s.cfg.daemon.control_period_s)
            return ticks.take()[-1].observation

    clean, fooled = first_attacked_obs(0.0), first_attacked_obs(math.radians(3.0))
    changed = np.flatnonzero(~np.isclose(clean, fooled, atol=1e-9))
    assert set(changed) <= {6, 7, 8} and len(changed) > 0         # legged_gym's projected_gravity slice
