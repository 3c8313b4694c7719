"""Grad-CAM-style attribution (paper, Appendix: spurious correlations): which image regions of the
history frames drive the action predicted at one decision point.

The policy sees frozen-backbone tokens, a (C, h, w) feature map per camera and frame (EfficientNet-
Lite0's block 10: 112 channels on 4x4 at 64 px). Those maps are exactly where Grad-CAM looks: the
episode's inputs up to the chosen query are replayed through the policy's parallel pass (equal to
the closed loop, which is checked), the target is differentiated with respect to every frame's
tokens A, and per frame and camera

    alpha_c = mean over positions of dY/dA_c,   cam = ReLU(sum_c alpha_c A_c)   (h, w)

upsampled over the frame. Maps share one colour scale across all frames of the step, so they
compare. A frame's share is its |dY/dA * A| summed (gradient times input), over all frames'.

Targets: "norm", half the squared norm of the predicted chunk's first stride (normalised units:
what moves the action as predicted), or an action dimension's index (its mean over the stride).
Gradient: "hard" differentiates the forward actually run (top-k layers: only the selected
entries); "straight-through" uses the training backward (the dense softmax's gradient).
"""

from __future__ import annotations

import math
import types
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from halo_policy.models import batch_keys as K


def _hard_attend(self, q, k_own, v_own, own_mask, mem_k, mem_v, memory_mask):
    """TopKAttention's forward without the straight-through substitution: the gradient of what it computes."""
    B = q.shape[0]
    mem_logits = self.logits(q, mem_k)
    visible = memory_mask.expand(B, -1, -1)[:, None]
    mem_logits = mem_logits.masked_fill(~visible, -1e9)
    own_logits = self.logits(q, k_own).masked_fill(~own_mask, -1e9)
    top = mem_logits.topk(min(self.k, mem_logits.shape[-1]), dim=-1).indices
    selected = torch.zeros_like(mem_logits, dtype=torch.bool).scatter_(-1, top, True) & visible
    weights = torch.cat([mem_logits.masked_fill(~selected, -1e9), own_logits], dim=-1).softmax(dim=-1)
    return weights @ torch.cat([mem_v, v_own], dim=2)


@contextmanager
def hard_gradients(policy):
    """Within: top-k layers backpropagate through their hard selection (instance override)."""
    patched = []
    for layer in policy.backbone.retrieval:
        if getattr(layer.attn, "name", "") == "topk":
            layer.attn.attend = types.MethodType(_hard_attend, layer.attn)
            patched.append(layer.attn)
    try:
        yield
    finally:
        for m in patched:
            del m.attend


def replay_batch(inputs: list[dict], q: int, stride: int, horizon: int, action_dim: int) -> dict[str, torch.Tensor]:
    """The parallel-pass batch of query `q` from the closed loop's per-query inputs (features
    (1, C, n, f), proprio, text, actions_since): memory frames 0..q-1, the query at frame q."""
    feats = torch.cat([inputs[i][K.FEATURES] for i in range(q + 1)])[None].float()  # (1, q+1, C, n, f)
    proprio = torch.cat([inputs[i][K.PROPRIO] for i in range(q + 1)])[None]  # (1, q+1, P)
    A = action_dim
    stride_actions = torch.zeros(1, q + 1, stride, A)
    for i in range(q):
        stride_actions[0, i] = inputs[i + 1][K.ACTIONS_SINCE][0]
    return {K.FEATURES: feats, K.PROPRIO: proprio, K.STRIDE_ACTIONS: stride_actions,
            K.FRAME_VALID: torch.ones(1, q + 1, dtype=torch.bool),
            K.TEXT: inputs[q][K.TEXT], K.TEXT_MASK: inputs[q][K.TEXT_MASK],
            K.QUERY_STEPS: torch.tensor([[q * stride]]), K.QUERY_STRIDES: torch.tensor([[q]]),
            K.TARGET_ACTIONS: torch.zeros(1, 1, horizon, A), K.TARGET_MASK: torch.ones(1, 1, horizon, dtype=torch.bool)}


