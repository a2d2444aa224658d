"""Policy runners: legged_gym and Isaac Lab style exports load unchanged, and mismatches are refused."""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import tomli_w
import torch
from torch import nn

from bus.errors import ContractError
from deploy.export import export_policy, legged_gym_fields
from deploy.policy import load_policy
from tests.samples import A1_DEFAULTS
from tests.samples import A1_JOINTS as A1

# Known and harmless here: torch 2.13 deprecates TorchScript (legged_gym's format), and tracing
# nn.LSTM for ONNX warns about its own shape checks and about batch sizes other than 1.
pytestmark = [
    pytest.mark.filterwarnings("ignore:`torch.jit.script` is deprecated:DeprecationWarning"),
    pytest.mark.filterwarnings("ignore:Converting a tensor to a Python boolean:torch.jit.TracerWarning"),
    pytest.mark.filterwarnings("ignore:Exporting a model to ONNX with a batch_size other than 1:UserWarning"),
]



def fields() -> dict[str, Any]:
    return legged_gym_fields(A1, A1_DEFAULTS, kp=20.0, kd=0.5, action_scale=0.25)


def seeded(build: Any, seed: int = 0) -> Any:
    with torch.random.fork_rng():  # weights from a fixed seed without touching the global generator
        torch.manual_seed(seed)
        return build()


def actor(hidden: tuple[int, ...] = (64, 64), num_obs: int = 48, num_actions: int = 12) -> nn.Sequential:
    """legged_gym's actor: Linear-ELU layers, a linear output."""
    sizes = (num_obs, *hidden)

    def build() -> nn.Sequential:
        layers: list[nn.Module] = []
        for a, b in itertools.pairwise(sizes):
            layers += [nn.Linear(a, b), nn.ELU()]
        return nn.Sequential(*layers, nn.Linear(sizes[-1], num_actions))

    return seeded(build)


class LstmPolicy(nn.Module):
    """legged_gym's PolicyExporterLSTM: the state lives in buffers, reset by reset_memory()."""

    def __init__(self, num_obs: int = 48, hidden: int = 16) -> None:
        super().__init__()
        self.memory = nn.LSTM(num_obs, hidden, 1)
        self.actor = nn.Sequential(nn.Linear(hidden, 32), nn.ELU(), nn.Linear(32, 12))
        self.register_buffer("hidden_state", torch.zeros(1, 1, hidden))
        self.register_buffer("cell_state", torch.zeros(1, 1, hidden))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out, (h, c) = self.memory(x.unsqueeze(0), (self.hidden_state, self.cell_state))
        self.hidden_state[:] = h
        self.cell_state[:] = c
        return self.actor(out.squeeze(0))

    @torch.jit.export
    def reset_memory(self) -> None:
        self.hidden_state[:] = 0.0
        self.cell_state[:] = 0.0


class LstmOnnxPolicy(nn.Module):
    """The same network with explicit state, as rsl_rl's ONNX exporter writes it for Isaac Lab."""

    def __init__(self, stateful: LstmPolicy) -> None:
        super().__init__()
        self.memory, self.actor = stateful.memory, stateful.actor

    def forward(self, x: torch.Tensor, h: torch.Tensor, c: torch.Tensor) -> tuple[torch.Tensor, ...]:
        out, (h, c) = self.memory(x.unsqueeze(0), (h, c))
        return self.actor(out.squeeze(0)), h, c


class NanBeyondTen(nn.Module):
    """Finite for ordinary inputs, NaN once obs[0] > 10 (log of a negative number)."""

    def __init__(self) -> None:
        super().__init__()
        self.net = actor()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x) + torch.log(10.0 - x[:, :1])


def observations(n: int, dim: int = 48) -> np.ndarray:
    return np.random.default_rng(0).uniform(-1.0, 1.0, (n, dim)).astype(np.float32)


def write_contract(path: Path, policy_file: str, golden_obs: np.ndarray, golden_action: np.ndarray,
                   **changes: Any) -> Path:
    """A contract written by hand beside a policy file, as for a legged_gym policy_1.pt."""
    doc = fields() | changes
    doc["policy"] = doc["policy"] | {"file": policy_file}
    doc["golden"] = {"obs": golden_obs.tolist(), "action": golden_action.tolist(), "atol": 1e-5}
    path.write_text(tomli_w.dumps(doc))
    return path


def torch_act(module: nn.Module, obs: np.ndarray) -> np.ndarray:
    with torch.inference_mode():
        return module(torch.from_numpy(obs).view(1, -1)).numpy().reshape(-1).astype(np.float64)


def test_legged_gym_policy_file_with_a_hand_written_contract_runs_unchanged(tmp_path: Path) -> None:
    net = actor().eval()
    torch.jit.script(net).save(str(tmp_path / "policy_1.pt"))
    golden = observations(1)[0]
    path = write_contract(tmp_path / "policy_1.toml", "policy_1.pt", golden, torch_act(net, golden))
    policy = load_policy(path, A1, 0.02)
    assert policy.contract.format == "torchscript"
    for obs in observations(5):
        action = policy.act(obs)
        assert action.dtype == np.float64 and action.shape == (12,)
        np.testing.assert_allclose(action, torch_act(net, obs), rtol=0, atol=1e-6)


