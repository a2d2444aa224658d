"""Export a torch policy to TorchScript and/or ONNX, each with its own contract beside it.

The golden pair of each contract is computed by running the exported file itself through
the runner that will later load it, so the pair also proves that export did not change the
network. Every written contract is loaded back before `export_policy` returns.

File layout in `out_dir` (with the default name "policy"):
    policy.pt    + policy.toml        (TorchScript)
    policy.onnx  + policy_onnx.toml   (ONNX)
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w
import torch

from bus.errors import ContractError
from bus.files import replacing_files
from deploy.contract import TERM_ALIASES, TERM_SIZES, term_size
from deploy.policy import load_policy

FORMATS = ("torchscript", "onnx")
ONNX_OPSET = 17  # onnxruntime 1.x runs it everywhere; written out rather than left to torch's default
_SUFFIX = {"torchscript": ".pt", "onnx": ".onnx"}
_CONTRACT_SUFFIX = {"torchscript": ".toml", "onnx": "_onnx.toml"}


def _plain(value: Any) -> Any:
    # tomli_w writes only builtins; callers may hand over numpy scales or angles.
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple, np.ndarray)):
        return [_plain(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def _obs_dim(fields: Mapping[str, Any]) -> int:
    num_joints = len(fields["policy"]["joint_names"])
    obs = fields["observation"]
    size = 0
    for term in obs["terms"]:
        if term["name"] not in TERM_SIZES and term["name"] not in TERM_ALIASES:
            valid = sorted([*TERM_SIZES, *TERM_ALIASES])
            raise ContractError(f"contract_fields [observation] terms: unknown term {term['name']!r}; expected {valid}")
        size += term_size(term["name"], num_joints)
    return size * obs.get("history_length", 1)


def legged_gym_fields(
    joint_names: Sequence[str],
    default_joint_angles: Mapping[str, float],
    *,
    kp: float | Mapping[str, float],
    kd: float | Mapping[str, float],
    action_scale: float,
    control_period_s: float = 0.02,
) -> dict[str, Any]:
    """`contract_fields` for legged_gym's observation layout (48 values for 12 joints), clip 100, commands ±1."""
    return {
        "policy": {"control_period_s": control_period_s, "joint_names": list(joint_names)},
        "observation": {
            "clip": 100.0, "history_length": 1, "history_layout": "frame_major",
            "terms": [
                {"name": "base_lin_vel", "scale": 2.0}, {"name": "base_ang_vel", "scale": 0.25},
                {"name": "projected_gravity", "scale": 1.0}, {"name": "commands", "scale": [2.0, 2.0, 0.25]},
                {"name": "dof_pos", "scale": 1.0}, {"name": "dof_vel", "scale": 0.05},
                {"name": "actions", "scale": 1.0},
            ],
        },
        "action": {"scale": action_scale, "clip": 100.0},
        "default_joint_angles": dict(default_joint_angles),
        "gains": {"kp": kp, "kd": kd},
        "commands": {"lin_vel_x": [-1.0, 1.0], "lin_vel_y": [-1.0, 1.0], "ang_vel_z": [-1.0, 1.0]},
    }


def default_golden_obs(obs_dim: int) -> np.ndarray:
    """A deterministic, non-trivial golden input in [-1, 1] (no random generator needed)."""
    return np.sin(0.7 * np.arange(1, obs_dim + 1)).astype(np.float32)


def _check_fields(fields: Mapping[str, Any], formats: Sequence[str], state: Mapping[str, Any]) -> None:
    if unknown := [f for f in formats if f not in FORMATS]:
        raise ContractError(f"export formats: expected some of {list(FORMATS)}, got {unknown}")
    if taken := [k for k in ("file", "format") if k in fields.get("policy", {})]:
        raise ContractError(f"contract_fields [policy]: {taken} are written by export_policy, remove them")
    if taken := [k for k in ("obs", "action") if k in fields.get("golden", {})]:
        raise ContractError(f"contract_fields [golden]: {taken} are computed by export_policy, remove them")
    recurrent = "recurrent" in fields
    if "onnx" in formats and recurrent and not state:
        # The ONNX exporter would freeze a module's own state buffers into constants: memory lost, no error.
        raise ContractError(
            "export onnx: a recurrent policy needs explicit state tensors; pass state_shapes (e.g. "
            "{'h': (1, 1, 64), 'c': (1, 1, 64)}) and a module forward(obs, *state) -> (action, *new_state)"
        )
    if state and (not recurrent or "torchscript" in formats):
        raise ContractError(
            "export: state_shapes is for ONNX recurrent policies only (contract_fields needs [recurrent]); a "
            "TorchScript recurrent policy keeps its state in buffers and exposes reset_memory()"
        )


def _export_torchscript(module: torch.nn.Module, path: Path, example: torch.Tensor) -> None:
    with warnings.catch_warnings():
        # torch 2.13 deprecates TorchScript; it is still the format legged_gym deployments load.
        warnings.filterwarnings("ignore", message=r".*torch\.jit.*deprecated", category=DeprecationWarning)
        try:
            scripted = module if isinstance(module, torch.jit.ScriptModule) else torch.jit.script(module)
        except Exception:  # scripting rejects much valid Python; tracing is the fallback
            scripted = torch.jit.trace(module, (example,), check_trace=False)
        scripted.save(str(path))