def attribute(policy, inputs: list[dict], chunks: list[torch.Tensor], q: int, target: str = "norm",
              gradient: str = "hard") -> dict[str, Any]:
    """Grad-CAM maps of every frame 0..q for the action predicted at query `q`."""
    if gradient not in ("hard", "straight-through"):
        raise ValueError(f"gradient must be 'hard' or 'straight-through', got {gradient!r}")
    c = policy.config
    if target != "norm" and not (str(target).isdigit() and int(target) < c.action_dim):
        raise ValueError(f"attribution target must be 'norm' or an action dim 0..{c.action_dim - 1}, got {target!r}")
    batch = replay_batch(inputs, q, c.stride, c.horizon, c.action_dim)
    feats = batch[K.FEATURES].clone().requires_grad_(True)
    batch[K.FEATURES] = feats
    batch[K.QUERY_FEATURES] = feats[:, q:q + 1]  # the current view, the same tensor: its gradient lands there
    batch[K.QUERY_PROPRIO] = batch[K.PROPRIO][:, q:q + 1]
    captured = {}
    hook = policy.action_head.register_forward_hook(lambda m, a, out: captured.__setitem__("pred", out))
    try:
        with torch.enable_grad(), (hard_gradients(policy) if gradient == "hard" else _null()):
            policy(batch)
            pred = captured["pred"].unflatten(-1, (c.horizon, c.action_dim))[0, 0]  # (H, A) normalised
            first = pred[: c.stride]
            y = 0.5 * first.pow(2).sum() if target == "norm" else first[:, int(target)].mean()
            grads, = torch.autograd.grad(y, feats)
    finally:
        hook.remove()
    # the replay must be the closed loop's computation
    env_units = (pred.detach() * policy.action_std + policy.action_mean).numpy()
    closed = chunks[q][0].numpy()
    dims = [d for d in range(c.action_dim) if d not in c.binary_actions]
    matches = bool(np.allclose(env_units[:, dims], closed[:, dims], atol=1e-3, rtol=1e-3))
    A_ = feats.detach()[0]  # (F, C, n, f)
    G = grads[0]
    alpha = G.mean(dim=2, keepdim=True)  # (F, C, 1, f)
    cam = torch.relu((alpha * A_).sum(-1))  # (F, C, n)
    contrib = (G * A_).abs().sum(dim=(2, 3))  # (F, C)
    n = A_.shape[2]
    side = int(math.isqrt(n))
    shape = (side, side) if side * side == n else (1, n)
    total = float(contrib.sum()) or 1.0
    share = (contrib / total).numpy()
    return {"query": q, "step": q * c.stride, "stride": c.stride, "target": str(target), "gradient": gradient, "value": float(y.detach()),
            "matches_closed_loop": matches, "map_shape": list(shape),
            "cams": cam.reshape(cam.shape[0], cam.shape[1], *shape).numpy().round(6).tolist(),
            "frame_share": share.sum(1).round(6).tolist(), "camera_share": share.round(6).tolist()}


@contextmanager
def _null():
    yield


def plot_attribution(a: dict, frames: dict, path: Path, task: str, top: int = 7) -> Path:
    """The current frame and the history frames with the largest shares, Grad-CAM over each camera."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    cams = np.asarray(a["cams"])  # (F, C, h, w)
    share = np.asarray(a["frame_share"])
    q = a["query"]
    history = [int(i) for i in np.argsort(-share[:q])[:top]] if q else []
    order = [q] + sorted(history)
    vmax = float(cams.max()) or 1.0
    names = list(frames)
    fig, axes = plt.subplots(len(names), len(order), figsize=(1.5 * len(order), 1.6 * len(names) + 0.4),
                             squeeze=False)
    for j, f in enumerate(order):
        for ci, cam in enumerate(names):
            ax = axes[ci][j]
            img = frames[cam][f]
            H, W = img.shape[:2]
            heat = torch.nn.functional.interpolate(torch.as_tensor(cams[f, ci], dtype=torch.float32)[None, None],
                                                   size=(H, W), mode="bilinear", align_corners=False)[0, 0].numpy()
            ax.imshow(img)
            ax.imshow(heat, cmap="jet", alpha=0.45, vmin=0.0, vmax=vmax)
            ax.set_xticks([])
            ax.set_yticks([])
            if ci == 0:
                label = "now" if f == q else "past"
                ax.set_title(f"{label} t={f * a['stride']}\nshare {share[f]:.0%}", fontsize=6)
            if j == 0:
                ax.set_ylabel(cam, fontsize=7)
    fig.suptitle(f"{task}: Grad-CAM for the action at step {a['step']} (target {a['target']}, "
                 f"{a['gradient']} gradient)", fontsize=8)
    return save_figure(fig, path, dpi=100)