@pytest.mark.parametrize("hidden", [(64, 64), (512, 256, 128)], ids=["small", "legged_gym_size"])
def test_onnx_export_acts_like_torchscript(tmp_path: Path, hidden: tuple[int, ...]) -> None:
    contracts = export_policy(actor(hidden), tmp_path, contract_fields=fields())
    assert contracts == {"torchscript": tmp_path / "policy.toml", "onnx": tmp_path / "policy_onnx.toml"}
    assert (tmp_path / "policy.pt").is_file() and (tmp_path / "policy.onnx").is_file()
    ts = load_policy(contracts["torchscript"], A1, 0.02)
    ox = load_policy(contracts["onnx"], A1, 0.02)
    assert ox.contract.format == "onnx"
    for obs in observations(20):
        np.testing.assert_allclose(ox.act(obs), ts.act(obs), rtol=0, atol=1e-5)


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_a_refused_export_leaves_the_export_it_would_replace_as_it_was(tmp_path: Path, fmt: str) -> None:
    export_policy(actor(), tmp_path, contract_fields=fields())
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    broken = actor()
    with torch.no_grad():
        broken[-1].bias[3] = math.inf   # finite observations, a non-finite action
    with pytest.raises(ContractError, match=r"non-finite actions for the golden obs; nothing was written"):
        export_policy(broken, tmp_path, contract_fields=fields(), formats=(fmt,))
    # policy.pt was overwritten before the refusal until 2026-12-25, leaving it out of step with its contract
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_an_onnx_policy_with_a_symbolic_observation_size_is_refused_without_onnxruntimes_log(tmp_path: Path,
                                                                                               capfd) -> None:
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(actor(num_obs=45), torch.zeros(1, 45), str(tmp_path / "policy.onnx"), input_names=["obs"],
                          output_names=["actions"], dynamic_axes={"obs": {1: "d"}}, dynamo=False)
    doc = fields()
    doc["policy"] = doc["policy"] | {"format": "onnx"}
    path = write_contract(tmp_path / "policy.toml", "policy.onnx", np.zeros(48, np.float32), np.zeros(12),
                          policy=doc["policy"])
    capfd.readouterr()
    with pytest.raises(ContractError, match=r"\[observation\]: policy rejected a \(1, 48\) observation"):
        load_policy(path, A1, 0.02)
    assert capfd.readouterr().err == ""   # onnxruntime's own coloured copy of the error went to stderr until 2026-12-25


def test_exported_contract_writes_every_field(tmp_path: Path) -> None:
    path = export_policy(actor(), tmp_path, contract_fields=fields(), formats=("onnx",))["onnx"]
    doc = tomllib.loads(path.read_text())
    assert doc["policy"] | {"joint_names": None} == {
        "control_period_s": 0.02, "joint_names": None, "file": "policy.onnx", "format": "onnx"
    }
    assert doc["golden"]["atol"] == 1e-5 and len(doc["golden"]["obs"]) == 48 and len(doc["golden"]["action"]) == 12
    assert set(doc) == {"policy", "observation", "action", "default_joint_angles", "gains", "commands", "golden"}


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_golden_pair_that_does_not_reproduce_is_refused_with_the_max_error(tmp_path: Path, fmt: str) -> None:
    path = export_policy(actor(), tmp_path, contract_fields=fields(), formats=(fmt,))[fmt]
    doc = tomllib.loads(path.read_text())
    doc["golden"]["action"][7] += 0.5
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(ContractError, match=r"\[golden\]: act\(obs\) must reproduce action within atol 1e-05, "
                                            r"got max abs error 0\.5 at index 7 \(RL_thigh_joint"):
        load_policy(path, A1, 0.02)


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_policy_expecting_another_observation_size_is_refused(tmp_path: Path, fmt: str) -> None:
    export_policy(actor(), tmp_path, contract_fields=fields(), formats=(fmt,))
    changed = fields()
    changed["observation"]["terms"] = changed["observation"]["terms"][1:]  # drop base_lin_vel: 45 values
    suffix = {"torchscript": "pt", "onnx": "onnx"}[fmt]
    path = write_contract(tmp_path / "short.toml", f"policy.{suffix}", np.zeros(45, np.float32), np.zeros(12),
                          observation=changed["observation"])
    with pytest.raises(ContractError, match=r"\[observation\]: policy expects 48 observations, contract gives 45"):
        load_policy(path, A1, 0.02)


def test_policy_giving_another_action_count_is_refused(tmp_path: Path) -> None:
    torch.jit.script(actor(num_actions=11)).save(str(tmp_path / "policy.pt"))
    path = write_contract(tmp_path / "policy.toml", "policy.pt", np.zeros(48, np.float32), np.zeros(12))
    with pytest.raises(ContractError, match=r"expected the policy to give 12 actions \(one per joint\), got 11"):
        load_policy(path, A1, 0.02)


