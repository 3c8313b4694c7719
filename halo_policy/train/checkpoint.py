"""Run directories: the resolved config as JSON, weights as safetensors, trainer state; all atomic.

    RUN/config.json          {"policy": PolicyConfig, "train": TrainConfig, "data": {...}, "format_version"}
    RUN/model.safetensors    the best weights so far (by validation loss): what `halo eval` loads
    RUN/last.safetensors     the latest weights
    RUN/trainer_state.safetensors  what --resume reads, in one atomic write and without pickle: the
                             latest weights, optimiser, scheduler, step, epoch, RNG states and the
                             early-stopping record (tensors as safetensors, the rest as JSON in its header)
    RUN/tb/                  TensorBoard logs
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file

from halo_policy.suite import removed_task_error

FORMAT_VERSION = 1
CONFIG, BEST, LAST, STATE = "config.json", "model.safetensors", "last.safetensors", "trainer_state.safetensors"
LEGACY_STATE = "trainer_state.pt"  # runs saved before 2026-12-24: a torch.save file, read with weights_only


class CheckpointError(ValueError):
    pass


def _atomic(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    write(tmp)
    with open(tmp, "rb") as f:
        os.fsync(f.fileno())
    os.replace(tmp, path)


def write_config(run: Path, config: dict[str, Any]) -> None:
    run.mkdir(parents=True, exist_ok=True)
    text = json.dumps(config | {"format_version": FORMAT_VERSION}, indent=2, default=str) + "\n"
    _atomic(run / CONFIG, lambda p: p.write_text(text))


def read_config(run: Path) -> dict[str, Any]:
    path = Path(run) / CONFIG
    if not path.is_file():
        raise CheckpointError(f"{run} is not a training run: {path} is missing")
    try:
        config = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path} is not valid JSON: {e}") from None
    task = config.get("data", {}).get("task") if isinstance(config, dict) else None
    removed = removed_task_error(str(task), f"run {run}")
    if removed:
        raise CheckpointError(removed)
    return config


def save_weights(path: Path, model: torch.nn.Module) -> None:
    state = {k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()}
    _atomic(path, lambda p: save_file(state, str(p)))


def load_weights(path: Path, model: torch.nn.Module) -> None:
    if not path.is_file():
        raise CheckpointError(f"no weights at {path}")
    try:
        state = load_file(str(path))
    except Exception as e:  # safetensors raises several types for a damaged file
        raise CheckpointError(f"{path} is not a readable safetensors file: {e}") from None
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{path} does not fit this policy: missing {sorted(missing)[:4]}, "
                              f"unexpected {sorted(unexpected)[:4]}")


def load_resume_weights(run: Path, trainer_state: dict[str, Any], model: torch.nn.Module) -> None:
    """The weights a resume continues from: those saved inside the trainer state (the same write as
    the optimiser's), or `last.safetensors` for runs saved before the state held them."""
    if "model" not in trainer_state:
        return load_weights(Path(run) / LAST, model)
    missing, unexpected = model.load_state_dict(trainer_state["model"], strict=False)
    if missing or unexpected:
        raise CheckpointError(f"{Path(run) / STATE}: its weights do not fit this policy: missing "
                              f"{sorted(missing)[:4]}, unexpected {sorted(unexpected)[:4]}")


def _pack(obj, tensors: dict[str, torch.Tensor]):
    """`obj` as JSON-able data, its tensors moved into `tensors` under numbered names. Dicts keep their
    key types (the optimiser's state is keyed by ints), tuples stay tuples."""
    if isinstance(obj, torch.Tensor):
        name = f"t{len(tensors)}"
        tensors[name] = obj.detach().cpu().contiguous()
        return {"__tensor__": name}
    if isinstance(obj, dict):
        return {"__dict__": [[_pack(k, tensors), _pack(v, tensors)] for k, v in obj.items()]}
    if isinstance(obj, tuple):
        return {"__tuple__": [_pack(v, tensors) for v in obj]}
    if isinstance(obj, list):
        return [_pack(v, tensors) for v in obj]
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(f"a trainer state holds only tensors, containers, numbers and text; got {type(obj).__name__}")


def _unpack(obj, tensors: dict[str, torch.Tensor]):
    if isinstance(obj, list):
        return [_unpack(v, tensors) for v in obj]
    if isinstance(obj, dict):
        if "__tensor__" in obj:
            return tensors[obj["__tensor__"]]
        if "__tuple__" in obj:
            return tuple(_unpack(v, tensors) for v in obj["__tuple__"])
        return {_unpack(k, tensors): _unpack(v, tensors) for k, v in obj["__dict__"]}
    return obj


def save_trainer_state(path: Path, state: dict[str, Any]) -> None:
    tensors: dict[str, torch.Tensor] = {}
    structure = json.dumps(_pack(state, tensors))
    _atomic(path, lambda p: save_file(tensors, str(p), metadata={"halo_trainer_state": structure}))


def trainer_state_path(run: Path) -> Path | None:
    """The run's trainer state (this version's, else a legacy one), or None."""
    for name in (STATE, LEGACY_STATE):
        if (Path(run) / name).is_file():
            return Path(run) / name
    return None


def load_trainer_state(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise CheckpointError(f"cannot resume: {path} is missing")
    if path.name == LEGACY_STATE:
        # weights_only: the unpickler builds tensors, containers and numbers only, so a crafted file in a
        # received run directory cannot run code on `--resume` (nor can `halo bench` or `halo run`, which resume)
        try:
            return torch.load(path, map_location="cpu", weights_only=True)
        except Exception as e:  # UnpicklingError for a forbidden global, RuntimeError/EOFError when truncated
            reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
            raise CheckpointError(f"cannot resume: {path} is not a trainer state written by `halo train` "
                                  f"(refused to load it: {reason})") from None
    try:
        from safetensors import safe_open

        with safe_open(str(path), framework="pt") as f:
            structure = (f.metadata() or {})["halo_trainer_state"]
            tensors = {k: f.get_tensor(k) for k in f.keys()}
        return _unpack(json.loads(structure), tensors)
    except Exception as e:  # a damaged header, missing tensors or metadata: safetensors raises several types
        reason = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"cannot resume: {path} is not a trainer state written by `halo train` "
                              f"({reason})") from None


def load_policy(run: str | os.PathLike, which: str = BEST, expect_policy: str | None = None):
    """(policy in eval mode, run config) from a run directory."""
    from halo_policy.models.config import PolicyConfig
    from halo_policy.models.policy import HaloPolicy

    from halo_policy.models.registry import policy_names

    run = Path(run)
    config = read_config(run)
    try:
        policy_cfg = PolicyConfig.from_saved(config["policy"])
    except ValueError as e:
        raise CheckpointError(f"{run / CONFIG}: {e}") from None
    if policy_cfg.policy not in policy_names():  # evaluation and analysis read the policy's recipe by name
        raise CheckpointError(f"{run / CONFIG}: unknown policy {policy_cfg.policy!r} (known: "
                              f"{', '.join(policy_names())}); saved by another version?")
    if expect_policy is not None and policy_cfg.policy != expect_policy:
        raise CheckpointError(f"{run} holds a {policy_cfg.policy!r} policy, not {expect_policy!r}")
    policy = HaloPolicy(policy_cfg)
    load_weights(run / which, policy)
    return policy.eval(), config
