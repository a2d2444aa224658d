"""PPO with the paper's Lipschitz penalty on the adversary: loss + λ·Π‖W_i‖∞ over the actor's layers.

‖W‖∞ is the induced infinity norm, the largest absolute row sum; with 1-Lipschitz activations (ELU,
ReLU, tanh) the product bounds the actor's Lipschitz constant, so a large λ keeps attacks smooth
(Shi et al., eq. 2). rsl_rl's `PPO.update()` zeroes the gradients, back-propagates its own loss, clips
the gradient norm and steps, with no hook between; adding the penalty's gradient right after the zeroing
makes the clipped, stepped gradient exactly that of (PPO loss + penalty), with rsl_rl's update itself
unchanged. Named in a training config as `class_name = "attacker.lipschitz_ppo:LipschitzPPO"`.
"""

from __future__ import annotations

from typing import Any

import torch
from rsl_rl.algorithms import PPO


def linear_layers(model: torch.nn.Module) -> list[torch.nn.Linear]:
    """The Linear layers of a network's MLP, input to output (not the observation normaliser)."""
    mlp = getattr(model, "mlp", model)
    return [m for m in mlp.modules() if isinstance(m, torch.nn.Linear)]


def lipschitz_bound(model: torch.nn.Module) -> torch.Tensor:
    """Π_i ‖W_i‖∞ over the network's Linear layers, differentiable in the weights."""
    bound = torch.ones(())
    for layer in linear_layers(model):
        bound = bound * torch.linalg.matrix_norm(layer.weight, ord=float("inf"))
    return bound


class LipschitzPPO(PPO):
    """rsl_rl's PPO; `lipschitz_coef` (λ ≥ 0) adds λ·Π‖W_i‖∞ of the actor to every mini-batch's loss."""

    def __init__(self, *args: Any, lipschitz_coef: float = 0.0, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        if not lipschitz_coef >= 0:
            raise ValueError(f"lipschitz_coef: expected >= 0, got {lipschitz_coef}")
        self.lipschitz_coef = float(lipschitz_coef)
        self._wrap_zero_grad()

    def _wrap_zero_grad(self) -> None:
        zero_grad = self.optimizer.zero_grad

        def zero_grad_then_penalise(*args: Any, **kwargs: Any) -> None:
            zero_grad(*args, **kwargs)
            if self.lipschitz_coef > 0 and torch.is_grad_enabled():
                (self.lipschitz_coef * lipschitz_bound(self.actor)).backward()

        self.optimizer.zero_grad = zero_grad_then_penalise  # type: ignore[method-assign]

    def update(self) -> dict[str, float]:
        losses = super().update()
        with torch.no_grad():
            losses["lipschitz_bound"] = float(lipschitz_bound(self.actor))
        return losses