def _export_onnx(module: torch.nn.Module, path: Path, example: torch.Tensor, state: Mapping[str, Any]) -> None:
    states = tuple(torch.zeros(tuple(shape)) for shape in state.values())
    with warnings.catch_warnings():
        # The dynamo exporter (torch's default since 2.9) needs onnxscript, which is not a dependency;
        # the TorchScript-based exporter is deprecated but complete for MLP and LSTM policies.
        warnings.filterwarnings("ignore", message=r".*legacy TorchScript-based ONNX export.*")
        warnings.filterwarnings("ignore", message=r".*feature will be removed.*", category=DeprecationWarning)
        torch.onnx.export(
            module,
            (example, *states),
            str(path),
            dynamo=False,
            opset_version=ONNX_OPSET,
            input_names=["obs", *(f"{name}_in" for name in state)],
            output_names=["actions", *(f"{name}_out" for name in state)],
        )


def export_policy(
    module: torch.nn.Module,
    out_dir: Path,
    *,
    contract_fields: dict,
    formats: Sequence[str] = FORMATS,
    golden_obs: np.ndarray | None = None,
    name: str = "policy",
    state_shapes: Mapping[str, Sequence[int]] | None = None,
) -> dict[str, Path]:
    """Write `module` in each format with its contract; return {format: contract path}.

    `module` maps a (1, obs_dim) float32 tensor to (1, num_actions). `contract_fields` holds every
    contract section except [policy] file/format and [golden] obs/action, which are written here
    (a [golden] atol may be given; 1e-5 otherwise). For an ONNX recurrent policy, `module.forward`
    takes (obs, *state) and returns (action, *new_state), with the state shapes in `state_shapes`
    by name ("h" becomes inputs "h_in" and outputs "h_out", as Isaac Lab names them).
    """
    state = dict(state_shapes or {})
    _check_fields(contract_fields, formats, state)
    out_dir = Path(out_dir)
    obs_dim = _obs_dim(contract_fields)
    golden = default_golden_obs(obs_dim) if golden_obs is None else np.asarray(golden_obs, dtype=np.float32)
    if golden.shape != (obs_dim,):
        raise ContractError(f"export golden_obs: expected shape ({obs_dim},) from contract_fields, got {golden.shape}")
    example = torch.zeros(1, obs_dim)
    joint_names = list(contract_fields["policy"]["joint_names"])
    period = float(contract_fields["policy"]["control_period_s"])

    was_training = module.training
    module.eval()  # dropout or normalisation updates must not reach the exported graph
    written: dict[str, Path] = {}
    try:
        with replacing_files(out_dir, name) as staging:
            for fmt in formats:
                policy_path = staging / f"{name}{_SUFFIX[fmt]}"
                if fmt == "torchscript":
                    _export_torchscript(module, policy_path, example)
                else:
                    _export_onnx(module, policy_path, example, state)
                action = _run_exported(fmt, policy_path, golden)
                reference = _run_module(module, golden, state if fmt == "onnx" else {})
                atol = float(contract_fields.get("golden", {}).get("atol", 1e-5))
                if not np.all(np.isfinite(action)):
                    raise ContractError(f"export {out_dir / policy_path.name}: the exported network gives non-finite "
                                        "actions for the golden obs; nothing was written")
                if not np.max(np.abs(action - reference)) <= atol:
                    raise ContractError(
                        f"export {out_dir / policy_path.name}: the exported file differs from the module by "
                        f"{np.max(np.abs(action - reference)):.3g} on the golden obs, expected <= atol {atol:g}"
                    )
                fields = _plain(contract_fields)
                fields["policy"] = {**fields["policy"], "file": policy_path.name, "format": fmt}
                fields["golden"] = {"atol": 1e-5, **fields.get("golden", {}), "obs": golden.tolist(),
                                    "action": action.tolist()}
                contract_path = staging / f"{name}{_CONTRACT_SUFFIX[fmt]}"
                contract_path.write_text(tomli_w.dumps(fields))
                load_policy(contract_path, joint_names, period)  # refuse now rather than on the robot
                written[fmt] = out_dir / contract_path.name
    finally:
        module.train(was_training)
    return written


def _run_module(module: torch.nn.Module, obs: np.ndarray, state: Mapping[str, Any]) -> np.ndarray:
    """The module's own raw output for `obs` from fresh state, leaving its state fresh."""
    reset = getattr(module, "reset_memory", None)
    with torch.inference_mode():
        if reset is not None:
            reset()
        out = module(torch.from_numpy(obs.copy()).view(1, -1), *(torch.zeros(tuple(s)) for s in state.values()))
        if reset is not None:
            reset()
    out = out[0] if isinstance(out, (tuple, list)) else out
    return out.numpy().reshape(-1).astype(np.float64)


def _run_exported(fmt: str, path: Path, obs: np.ndarray) -> np.ndarray:
    """The exported file's raw output for `obs` from fresh state, read back as the runner would."""
    if fmt == "torchscript":
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=r".*torch\.jit\.load.*", category=DeprecationWarning)
            loaded = torch.jit.load(str(path), map_location="cpu")
        loaded.eval()
        if hasattr(loaded, "reset_memory"):
            loaded.reset_memory()
        with torch.inference_mode():
            out = loaded(torch.from_numpy(obs.copy()).view(1, -1))
        action = out.numpy().reshape(-1).astype(np.float64)
    else:
        import onnxruntime as ort

        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        feeds = {i.name: np.zeros([d if isinstance(d, int) else 1 for d in i.shape], np.float32)
                 for i in session.get_inputs()[1:]}
        feeds[session.get_inputs()[0].name] = obs.reshape(1, -1)
        action = session.run(None, feeds)[0].reshape(-1).astype(np.float64)
    return action
