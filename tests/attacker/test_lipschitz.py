"""The Lipschitz penalty: its value is the product of the layers' infinity norms, its gradient is right, and
LipschitzPPO puts exactly that gradient into rsl_rl's update."""

import numpy as np
import torch

from attacker.lipschitz_ppo import linear_layers, lipschitz_bound


def _mlp(seed: int) -> torch.nn.Sequential:
    torch.manual_seed(seed)
    return torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.ELU(), torch.nn.Linear(7, 4), torch.nn.ELU(),
                               torch.nn.Linear(4, 2))


def test_the_bound_is_the_product_of_max_absolute_row_sums():
    net = _mlp(0)
    expected = np.prod([np.abs(layer.weight.detach().numpy()).sum(axis=1).max() for layer in linear_layers(net)])
    assert float(lipschitz_bound(net)) == np.float32(expected)


def test_the_bound_bounds_the_networks_lipschitz_constant():
    net = _mlp(1)
    bound = float(lipschitz_bound(net))
    rng = np.random.default_rng(0)
    x = torch.from_numpy(rng.normal(size=(2000, 5)).astype(np.float32))
    dx = torch.from_numpy(rng.normal(scale=1e-2, size=(2000, 5)).astype(np.float32))
    with torch.no_grad():
        ratio = (net(x + dx) - net(x)).abs().amax(dim=1) / dx.abs().amax(dim=1)
    assert float(ratio.max()) <= bound


def test_gradient_matches_a_finite_difference():
    net = _mlp(2).double()
    bound = lipschitz_bound(net)
    bound.backward()
    eps = 1e-6
    for layer in linear_layers(net):
        w, grad = layer.weight, layer.weight.grad.clone()
        largest = tuple(int(v) for v in np.unravel_index(int(grad.abs().argmax()), w.shape))
        for i, j in [(0, 0), (1, 2), (w.shape[0] - 1, w.shape[1] - 1), largest]:
            with torch.no_grad():
                w[i, j] += eps
                up = float(lipschitz_bound(net))
                w[i, j] -= 2 * eps
                down = float(lipschitz_bound(net))
                w[i, j] += eps
            assert abs((up - down) / (2 * eps) - float(grad[i, j])) <= 1e-5 * max(1.0, abs(float(grad[i, j])))
        assert float(grad.abs().max()) > 0


def test_lipschitz_ppo_adds_the_penalty_gradient_to_the_loss_gradient():
    from types import SimpleNamespace

    from attacker.lipschitz_ppo import LipschitzPPO

    # The hook alone: the optimiser's zero_grad leaves lambda * d(bound)/dW in the gradients.
    actor = torch.nn.Module()
    actor.mlp = _mlp(3)
    fake = SimpleNamespace(actor=actor, lipschitz_coef=0.5, optimizer=torch.optim.SGD(actor.parameters(), lr=0.1))
    LipschitzPPO._wrap_zero_grad(fake)
    fake.optimizer.zero_grad()
    layer = linear_layers(actor)[0]
    got = layer.weight.grad.clone()
    layer.weight.grad = None
    (0.5 * lipschitz_bound(actor)).backward()
    assert torch.allclose(got, layer.weight.grad)
