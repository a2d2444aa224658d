"""Update time of the ekf estimator, per sensor frame, over a recorded walk.

The frames come from a lockstep walk of the default A1 policy (mixed commands, IMU noise on); each
`LegOdometryEstimator.update(frame)` is timed back to back, three passes, garbage collection
frozen as in the daemon. Baselines measured in the same run, for the ratios: the leg kinematics
alone (Pinocchio), and filterpy's predict + a 9-row update on the same 15-state filter alone.
Also printed: each frame's fastest of the three passes (the same work each time), whose percentiles
are the update's own cost without the interruptions of a shared VM; and the recording walk's own
updates, timed inside the lockstep daemon, where MuJoCo and the policy run between them; and 500
updates each after an 18 ms sleep, as a real-time tick finds the CPU. Target:
update p99 <= 200 us, judged on all passes.

    .venv/bin/python bench/estimator_update.py [--config configs/a1_sim.toml] [--seconds 30]
"""

from __future__ import annotations

import argparse
import gc
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bus import topics  # noqa: E402
from bus.messages import SensorFrame  # noqa: E402
from deploy.config import load_run_config  # noqa: E402
from deploy.estimator_eval import command_schedule  # noqa: E402
from deploy.policy_eval import DaemonSession  # noqa: E402
from deploy.stack import make_estimator  # noqa: E402


def record(cfg, seconds: float) -> tuple[list[SensorFrame], np.ndarray]:
    """The walk's sensor frames, and the time of each of the daemon's own estimator updates in it, us."""
    with DaemonSession(cfg, 0) as s:
        frames = s.stack.transport.subscribe(topics.key(cfg.robot_id, "sensors"), SensorFrame, "all")
        est = s.stack.estimator
        in_loop: list[int] = []
        update = est.update

        def timed_update(frame: SensorFrame):
            t0 = time.perf_counter_ns()
            out = update(frame)
            in_loop.append(time.perf_counter_ns() - t0)
            return out

        est.update = timed_update
        for command in command_schedule(cfg, seconds, 5.0, 0):
            s.twist(command)
            s.daemon.run(5.0)
        return frames.take(), np.array(in_loop) * 1e-3


def timed(fn, items, pause_s: float = 0.0) -> np.ndarray:
    """fn(item) timed for each item, us; `pause_s`: a sleep before each call, outside its time."""
    out = np.empty(len(items))
    for i, item in enumerate(items):
        if pause_s:
            time.sleep(pause_s)
        t0 = time.perf_counter_ns()
        fn(item)
        out[i] = time.perf_counter_ns() - t0
    return out * 1e-3


SLEEP_S = 0.018      # most of a 20 ms period
SLEPT_FRAMES = 500


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", default=str(ROOT / "configs" / "a1_sim.toml"))
    ap.add_argument("--seconds", type=float, default=30.0, help="length of the recorded walk (default 30)")
    args = ap.parse_args()
    cfg = load_run_config(args.config, estimator="ekf")
    frames, in_loop = record(cfg, args.seconds)
    est = make_estimator(cfg)
    kin, ekf = est.kin, est.filter
    order = est._order.indices(frames[0].joint_names)
    joints = [(f.q[order], f.dq[order]) for f in frames]
    meas = ekf.measurement_buffer(len(kin.foot_names))
    meas.residual[:] = 0.01
    accept = np.array([True, True, False, False, True])

    def filter_only(f: SensorFrame) -> None:
        ekf.propagate(f.gyro, f.accel, 0.02)
        ekf.update(meas, accept)

    gc.collect()
    gc.freeze()
    update, kinematics, kalman = [], [], []
    for _ in range(3):
        est.reset()
        update.append(timed(est.update, frames))
        kinematics.append(timed(lambda qd: kin.evaluate(*qd), joints))
        ekf.reset(np.eye(3), np.zeros(3))
        kalman.append(timed(filter_only, frames))
    # What a real-time tick sees: the update after the loop slept most of a period (the host runs others meanwhile).
    est.reset()
    after_sleep = timed(est.update, frames[:SLEPT_FRAMES], pause_s=SLEEP_S)
    # Every pass does the same work frame by frame: a frame's fastest pass is its cost without this VM's
    # interruptions, which land on different frames in different passes.
    best = np.min(update, axis=0)
    update, kinematics, kalman = (np.concatenate(x) for x in (update, kinematics, kalman))
    print(f"estimator update, {cfg.robot.name}, {len(frames)} frames x 3 passes:")
    for name, x in (("update (all of it)", update), ("  kinematics alone", kinematics),
                    ("  filterpy predict+update alone", kalman)):
        print(f"  {name:<32} p50 {np.percentile(x, 50):7.1f} us   p99 {np.percentile(x, 99):7.1f} us   "
              f"max {x.max():8.1f} us")
    print(f"  {'per frame, its fastest pass':<32} p50 {np.percentile(best, 50):7.1f} us   "
          f"p99 {np.percentile(best, 99):7.1f} us   max {best.max():8.1f} us")
    # The same updates inside the lockstep daemon, between MuJoCo's steps and the policy: colder caches.
    print(f"  {'in the lockstep daemon':<32} p50 {np.percentile(in_loop, 50):7.1f} us   "
          f"p99 {np.percentile(in_loop, 99):7.1f} us   max {in_loop.max():8.1f} us")
    print(f"  {'after an 18 ms sleep (500)':<32} p50 {np.percentile(after_sleep, 50):7.1f} us   "
          f"p99 {np.percentile(after_sleep, 99):7.1f} us   max {after_sleep.max():8.1f} us")
    p99 = np.percentile(update, 99)
    print(f"ratios (p50): update / kinematics {np.median(update) / np.median(kinematics):.1f}x, "
          f"update / filter {np.median(update) / np.median(kalman):.1f}x")
    print(f"target update p99 <= 200 us: {p99:.1f} us -> {'met' if p99 <= 200 else 'NOT met'}")


if __name__ == "__main__":
    main()
