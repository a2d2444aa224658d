"""Policy steps/s of the batched training environment (sim_bridge.batch_env), on each robot's own training task.

The environment is built from a training config (`configs/train/*.toml`): its robot, and its task (PD gains, action
scale, pushes, noise), as `locokit train-policy` builds it. Two action streams, both computed outside the timed step:
random actions in [-1, 1] (a policy at the start of training) and the committed policy's own actions (the
export_dir's `policy.pt`: the end of training, the robots walking). Baseline measured in the same run, on the same
batch: physics alone, `Batch.step(nstep=decimation)` with the torques held (no PD between substeps, no rewards or
observations). Target: >= 30,000 policy steps/s on 2 threads, for each robot and action stream.

    .venv/bin/python bench/env_throughput.py [--config configs/train/a1_flat.toml ...] [--envs 1024 4096]
                                             [--steps 50] [--nthread 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from deploy.training.config import TrainConfig, load_train_config  # noqa: E402
from sim_bridge.batch_env import BatchEnv  # noqa: E402

TARGET = 30_000.0
WARM_UP = 10  # policy steps before timing: the spawn drop and first contacts
Actions = Callable[[np.ndarray], np.ndarray]


def random_actions(seed: int) -> Actions:
    rng = np.random.default_rng(seed)
    return lambda obs: rng.uniform(-1.0, 1.0, (len(obs), 12))


def policy_actions(path: Path) -> Actions:
    net = torch.jit.load(str(path))

    def act(obs: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.as_tensor(obs, dtype=torch.float32)).numpy().astype(np.float64)
    return act


def env_rate(cfg: TrainConfig, act: Actions, steps: int, nthread: int) -> tuple[float, float]:
    """(env steps/s, physics-only steps/s), each in policy steps summed over all environments."""
    r = cfg.robot
    env = BatchEnv(r.model, r.joint_names, r.default_joint_angles, cfg.task, seed=0, nthread=nthread)
    obs = env.reset()
    for _ in range(WARM_UP):
        obs = env.step(act(obs))[0]
    spent = 0.0
    for _ in range(steps):
        a = act(obs)
        start = time.perf_counter()
        obs = env.step(a)[0]
        spent += time.perf_counter() - start
    start = time.perf_counter()
    for _ in range(steps):
        env.batch.step(nstep=env.task.decimation)
    physics = time.perf_counter() - start
    n = steps * cfg.task.num_envs
    return n / spent, n / physics


def main(configs: list[str], envs: list[int], steps: int, nthread: int) -> None:
    torch.set_num_threads(1)
    print(f"{nthread} physics threads, {steps} timed policy steps after {WARM_UP} warm-up steps")
    worst = []
    for path in configs:
        base = load_train_config(path)
        policy = base.export_dir / "policy.pt"
        streams = {"random": lambda: random_actions(0)}
        if policy.exists():
            streams["policy"] = lambda path=policy: policy_actions(path)
        else:
            print(f"  ({policy} missing: random actions only)")
        for n in envs:
            cfg = load_train_config(path, num_envs=n)
            for name, make in streams.items():
                rate, physics = env_rate(cfg, make(), steps, nthread)
                worst.append((rate, f"{cfg.robot.name} {name} {n}"))
                print(f"{cfg.robot.name:>9} {name:>6} actions {n:5d} envs: {rate:7.0f} policy steps/s; "
                      f"physics only {physics:7.0f}/s; env / physics {rate / physics:.2f}")
    rate, which = min(worst)
    print(f"target >= {TARGET:.0f} policy steps/s: slowest {rate:.0f} ({which}) -> "
          f"{'met' if rate >= TARGET else 'NOT met'}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", nargs="+", default=[str(ROOT / "configs" / "train" / "a1_flat.toml"),
                                                        str(ROOT / "configs" / "train" / "anymal_c_flat.toml")],
                        help="training configs (default: the A1's and ANYmal C's)")
    parser.add_argument("--envs", type=int, nargs="+", default=[1024, 4096])
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--nthread", type=int, default=2)
    args = parser.parse_args()
    main(args.config, args.envs, args.steps, args.nthread)
