"""An anchor for finetuning: the actor's mean action held near a frozen reference where no adversary attacks.

Finetuning a converged policy moves it everywhere, not only where the attack pushes it: with no environment
attacked at all, `locokit robustify` still cost 0.015 m/s of tracking (docs/experiments.md). The anchor adds
coef · mean ‖μ(o) − μ_ref(o)‖² (summed over the actions) over the rollout's observations from unattacked
environments, μ_ref being the actor as finetuning found it, so the nominal gait is kept while the attacked
environments teach the new response.

As in attacker/lipschitz_ppo.py: rsl_rl's `PPO.update()` zeroes the gradients, back-propagates its own loss,
clips the gradient norm and steps, with no hook between; the anchor's gradient is added right after each
zeroing, on a mini-batch of unattacked samples as large as PPO's own, so every step is that of (PPO loss +
anchor) with rsl_rl's update itself unchanged.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
from rsl_rl.algorithms import PPO


def anchor_loss(actor: torch.nn.Module, reference: torch.nn.Module, obs: Any) -> torch.Tensor:
    """mean over samples of Σ_actions (μ(o) − μ_ref(o))², differentiable in the actor only."""
    with torch.no_grad():
        target = reference(obs)
    return (actor(obs) - target).square().sum(dim=-1).mean()


def install_anchor(alg: PPO, unattacked: torch.Tensor, coef: float) -> None:
    """Anchor `alg`'s actor to a frozen copy of itself as it is now, on the environments `unattacked` marks
    (a bool per environment). Each update's mean anchor loss is reported as its "anchor" loss."""
    if not coef > 0:
        raise ValueError(f"anchor coef: expected > 0, got {coef}")
    if not bool(unattacked.any()):
        raise ValueError("anchor: every environment is attacked, so there is nothing to anchor on")
    reference = copy.deepcopy(alg.actor).eval()
    for p in reference.parameters():
        p.requires_grad_(False)
    envs = unattacked.nonzero().flatten()
    zero_grad, update = alg.optimizer.zero_grad, alg.update
    total = {"sum": 0.0, "n": 0}

    def zero_grad_then_anchor(*args: Any, **kwargs: Any) -> None:
        zero_grad(*args, **kwargs)
        if not torch.is_grad_enabled() or not any(p.requires_grad for p in alg.actor.parameters()):
            return  # the critic's warm-up: the actor is frozen
        obs = alg.storage.observations[:, envs].flatten(0, 1)
        batch = max(1, obs.batch_size[0] // alg.num_mini_batches)
        loss = coef * anchor_loss(alg.actor, reference, obs[torch.randint(obs.batch_size[0], (batch,))])
        loss.backward()
        total["sum"] += float(loss.detach()) / coef
        total["n"] += 1

    def update_and_report() -> dict[str, float]:
        total["sum"], total["n"] = 0.0, 0
        losses = update()
        losses["anchor"] = total["sum"] / total["n"] if total["n"] else 0.0
        return losses

    alg.optimizer.zero_grad = zero_grad_then_anchor  # type: ignore[method-assign]
    alg.update = update_and_report  # type: ignore[method-assign]
