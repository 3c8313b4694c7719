"""Probe: what can one frame's frozen features tell about the episode's hidden state?

A memory task is one where the cue is visible early and gone when the robot must act on it. This
measures that for a dataset and a backbone, before any policy is trained: a linear classifier
(L2-regularised logistic regression on standardised features, all tokens of every camera) reads a
variable from ONE frame per episode, scored by k-fold cross-validation over episodes, at

- the first frame;
- the decision frame, the last frame rendered at or before the episode's decision step (what a
  reactive policy decides from);
- ``bins`` points of normalised episode time (frame round(f * (F - 1)) for f in [0, 1]).

Variables: every entry of the episodes' ``hidden`` record that takes 2 to :data:`MAX_CLASSES` values
across the dataset (RetrieveObject's ``target_slot``, ReturnToContainer's ``source_slot``, ...), and
``events_so_far``, the number of task events before each frame (blocks stored, stove switched).
High accuracy at the first frame and chance at the decision frame is what a memory task should show.
The majority share is the chance level. Accuracy well above chance where a policy fails says the
backbone sees what matters and the policy does not use it.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

KIND = "halo.probe"
MAX_CLASSES = 10
EVENTS = "events_so_far"


def cv_accuracy(x: np.ndarray, y: np.ndarray, folds: int = 5, l2: float = 1e-2, seed: int = 0) -> float:
    """Cross-validated accuracy of an L2 logistic regression (LBFGS) predicting y (N,) from x (N, D);
    the features are standardised with each fold's training statistics."""
    n = len(y)
    if n < folds:
        raise ValueError(f"{n} episodes are too few for {folds}-fold cross-validation")
    classes, y = np.unique(y, return_inverse=True)
    order = np.random.default_rng(seed).permutation(n)
    hits = 0
    for k in range(folds):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        mean, std = x[train].mean(0), x[train].std(0) + 1e-6
        xt = torch.tensor((x[train] - mean) / std, dtype=torch.float32)
        xv = torch.tensor((x[test] - mean) / std, dtype=torch.float32)
        yt = torch.tensor(y[train])
        w = torch.zeros(x.shape[1], len(classes), requires_grad=True)
        b = torch.zeros(len(classes), requires_grad=True)
        opt = torch.optim.LBFGS([w, b], max_iter=200, line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            loss = torch.nn.functional.cross_entropy(xt @ w + b, yt) + l2 * (w ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            hits += int(((xv @ w + b).argmax(1).numpy() == y[test]).sum())
    return hits / n


def _episodes(store, cache) -> list[dict[str, Any]]:
    """Per episode: frame features (F, D), frame steps, decision frame, hidden values, event steps."""
    out = []
    for i in cache.episode_indices:
        with store.open_episode(i) as ep:
            steps = np.asarray(ep.read("frame_steps"))
            before = np.flatnonzero(steps <= ep.decision_step)
            out.append({
                "features": np.concatenate([np.asarray(cache.features(i, c), np.float32).reshape(len(steps), -1)
                                            for c in cache.cameras], axis=1),
                "steps": steps, "decision_frame": int(before[-1]) if len(before) else 0,
                "hidden": ep.hidden, "event_steps": sorted(int(e["step"]) for e in ep.events),
            })
    return out


def _label(ep: dict, name: str, frame: int):
    if name == EVENTS:
        return sum(s < ep["steps"][frame] for s in ep["event_steps"])
    return ep["hidden"][name]


def _variables(eps: list[dict]) -> list[str]:
    names = []
    for key in sorted(eps[0]["hidden"]):
        values = {repr(e["hidden"].get(key)) for e in eps}
        if all(isinstance(e["hidden"].get(key), (int, bool, str)) for e in eps) and 2 <= len(values) <= MAX_CLASSES:
            names.append(key)
    counts = {_label(e, EVENTS, f) for e in eps for f in range(len(e["steps"]))}
    if 2 <= len(counts) <= MAX_CLASSES:
        names.append(EVENTS)
    return names


def probe(data, backbone: str = "efficientnet_lite0", weights: str | None = None, bins: int = 10,
          folds: int = 5, progress: bool = True) -> dict[str, Any]:
    """The probe's figures for dataset `data` (its feature cache is built if missing)."""
    from halo_policy.data import DatasetStore
    from halo_policy.data.feature_cache import build_cache
    from halo_policy.models.vision import build_backbone

    t0 = time.perf_counter()
    data = Path(data)
    cache = build_cache(data, build_backbone(backbone, weights), progress=progress)
    store = DatasetStore(data)
    eps = _episodes(store, cache)
    names = _variables(eps)
    if not names:
        raise ValueError(f"{data}: no hidden variable takes 2-{MAX_CLASSES} values across its episodes, "
                         "and there are no task events: nothing to probe")
    grid = np.linspace(0, 1, bins + 1)

    def score(name: str, frames: list[int]) -> dict[str, Any]:
        """The probe of `name` from frame frames[i] of episode i."""
        y = np.array([_label(e, name, f) for e, f in zip(eps, frames)])
        x = np.stack([e["features"][f] for e, f in zip(eps, frames)])
        counts = np.unique(y, return_counts=True)[1]
        acc = cv_accuracy(x, y, folds) if len(counts) > 1 else 1.0
        return {"accuracy": round(acc, 3), "chance": round(float(counts.max() / len(y)), 3), "classes": len(counts)}

    variables = {}
    for name in names:
        curve = [score(name, [int(round(f * (len(e["steps"]) - 1))) for e in eps]) for f in grid]
        v = variables[name] = {
            "first": score(name, [0] * len(eps)), "decision": score(name, [e["decision_frame"] for e in eps]),
            "curve": {"t": [round(float(f), 3) for f in grid], "accuracy": [c["accuracy"] for c in curve],
                      "chance": [c["chance"] for c in curve]},
        }
        if progress:
            print(f"  {name}: first {v['first']['accuracy']:.2f}, decision {v['decision']['accuracy']:.2f}", flush=True)
    return {"kind": KIND, "data": str(data), "task": str(store.read_manifest().get("task", "?")),
            "backbone": cache.identity, "episodes": len(eps), "folds": folds, "features": int(eps[0]["features"].shape[1]),
            "variables": variables, "seconds": round(time.perf_counter() - t0, 2)}


def format_probe(result: dict[str, Any]) -> str:
    lines = [f"probe of {result['task']} ({result['episodes']} episodes, {result['backbone']}, "
             f"{result['folds']}-fold linear probe on one frame's features)",
             f"{'variable':<16}{'first frame':>14}{'decision frame':>17}{'chance (decision)':>19}"]
    for name, v in result["variables"].items():
        lines.append(f"{name:<16}{v['first']['accuracy']:>14.2f}{v['decision']['accuracy']:>17.2f}"
                     f"{v['decision']['chance']:>19.2f}")
    return "\n".join(lines)


def plot_probe(result: dict[str, Any], path: Path) -> Path:
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    fig, ax = plt.subplots(figsize=(6.4, 4))
    for i, (name, v) in enumerate(result["variables"].items()):
        colour = f"C{i}"
        ax.plot(v["curve"]["t"], v["curve"]["accuracy"], "o-", color=colour, label=name)
        ax.plot(v["curve"]["t"], v["curve"]["chance"], ":", color=colour, label=f"{name}: chance")
    ax.set_xlabel("normalised episode time of the probed frame")
    ax.set_ylabel(f"{result['folds']}-fold probe accuracy")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"{result['task']}: hidden state read from one frame ({result['backbone']})", fontsize=9)
    ax.legend(fontsize=7)
    return save_figure(fig, path, dpi=120)
