"""Policy runners: an exported network behind one `act`, loaded only if it honours its contract.

A runner is verified in its constructor (observation size, action size, recurrent state, the
golden pair), so no code can hold a `Policy` whose file disagrees with its contract. torch and
onnxruntime are imported by the runner that needs them, and neither runner touches global
settings: pinning torch's thread count (`torch.set_num_threads(1)`) is the daemon's decision.
"""

from __future__ import annotations

import logging
import re
import warnings
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from bus.errors import ContractError
from deploy.contract import PolicyContract, load_contract

# Where torch and onnxruntime state the input size they wanted in a shape error.
_EXPECTED_SIZE = (
    re.compile(r"shapes cannot be multiplied \(\d+x\d+ and (\d+)x\d+\)"),  # Linear
    re.compile(r"input_size\. Expected (\d+), got \d+"),  # LSTM / GRU
    re.compile(r"Expected: (\d+)"),  # onnxruntime, symbolic input shape
)
_ORT_FLOAT = "tensor(float)"


log = logging.getLogger("locokit.policy")

class Policy(Protocol):
    """A loaded, verified policy. `act` is called once per control period."""

    contract: PolicyContract

    def reset(self) -> None:
        """Clear recurrent memory (a no-op for a feedforward policy); call at every episode start."""
        ...

    def act(self, obs: np.ndarray) -> np.ndarray:
        """(obs_dim,) float32 policy input -> (num_actions,) float64 raw output, policy joint order.

        The output is neither clipped nor scaled, and a non-finite output is returned as is for
        the watchdog to see.
        """
        ...


def _as_input(obs: np.ndarray, obs_dim: int) -> np.ndarray:
    obs = np.asarray(obs, dtype=np.float32)
    if obs.shape != (obs_dim,):
        raise ValueError(f"policy input: expected shape ({obs_dim},), got {obs.shape}")
    # torch.from_numpy warns on read-only arrays (the contract's golden obs is one).
    return obs if obs.flags.writeable else obs.copy()


def _size_message(contract: PolicyContract, exc: BaseException) -> str:
    text = str(exc)
    for pattern in _EXPECTED_SIZE:
        if m := pattern.search(text):
            return (f"{contract.path} [observation]: policy expects {m.group(1)} observations, "
                    f"contract gives {contract.obs_dim}")
    last = text.strip().splitlines()[-1] if text.strip() else type(exc).__name__
    return f"{contract.path} [observation]: policy rejected a (1, {contract.obs_dim}) observation ({last})"


def _verify(policy: Policy, stateful: bool, state_hint: str) -> None:
    """Refuse a runner whose network disagrees with its contract; leave it freshly reset."""
    c = policy.contract
    if stateful != c.recurrent:
        expected = "a recurrent network ([recurrent] present)" if c.recurrent else "a feedforward one (no [recurrent])"
        raise ContractError(f"{c.path} [recurrent]: expected {expected}, got a network {state_hint}")
    try:
        probe = policy.act(np.zeros(c.obs_dim, dtype=np.float32))
    except ContractError:
        raise
    except Exception as exc:  # any runtime error here means the network cannot take this input
        raise ContractError(_size_message(c, exc)) from exc
    if probe.shape != (c.num_actions,):
        raise ContractError(
            f"{c.path} [policy] joint_names: expected the policy to give {c.num_actions} actions (one per joint), "
            f"got {probe.size}"
        )
    policy.reset()
    out = policy.act(c.golden_obs)
    policy.reset()
    err = np.abs(out - c.golden_action)
    worst = int(np.argmax(np.where(np.isnan(err), np.inf, err)))
    if not err[worst] <= c.golden_atol:
        raise ContractError(
            f"{c.path} [golden]: act(obs) must reproduce action within atol {c.golden_atol:g}, got max abs error "
            f"{err[worst]:.3g} at index {worst} ({c.joint_names[worst]}: {out[worst]:.6g} "
            f"vs {c.golden_action[worst]:.6g})"
        )


class TorchScriptPolicy:
    """A TorchScript module taking (1, obs_dim) and returning (1, num_actions).

    A recurrent module keeps its own state and exposes `reset_memory()`, as legged_gym's LSTM
    exporter writes it.
    """

    def __init__(self, contract: PolicyContract) -> None:
        import torch

        self.contract = contract
        self._torch = torch
        self._obs_dim = contract.obs_dim
        with warnings.catch_warnings():
            # torch 2.13 deprecates TorchScript, but it is the format legged_gym exports.
            warnings.filterwarnings("ignore", message=r".*torch\.jit\.load.*", category=DeprecationWarning)
            try:
                module = torch.jit.load(str(contract.policy_file), map_location="cpu")
            except Exception as exc:  # torch raises RuntimeError or ValueError depending on the damage
                raise ContractError(
                    f"{contract.path} [policy] file: expected a TorchScript archive at {contract.policy_file}, "
                    f"got one torch cannot load ({str(exc).strip().splitlines()[0] if str(exc).strip() else exc!r})"
                ) from None
        module.eval()
        self._reset_memory = getattr(module, "reset_memory", None)
        stateful = self._reset_memory is not None
        if not stateful:
            # Freezing folds the weights into the graph and fuses Linear+activation: about 2x faster for
            # legged_gym's MLP. The golden check below runs on the optimised module, so any change is caught.
            try:
                module = torch.jit.optimize_for_inference(torch.jit.freeze(module))
            except Exception:  # a module freeze cannot handle still runs unoptimised
                log.info("%s: TorchScript module cannot be frozen; running it as is", contract.policy_file)
        self._module = module
        _verify(self, stateful, "with reset_memory()" if stateful else "without reset_memory()")

    def reset(self) -> None:
        if self._reset_memory is not None:
            self._reset_memory()

    def act(self, obs: np.ndarray) -> np.ndarray:
        x = self._torch.from_numpy(_as_input(obs, self._obs_dim)).view(1, -1)
        with self._torch.inference_mode():
            y = self._module(x)
        if not isinstance(y, self._torch.Tensor):
            raise ContractError(f"{self.contract.path} [policy] file: expected a tensor output, got {type(y).__name__}")
        return y.numpy().reshape(-1).astype(np.float64)