def test_damaged_policy_file_is_refused(tmp_path: Path) -> None:
    (tmp_path / "policy.pt").write_bytes(b"not a zip archive")
    path = write_contract(tmp_path / "policy.toml", "policy.pt", np.zeros(48, np.float32), np.zeros(12))
    with pytest.raises(ContractError, match=r"\[policy\] file: expected a TorchScript archive at"):
        load_policy(path, A1, 0.02)


def recurrent_fields() -> dict[str, Any]:
    return fields() | {"recurrent": {"kind": "lstm"}}


def rollout(policy: Any, obs: np.ndarray, n: int) -> list[np.ndarray]:
    return [policy.act(obs) for _ in range(n)]


def test_lstm_torchscript_policy_remembers_and_reset_restores_the_first_output(tmp_path: Path) -> None:
    path = export_policy(seeded(LstmPolicy), tmp_path, contract_fields=recurrent_fields(),
                         formats=("torchscript",))["torchscript"]
    policy = load_policy(path, A1, 0.02)
    assert policy.contract.recurrent
    obs = observations(1)[0]
    first = rollout(policy, obs, 3)
    assert np.abs(first[0] - first[1]).max() > 1e-4 and np.abs(first[1] - first[2]).max() > 1e-6
    policy.reset()
    np.testing.assert_array_equal(policy.act(obs), first[0])


def test_lstm_onnx_policy_feeds_its_state_back_and_matches_torchscript(tmp_path: Path) -> None:
    stateful = seeded(LstmPolicy)
    ts_path = export_policy(stateful, tmp_path / "ts", contract_fields=recurrent_fields(),
                            formats=("torchscript",))["torchscript"]
    onnx_path = export_policy(LstmOnnxPolicy(stateful), tmp_path / "onnx", contract_fields=recurrent_fields(),
                              formats=("onnx",), state_shapes={"h": (1, 1, 16), "c": (1, 1, 16)})["onnx"]
    ox, ts = load_policy(onnx_path, A1, 0.02), load_policy(ts_path, A1, 0.02)
    obs = observations(1)[0]
    first = rollout(ox, obs, 3)
    assert np.abs(first[0] - first[1]).max() > 1e-4
    for a, b in zip(first, rollout(ts, obs, 3), strict=True):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-5)
    ox.reset()
    np.testing.assert_array_equal(ox.act(obs), first[0])


def test_recurrent_network_without_a_recurrent_section_is_refused(tmp_path: Path) -> None:
    stateful = seeded(LstmPolicy)
    path = export_policy(LstmOnnxPolicy(stateful), tmp_path, contract_fields=recurrent_fields(), formats=("onnx",),
                         state_shapes={"h": (1, 1, 16), "c": (1, 1, 16)})["onnx"]
    doc = tomllib.loads(path.read_text())
    del doc["recurrent"]
    path.write_text(tomli_w.dumps(doc))
    with pytest.raises(ContractError, match=r"\[recurrent\]: expected a feedforward one \(no \[recurrent\]\), "
                                            r"got a network with state inputs \['h_in', 'c_in'\]"):
        load_policy(path, A1, 0.02)


def test_feedforward_network_under_a_recurrent_contract_is_refused(tmp_path: Path) -> None:
    torch.jit.script(actor()).save(str(tmp_path / "policy.pt"))
    path = write_contract(tmp_path / "policy.toml", "policy.pt", np.zeros(48, np.float32), np.zeros(12),
                          recurrent={"kind": "lstm"})
    with pytest.raises(ContractError, match=r"expected a recurrent network .* got a network without reset_memory"):
        load_policy(path, A1, 0.02)


def test_recurrent_onnx_export_needs_explicit_state(tmp_path: Path) -> None:
    with pytest.raises(ContractError, match=r"a recurrent policy needs explicit state tensors; pass state_shapes"):
        export_policy(seeded(LstmPolicy), tmp_path, contract_fields=recurrent_fields(), formats=("onnx",))


@pytest.mark.parametrize("fmt", ["torchscript", "onnx"])
def test_non_finite_output_is_returned_as_is(tmp_path: Path, fmt: str) -> None:
    path = export_policy(seeded(NanBeyondTen), tmp_path, contract_fields=fields(), formats=(fmt,))[fmt]
    policy = load_policy(path, A1, 0.02)
    obs = observations(1)[0]
    assert np.all(np.isfinite(policy.act(obs)))
    obs[0] = 20.0
    assert np.all(np.isnan(policy.act(obs)))  # the watchdog must see it; the runner hides nothing


def test_act_refuses_an_observation_of_the_wrong_shape(tmp_path: Path) -> None:
    policy = load_policy(export_policy(actor(), tmp_path, contract_fields=fields(), formats=("onnx",))["onnx"],
                         A1, 0.02)
    with pytest.raises(ValueError, match=r"policy input: expected shape \(48,\), got \(1, 48\)"):
        policy.act(np.zeros((1, 48), np.float32))
