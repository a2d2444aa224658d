"""What MuJoCo's own options would buy in the training environment's step: time per policy step, as a ratio.

The environment's policy step is `decimation` physics steps and is physics-bound (bench/env_throughput.py), so
only a change to the physics itself can make it faster. This bench times `mj_step` on one thread from the
same states (robots of the batch environment after 15 policy steps of random actions, the slowest case) under
the committed options and under each alternative, in interleaved rounds, and prints each as a ratio to the
committed options in the same run. Every alternative changes the physics that the committed policies,
adversaries and figures were made on; it is timed here, not proposed. "dt 10 ms" is a policy step of two
10 ms steps in place of four of 5 ms (legged_gym's task is 5 ms x 4).

    .venv/bin/python bench/physics_options.py [--config configs/train/anymal_c_flat.toml ...] [--robots 128]
"""

from __future__ import annotations

import argparse
import copy
import sys
import time
from collections.abc import Callable
from pathlib import Path

import mujoco
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.training.config import load_train_config  # noqa: E402
from sim_bridge.batch_env import BatchEnv  # noqa: E402

STEPS = 40      # physics steps timed from each state
ROUNDS = 3      # interleaved rounds; the median is printed

Option = Callable[[mujoco.MjModel], None]
OPTIONS: dict[str, Option] = {
    "committed": lambda m: None,
    "PGS 5 iterations": lambda m: setattr(m.opt, "iterations", 5),
    "PGS 3 iterations": lambda m: setattr(m.opt, "iterations", 3),
    "tolerance 1e-6": lambda m: setattr(m.opt, "tolerance", 1e-6),
    "pyramidal cone": lambda m: setattr(m.opt, "cone", mujoco.mjtCone.mjCONE_PYRAMIDAL),
    "no warm start": lambda m: setattr(m.opt, "disableflags",
                                       m.opt.disableflags | mujoco.mjtDisableBit.mjDSBL_WARMSTART),
    "Newton solver": lambda m: setattr(m.opt, "solver", mujoco.mjtSolver.mjSOL_NEWTON),
    "dt 10 ms": lambda m: setattr(m.opt, "timestep", 2 * m.opt.timestep),
}


def states(path: str, robots: int) -> tuple[mujoco.MjModel, np.ndarray, np.ndarray, np.ndarray, int]:
    cfg = load_train_config(path, num_envs=robots)
    r = cfg.robot
    env = BatchEnv(r.model, r.joint_names, r.default_joint_angles, cfg.task, seed=0, nthread=1)
    rng = np.random.default_rng(0)
    env.reset()
    for _ in range(15):
        env.step(rng.uniform(-1.0, 1.0, (robots, 12)))
    return env.batch.get_model(0), np.array(env.qpos), np.array(env.qvel), np.array(env.ctrl), cfg.task.decimation


def step_us(model: mujoco.MjModel, qpos: np.ndarray, qvel: np.ndarray, ctrl: np.ndarray) -> tuple[float, int]:
    """(us per physics step, states that went unstable: MuJoCo reset them, so their time is not that physics')"""
    d = mujoco.MjData(model)
    spent, unstable = 0.0, 0
    for i in range(len(qpos)):
        mujoco.mj_resetData(model, d)
        d.qpos[:], d.qvel[:], d.ctrl[:] = qpos[i], qvel[i], ctrl[i]
        mujoco.mj_forward(model, d)
        start = time.perf_counter()
        for _ in range(STEPS):
            mujoco.mj_step(model, d)
        spent += time.perf_counter() - start
        unstable += int(d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0)
    return spent / (len(qpos) * STEPS) * 1e6, unstable


def main(configs: list[str], robots: int) -> None:
    print(f"one thread, {robots} states per robot, {STEPS} steps from each, median of {ROUNDS} interleaved rounds")
    for path in configs:
        model, qpos, qvel, ctrl, decimation = states(path, robots)
        models = {}
        for name, change in OPTIONS.items():
            models[name] = copy.deepcopy(model)
            change(models[name])
        times: dict[str, list[float]] = {name: [] for name in OPTIONS}
        unstable = dict.fromkeys(OPTIONS, 0)
        for _ in range(ROUNDS):
            for name, m in models.items():
                us, bad = step_us(m, qpos, qvel, ctrl)
                times[name].append(us)
                unstable[name] = max(unstable[name], bad)
        per_policy = {name: float(np.median(t)) * decimation * model.opt.timestep / models[name].opt.timestep
                      for name, t in times.items()}
        base = per_policy["committed"]
        print(Path(path).name)
        for name, us in per_policy.items():
            note = f"   ({unstable[name]} of {robots} states went unstable)" if unstable[name] else ""
            print(f"  {name:<18} {us:7.1f} us per policy step   {base / us:4.2f}x the committed options{note}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", nargs="+", default=[str(ROOT / "configs" / "train" / "a1_flat.toml"),
                                                        str(ROOT / "configs" / "train" / "anymal_c_flat.toml")],
                        help="training configs (default: the A1's and ANYmal C's)")
    parser.add_argument("--robots", type=int, default=256, help="states timed per robot (default 256)")
    args = parser.parse_args()
    main(args.config, args.robots)
