"""Policies by name: each is a PolicyConfig recipe on the shared network (no copied training loops).

- `halo`: top-k retrieval (the paper's method), co-trained on VQA when given a question file;
  `halo_no_vqa`: the same network, which `halo bench` trains without one (the paper's ablation).
- `standard_transformer`: full attention over the memory (the paper's Standard Transformer).
- Sparse attention in place of top-k, at the same budget k (models/attention.py): `window`,
  `strided`, `hierarchical`, `gated`.
- `smt`: Scene Memory Transformer-like, the history pooled by attention into one embedding.
- `lstm`, `mamba`: the retrieval layers read the memory through a recurrent scan over the entries
  (an LSTM; a pure-PyTorch selective state-space scan) instead of attention (models/recurrent.py).
- `hand_designed`: MemER-like keyframes: full attention, but the retrieval layers see only entries of
  keyframes chosen by a rule (a change in the objects seen, or a task event; envs/keyframes.py).
- `sam2act_pp`: object-centric memory: the camera entries hold the annotated objects' box centres
  and visibility per camera (envs/object_centres.py) instead of image features; full attention.
- `remember`: a memory of text: each camera entry is the stage-1 VQA text of what the camera saw,
  embedded by all-MiniLM-L6-v2 (baselines/memory_inputs.py); full attention.
- `transformer_xl`: segment recurrence only: no retrieval layers' memory access; the local layers
  attend to the cached states of the last two segments (16 strides) of entries.
- Controls: `no_memory` (the same network with an empty memory) and `oracle` (no memory, but the
  privileged hidden variable, `Task.oracle_features`, at every query).
"""

from __future__ import annotations

import dataclasses

from halo_policy import presets
from halo_policy.models.config import PolicyConfig
from halo_policy.models.encoders import square_grid_side

_POLICIES: dict[str, dict] = {}



def register_policy(name: str, **recipe) -> None:
    if name in _POLICIES:
        raise ValueError(f"policy {name!r} is already registered")
    _POLICIES[name] = recipe


def policy_names() -> list[str]:
    return list(_POLICIES)


def policy_config(name: str, preset: str = "quick", **overrides) -> PolicyConfig:
    """The resolved config of policy `name` on `preset`; overrides name PolicyConfig fields."""
    if name not in _POLICIES:
        raise ValueError(f"unknown policy {name!r}; choose one of {', '.join(_POLICIES)}")
    presets.check(preset)
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    unknown = set(overrides) - fields
    if unknown:
        raise ValueError(f"unknown policy option(s) {sorted(unknown)}")
    n_tokens = overrides.get("n_tokens", 0)
    if "keypoints" not in overrides and n_tokens and square_grid_side(n_tokens) is None:
        overrides = overrides | {"keypoints": 0}  # keypoints need a square token grid (a ViT's CLS token breaks it)
    return PolicyConfig(policy=name, **(presets.MODEL[preset] | _POLICIES[name] | overrides))


register_policy("halo", attention="topk", use_memory=True)
register_policy("standard_transformer", attention="full", use_memory=True)
register_policy("halo_no_vqa", attention="topk", use_memory=True)
register_policy("no_memory", attention="none", use_memory=False)
register_policy("oracle", attention="none", use_memory=False, oracle_dim=4)  # envs.base.ORACLE_DIM
for _name in ("window", "strided", "hierarchical", "gated"):
    register_policy(_name, attention=_name, use_memory=True)
register_policy("smt", attention="pooled", use_memory=True)
register_policy("lstm", attention="lstm", use_memory=True)
register_policy("mamba", attention="mamba", use_memory=True)
register_policy("token_merging", attention="merged", use_memory=True, k=16)  # a budget of 16 merged slots
register_policy("transformer_xl", attention="none", use_memory=True, window=48)
register_policy("hand_designed", attention="full", use_memory=True, keyframes_only=True)
register_policy("sam2act_pp", attention="full", use_memory=True, memory_input="objects")
register_policy("remember", attention="full", use_memory=True, memory_input="text")