class OnnxPolicy:
    """An ONNX model whose first input is (1, obs_dim) and whose first output is (1, num_actions).

    Further inputs are recurrent state (e.g. Isaac Lab's h_in, c_in): zero at reset, then fed
    each tick from the outputs in the same position after the first (h_out, c_out).
    """

    def __init__(self, contract: PolicyContract) -> None:
        import onnxruntime as ort

        self.contract = contract
        self._obs_dim = contract.obs_dim
        where = f"{contract.path} [policy] file"
        opts = ort.SessionOptions()
        # One thread each: the tick is latency-bound, and spinning thread pools steal the bridge's core.
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        # Fatal only: onnxruntime also writes each failed run's error to stderr in colour, where the exception it
        # raises carries the same text into the ContractError (at load) or the daemon's fault (at a tick).
        opts.log_severity_level = 4
        try:
            self._session = ort.InferenceSession(
                str(contract.policy_file), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as exc:  # onnxruntime raises its own exception types for a damaged file
            raise ContractError(f"{where}: expected an ONNX model at {contract.policy_file}, got ({exc})") from None
        inputs, outputs = self._session.get_inputs(), self._session.get_outputs()
        obs_in = inputs[0]
        if obs_in.type != _ORT_FLOAT:
            raise ContractError(f"{where}: expected a float32 observation input, got {obs_in.name} {obs_in.type}")
        if obs_in.shape and isinstance(obs_in.shape[-1], int) and obs_in.shape[-1] != contract.obs_dim:
            raise ContractError(
                f"{contract.path} [observation]: policy expects {obs_in.shape[-1]} observations, "
                f"contract gives {contract.obs_dim}"
            )
        if len(outputs) != len(inputs):
            raise ContractError(
                f"{where}: expected the action output plus one state output per state input ({len(inputs)} outputs), "
                f"got inputs {[i.name for i in inputs]} and outputs {[o.name for o in outputs]}"
            )
        self._obs_name = obs_in.name
        self._out_names = [o.name for o in outputs]
        self._state: list[tuple[str, tuple[int, ...]]] = []
        for inp in inputs[1:]:
            if inp.type != _ORT_FLOAT:
                raise ContractError(f"{where}: expected float32 state inputs, got {inp.name} {inp.type}")
            # A symbolic dimension of a state tensor can only be the batch, which is 1 here.
            self._state.append((inp.name, tuple(d if isinstance(d, int) else 1 for d in inp.shape)))
        self._feeds: dict[str, np.ndarray] = {}
        self.reset()
        names = [name for name, _ in self._state]
        _verify(self, bool(self._state), f"with state inputs {names}" if names else "without state inputs")

    def reset(self) -> None:
        for name, shape in self._state:
            self._feeds[name] = np.zeros(shape, dtype=np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        feeds = self._feeds
        feeds[self._obs_name] = _as_input(obs, self._obs_dim).reshape(1, -1)
        outs = self._session.run(self._out_names, feeds)
        for (name, _), value in zip(self._state, outs[1:], strict=True):
            feeds[name] = value
        return outs[0].reshape(-1).astype(np.float64)


# Contract `format` -> runner; the runner imports its library only when chosen.
RUNNERS: Mapping[str, Callable[[PolicyContract], Policy]] = {"torchscript": TorchScriptPolicy, "onnx": OnnxPolicy}


def verified_torchscript(contract: PolicyContract, robot_joint_names: Sequence[str]):
    """The contract's TorchScript module as saved, for batched use outside the daemon (the push screen, adversary
    training, robustify), after the daemon's own checks of it: it loads, takes the observation and reproduces the
    golden pair. The batch environment runs the robot's joint order, so the contract's must be the same."""
    import torch

    if contract.format != "torchscript":
        raise ContractError(f"{contract.path}: expected a TorchScript policy's contract, got {contract.format}")
    if tuple(contract.joint_names) != tuple(robot_joint_names):
        raise ContractError(f"{contract.path} [policy] joint_names: the batch environment runs the robot's joint order "
                            f"{list(robot_joint_names)}; the contract's is {list(contract.joint_names)}")
    TorchScriptPolicy(contract)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r".*torch\.jit\.load.*", category=DeprecationWarning)
        return torch.jit.load(str(contract.policy_file), map_location="cpu").eval()


def load_policy(contract_path: Path, robot_joint_names: Sequence[str], control_period_s: float) -> Policy:
    """Load the contract at `contract_path`, then its policy file, verified against both; freshly reset."""
    contract = load_contract(contract_path, robot_joint_names, control_period_s)
    return RUNNERS[contract.format](contract)
