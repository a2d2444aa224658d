"""`locokit screen-pushes`: the daemon's push suite run in the batch environment, thousands of trials at once."""

from __future__ import annotations

import argparse
import dataclasses
import json
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from bus.errors import ConfigError, ContractError
from deploy.training.config import TrainConfig, load_train_config
from deploy.training.push_screen import PushScreen
from sim_bridge.batch_env import BatchEnv


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="locokit screen-pushes",
        description="Falls of a policy in the paper's push trials (half constant random pushes, half random pushes "
        "at 0.5 Hz, up to the robot's push bound, random commands in ±0.5), run all at once in the training physics "
        "on the robot's nominal model, and its tracking RMSE over eval-policy's 45-command grid, batched the same "
        "way: a fast ranking of policies or checkpoints. The daemon's trials (`locokit eval-policy`) remain the "
        "measure; see docs/training.md for how the two agree.",
    )
    p.add_argument("--config", required=True, type=Path,
                   help="the training config the policy was trained with (robot, gains, action scale), e.g. "
                   "configs/train/anymal_c_flat_700.toml")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--policy", type=Path, help="an exported policy's TorchScript contract (policy.toml)")
    which.add_argument("--checkpoint", type=Path, nargs="+", help="rsl_rl checkpoints (model_<N>.pt) of the config")
    d = PushScreen()
    p.add_argument("--trials", type=int, default=d.trials, help="in all, half of each kind (default: %(default)s)")
    p.add_argument("--seed", type=int, default=d.seed, help="the trials' seed (default: %(default)s)")
    p.add_argument("--json", type=Path, help="write the falls here as JSON")
    return p


def main(argv: list[str]) -> int:
    args = parser().parse_args(argv)
    cfg = load_train_config(args.config)
    try:
        screen = PushScreen(trials=args.trials, seed=args.seed)
    except ValueError as exc:
        raise ConfigError(f"--trials/--seed: {exc}") from None
    from deploy.training.push_screen import screen_checkpoints, screen_pushes, screen_tracking

    if args.checkpoint:   # a checkpoint's deployed commands are its training task's
        t = cfg.task
        ranges = {"lin_vel_x": t.lin_vel_x, "lin_vel_y": t.lin_vel_y, "ang_vel_z": t.ang_vel_z}
        rows = screen_checkpoints(cfg, args.checkpoint, screen, ranges)
    else:
        policy, ranges = _load_export(cfg, args.policy)
        falls = screen_pushes(cfg, policy, screen)
        tracking = screen_tracking(cfg, policy, ranges)
        rows = [{"policy": str(args.policy), "falls": falls["constant"] + falls["periodic"], **falls,
                 "tracking": tracking}]
        print(f"push screen: {args.policy}: {rows[0]['falls']} of {screen.trials} trials fell (constant "
              f"{falls['constant']}, periodic {falls['periodic']}); tracking RMSE {tracking['rmse_lin']:.3f} m/s, "
              f"{tracking['rmse_yaw']:.3f} rad/s over {tracking['commands']} commands ({tracking['falls']} fell)")
    if args.json:
        args.json.write_text(json.dumps({"config": str(args.config), "screen": dataclasses.asdict(screen),
                                         "rows": rows}, indent=1, default=str) + "\n")
    return 0


def _load_export(cfg: TrainConfig, contract_path: Path) -> tuple[Callable[[torch.Tensor], torch.Tensor],
                                                                  dict[str, tuple[float, float]]]:
    """The export's TorchScript network and its contract's command ranges, refused if its contract's gains or
    scale are not the config's task's."""
    from deploy.contract import load_contract

    t, r = cfg.task, cfg.robot
    c = load_contract(contract_path, r.joint_names, t.decimation * r.model.physics_dt_s)
    if c.format != "torchscript" or c.recurrent or c.obs_dim != BatchEnv.num_obs:
        raise ContractError(f"{contract_path}: expected a TorchScript, feed-forward policy on the batch env's "
                            f"{BatchEnv.num_obs}-value observation; got {c.format}, recurrent={c.recurrent}, "
                            f"obs_dim {c.obs_dim}")
    if not (np.allclose(c.kp, t.kp) and np.allclose(c.kd, t.kd) and np.isclose(c.action_scale, t.action_scale)):
        raise ContractError(f"{contract_path}: kp {c.kp.tolist()}, kd {c.kd.tolist()}, action_scale {c.action_scale} "
                            f"are not {cfg.path.name}'s task (kp {t.kp}, kd {t.kd}, action_scale {t.action_scale})")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        return torch.jit.load(str(c.policy_file), map_location="cpu").eval(), dict(c.command_ranges)
