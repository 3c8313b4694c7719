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

Event onsets: the same probe of ``events_so_far``, fitted on every frame of the other folds'
episodes and run over every frame of the held-out ones, says at which frame each event first shows.
The share of events placed at their true frame (the first one after the event) bounds how exactly a
policy or a VQA answer can tell when something happened ("for how many frames was the stove on?")
from what each frame shows; an occluded or tiny cue shows a frame or two late.

Object locations: ridge regression from one camera's features of a frame to an object's box in that
frame (the answer of a ``location`` question about that frame, look-alikes numbered by place as the
question writer numbers them), cross-validated over episodes, scored like ``halo eval-vqa`` scores a
box (IoU >= 0.5), against the training folds' mean box. A share near the mean box's says the frozen
tokens do not place that object even while the robot looks at it: a linear reader of them cannot
answer better from memory. The best of :data:`RIDGE_L2` is reported, which flatters the probe a little; as
a bound on what the features hold, that is the safe side.

Where the frozen features fail, ``pixel_reader`` asks whether the pixels hold the box: a small conv
net (:func:`pixel_boxes`, with coordinate channels) is trained from scratch on the raw frames of four
fifths of the episodes and scored on the rest, next to its fit on the frames it trained on. A high
fit and a low held-out share say the episodes' layouts are too few to learn the reading from.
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
RIDGE_L2 = (1e1, 1e2, 1e3, 1e4)  # on standardised features
MIN_BOX_FRAMES = 20  # an (object, camera) seen in fewer frames is not probed


def cv_accuracy(x: np.ndarray, y: np.ndarray, folds: int = 5, l2: float = 1e-2, seed: int = 0) -> float:
    """Cross-validated accuracy of an L2 logistic regression (LBFGS) predicting y (N,) from x (N, D);
    the features are standardised with each fold's training statistics."""
    n = len(y)
    if n < folds:
        raise ValueError(f"{n} episodes are too few for {folds}-fold cross-validation")
    order = np.random.default_rng(seed).permutation(n)
    hits = 0
    for k in range(folds):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        hits += int((fit_predict(x[train], y[train], x[test], l2) == y[test]).sum())
    return hits / n


def fit_predict(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, l2: float = 1e-2) -> np.ndarray:
    """Fit the L2 logistic regression (LBFGS) on standardised x_train -> the labels it gives x_test."""
    classes, y = np.unique(y_train, return_inverse=True)
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    xt = torch.tensor((x_train - mean) / std, dtype=torch.float32)
    xv = torch.tensor((x_test - mean) / std, dtype=torch.float32)
    yt = torch.tensor(y)
    w = torch.zeros(x_train.shape[1], len(classes), requires_grad=True)
    b = torch.zeros(len(classes), requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.cross_entropy(xt @ w + b, yt) + l2 * (w ** 2).sum()
        loss.backward()
        return loss

    opt.step(closure)
    with torch.no_grad():
        return classes[(xv @ w + b).argmax(1).numpy()]


def event_onsets(eps: list[dict[str, Any]], folds: int = 5, seed: int = 0) -> dict[str, Any] | None:
    """Where the frame-wise probe of events_so_far first counts each event, against the first frame
    after it, cross-validated over episodes. None when no episode has an event."""
    labels = [np.array([_label(e, EVENTS, f) for f in range(len(e["steps"]))]) for e in eps]
    if not any(lab.max() > 0 for lab in labels):
        return None
    order = np.random.default_rng(seed).permutation(len(eps))
    errors = []
    for k in range(folds):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        said = fit_predict(np.concatenate([eps[i]["features"] for i in train]),
                           np.concatenate([labels[i] for i in train]),
                           np.concatenate([eps[i]["features"] for i in test]))
        for i, counted in zip(test, np.split(said, np.cumsum([len(labels[i]) for i in test])[:-1])):
            for n in range(1, labels[i].max() + 1):  # the n-th event: its true and its probed frame
                seen = np.flatnonzero(counted >= n)
                probed = seen[0] if len(seen) else len(counted)  # never seen: one frame past the end
                errors.append((n, int(probed - np.flatnonzero(labels[i] >= n)[0])))
    order_of, errors = np.array(errors).T

    def summary(e: np.ndarray) -> dict[str, Any]:
        return {"events": len(e), "exact": round(float(np.mean(e == 0)), 3),
                "within_one": round(float(np.mean(np.abs(e) <= 1)), 3),
                "late": round(float(np.mean(e > 0)), 3), "mean_abs_frames": round(float(np.abs(e).mean()), 2)}

    # per event order too: a state that reverts (the stove off again) looks like the start, so later
    # events may be harder to place from one frame than the first
    return summary(errors) | {"by_order": [summary(errors[order_of == n]) for n in range(1, order_of.max() + 1)]}


def box_hits(pred, truth) -> float:
    """The share of predicted boxes (N, 4) that `halo eval-vqa` would count right against truth (N, 4)."""
    from halo_policy.vqa.families import values_match

    pairs = zip(np.asarray(pred).tolist(), np.asarray(truth).tolist())
    return float(np.mean([values_match("box", p, t) for p, t in pairs]))


def ridge_boxes(x: list[np.ndarray], y: list[np.ndarray], folds: int = 5, seed: int = 0) -> dict[str, Any]:
    """Cross-validated ridge regression from features x[i] (n_i, D) to boxes y[i] (n_i, 4) of episode i,
    folds over episodes: the share of held-out boxes within IoU 0.5 and the mean absolute error per
    coordinate (pixels), for the best l2 of :data:`RIDGE_L2` and for the training folds' mean box."""
    order = np.random.default_rng(seed).permutation(len(x))
    said = {l2: [] for l2 in RIDGE_L2}
    mean_said, truth = [], []
    for k in range(folds):
        test = order[k::folds]
        train = np.setdiff1d(order, test)
        xt = np.concatenate([x[i] for i in train]).astype(np.float64)
        yt = np.concatenate([y[i] for i in train]).astype(np.float64)
        xv = np.concatenate([x[i] for i in test]).astype(np.float64)
        mean, std = xt.mean(0), xt.std(0) + 1e-6
        xt, xv = (xt - mean) / std, (xv - mean) / std
        y_mean = yt.mean(0)
        # one eigendecomposition serves every l2: of the kernel (dual form) when frames are fewer than
        # features, else of the features' Gram matrix
        if len(xt) <= xt.shape[1]:
            s, v = np.linalg.eigh(xt @ xt.T)
            proj, cross = v.T @ (yt - y_mean), xv @ xt.T @ v
        else:
            s, v = np.linalg.eigh(xt.T @ xt)
            proj, cross = v.T @ (xt.T @ (yt - y_mean)), xv @ v
        for l2 in RIDGE_L2:
            said[l2].append(cross @ (proj / (s + l2)[:, None]) + y_mean)
        mean_said.append(np.repeat(y_mean[None], len(xv), 0))
        truth.append(np.concatenate([y[i] for i in test]))
    truth = np.concatenate(truth)

    def score(pred: list[np.ndarray]) -> tuple[float, float]:
        pred = np.concatenate(pred)
        return box_hits(pred, truth), float(np.abs(pred - truth).mean())

    scores = {l2: score(p) for l2, p in said.items()}
    best = max(RIDGE_L2, key=lambda l2: (scores[l2][0], -scores[l2][1]))
    base = score(mean_said)
    size = truth[:, 2:] - truth[:, :2]
    return {"frames": len(truth), "episodes": len(x), "iou50": round(scores[best][0], 3),
            "mae_px": round(scores[best][1], 2), "l2": best, "mean_box_iou50": round(base[0], 3),
            "mean_box_mae_px": round(base[1], 2), "box_wh_px": [round(float(v), 1) for v in size.mean(0)]}


def with_coordinates(x: torch.Tensor) -> torch.Tensor:
    """uint8 or float images (M, 3, H, W) in [0, 255] -> (M, 5, H, W): centred colours and each pixel's
    (x, y) in [-1, 1]; a box is a position, and convs alone do not know where they are."""
    M, _, H, W = x.shape
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, H, device=x.device), torch.linspace(-1, 1, W, device=x.device),
                            indexing="ij")
    return torch.cat([x.float() / 255.0 - 0.5, torch.stack([xs, ys])[None].expand(M, -1, -1, -1)], 1)


def shift_batch(x: torch.Tensor, y: torch.Tensor, shift: int,
                gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Each image of x (B, 3, H, W) moved by its own random (dx, dy) in [-shift, shift] (edges
    replicated) and its boxes y (B, ..., 4) with it: new layouts from the ones recorded."""
    H, W = x.shape[-2:]
    padded = torch.nn.functional.pad(x.float(), (shift,) * 4, mode="replicate")
    d = torch.randint(-shift, shift + 1, (len(x), 2), generator=gen)
    out = torch.stack([padded[i, :, shift - dy:shift - dy + H, shift - dx:shift - dx + W]
                       for i, (dx, dy) in enumerate(d.tolist())])
    inside = torch.tensor([W, H, W, H], dtype=y.dtype)  # a box moved past an edge is cut there
    moved = y + d.repeat(1, 2).view(len(x), *([1] * (y.dim() - 2)), 4).to(y.dtype)
    return out, moved.clamp(min=torch.zeros_like(inside), max=inside)


def pixel_boxes(frames: list[np.ndarray], boxes: list[np.ndarray], holdout: int = 5, iters: int = 2000,
                seed: int = 0, shift: int = 0) -> dict[str, Any]:
    """A small conv net trained from scratch on frames[i] (n_i, H, W, 3) uint8 to boxes[i] (n_i, 4) of
    episode i, every `holdout`-th episode held out: the share of boxes within IoU 0.5 on the held-out
    frames and on (up to 512 of) the training frames, and the held-out error per coordinate. With
    `shift` > 0 each training batch is moved by up to that many pixels (`shift_batch`)."""
    gen = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    test = np.zeros(len(frames), bool)
    test[np.random.default_rng(seed).permutation(len(frames))[::holdout]] = True

    def stack(which: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.tensor(np.concatenate([frames[i] for i in np.flatnonzero(which)])).permute(0, 3, 1, 2)
        return x, torch.tensor(np.concatenate([boxes[i] for i in np.flatnonzero(which)]), dtype=torch.float32)

    (xt, yt), (xv, yv) = stack(~test), stack(test)
    H, W = xt.shape[-2:]
    net = torch.nn.Sequential(
        torch.nn.Conv2d(5, 24, 3, 2, 1), torch.nn.GELU(), torch.nn.Conv2d(24, 32, 3, 2, 1), torch.nn.GELU(),
        torch.nn.Conv2d(32, 64, 3, 2, 1), torch.nn.GELU(), torch.nn.Flatten(),
        torch.nn.Linear(64 * ((H + 7) // 8) * ((W + 7) // 8), 128), torch.nn.GELU(), torch.nn.Linear(128, 4))
    opt = torch.optim.AdamW(net.parameters(), 1e-3, weight_decay=1e-2)
    centre, scale = yt.mean(0), 10.0  # pixels to the net's units
    for _ in range(iters):
        b = torch.randint(len(xt), (64,), generator=gen)
        x, y = shift_batch(xt[b], yt[b], shift, gen) if shift else (xt[b], yt[b])
        loss = (net(with_coordinates(x)) - (y - centre) / scale).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    net.eval()
    with torch.no_grad():
        said_v = net(with_coordinates(xv)) * scale + centre
        said_t = net(with_coordinates(xt[:512])) * scale + centre

    return {"iou50": round(box_hits(said_v, yv), 3), "train_iou50": round(box_hits(said_t, yt[:512]), 3),
            "mae_px": round(float((said_v - yv).abs().mean()), 2), "train_frames": len(xt), "test_frames": len(xv),
            "iters": iters, "shift": shift}


def box_locations(store, eps: list[dict[str, Any]], folds: int = 5, progress: bool = True,
                  pixel_reader: tuple[str, ...] = (), pixel_iters: int = 2000, pixel_shift: int = 0) -> dict[str, Any]:
    """Per (camera, object) seen in at least MIN_BOX_FRAMES frames of `folds` or more episodes: the
    ridge probe of its box from that camera's features (:func:`ridge_boxes`), keyed "camera/object";
    for the keys in `pixel_reader`, also the conv net on the raw frames (:func:`pixel_boxes`)."""
    from halo_policy.vqa.describe import AnnotationDescriber, number_by_place
    from halo_policy.vqa.tasks import profile_for

    describer = AnnotationDescriber()
    descs = []
    for e in eps:
        with store.open_episode(e["index"]) as ep:
            if not ep.object_names:
                return {}  # imported data without annotations: nothing to score boxes against
            descs.append(describer.describe(ep, e["index"]))
    stems = profile_for(descs[0].task).numbered_by_place
    descs = [number_by_place(d, stems) for d in descs]
    out = {}
    names = list(dict.fromkeys(n for d in descs for n in d.object_names))  # first-seen order
    known = [f"{camera}/{name}" for camera in descs[0].cameras for name in names]
    unknown = sorted(set(pixel_reader) - set(known))
    if unknown:  # before the work, not after it
        raise ValueError(f"--pixel-reader {', '.join(unknown)}: no such camera/object; this data has "
                         f"{', '.join(known)}")
    for camera in descs[0].cameras:
        for name in names:
            x, y, where = [], [], []
            for d, e in zip(descs, eps):
                if name not in d.object_names or camera not in d.cameras:
                    continue
                c, o = d.camera_index(camera), d.object_names.index(name)
                frames = np.flatnonzero(d.visible[:, c, o])
                if len(frames):
                    x.append(e["camera_features"][camera][frames])
                    y.append(d.boxes[frames, c, o])
                    where.append((e["index"], frames))
            key = f"{camera}/{name}"
            if len(x) < folds or sum(len(b) for b in y) < MIN_BOX_FRAMES:
                continue
            r = out[key] = ridge_boxes(x, y, folds)
            if progress:
                print(f"  {key}: box IoU>=0.5 {r['iou50']:.2f} (mean box {r['mean_box_iou50']:.2f})", flush=True)
            if key in pixel_reader:
                images = []
                for i, frames in where:
                    with store.open_episode(i) as ep:
                        images.append(np.asarray(ep.read(f"frames/{camera}"))[frames])
                r["pixel_cnn"] = pixel_boxes(images, y, holdout=folds, iters=pixel_iters, shift=pixel_shift)
                if progress:
                    print(f"  {key}: conv net on the pixels {r['pixel_cnn']['iou50']:.2f} held out, "
                          f"{r['pixel_cnn']['train_iou50']:.2f} on its training frames", flush=True)
    return out


def _episodes(store, cache) -> list[dict[str, Any]]:
    """Per episode: its index, frame features (F, D) and per camera, frame steps, decision frame,
    hidden values, event steps."""
    out = []
    for i in cache.episode_indices:
        with store.open_episode(i) as ep:
            steps = np.asarray(ep.read("frame_steps"))
            before = np.flatnonzero(steps <= ep.decision_step)
            features = np.concatenate([np.asarray(cache.features(i, c), np.float32).reshape(len(steps), -1)
                                       for c in cache.cameras], axis=1)
            out.append({
                "index": i, "features": features,  # the cameras side by side, equal widths
                "camera_features": dict(zip(cache.cameras, np.split(features, len(cache.cameras), axis=1))),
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
          folds: int = 5, progress: bool = True, pixel_reader: tuple[str, ...] = (),
          pixel_iters: int = 2000, pixel_shift: int = 0) -> dict[str, Any]:
    """The probe's figures for dataset `data` (its feature cache is built if missing); `pixel_reader`
    names "camera/object" keys whose boxes a conv net also learns from the raw frames."""
    from halo_policy.data import DatasetStore
    from halo_policy.data.feature_cache import build_cache
    from halo_policy.models.vision import build_backbone

    t0 = time.perf_counter()
    data = Path(data)
    cache = build_cache(data, build_backbone(backbone, weights), progress=progress)
    store = DatasetStore(data)
    eps = _episodes(store, cache)
    names = _variables(eps)
    locations = box_locations(store, eps, folds, progress, tuple(pixel_reader), pixel_iters, pixel_shift)
    if not names and not locations:
        raise ValueError(f"{data}: no hidden variable takes 2-{MAX_CLASSES} values across its episodes, "
                         "there are no task events and no annotated object boxes: nothing to probe")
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
    onsets = event_onsets(eps, folds) if EVENTS in names else None
    return {"kind": KIND, "data": str(data), "task": str(store.read_manifest().get("task", "?")),
            "backbone": cache.identity, "episodes": len(eps), "folds": folds, "features": int(eps[0]["features"].shape[1]),
            "variables": variables, "event_onsets": onsets, "locations": locations,
            "seconds": round(time.perf_counter() - t0, 2)}


def format_probe(result: dict[str, Any]) -> str:
    lines = [f"probe of {result['task']} ({result['episodes']} episodes, {result['backbone']}, "
             f"{result['folds']}-fold linear probe on one frame's features)",
             f"{'variable':<16}{'first frame':>14}{'decision frame':>17}{'chance (decision)':>19}"]
    for name, v in result["variables"].items():
        lines.append(f"{name:<16}{v['first']['accuracy']:>14.2f}{v['decision']['accuracy']:>17.2f}"
                     f"{v['decision']['chance']:>19.2f}")
    o = result.get("event_onsets")
    if o:
        lines.append(f"event onsets ({o['events']} events, probed on every frame): at the true frame "
                     f"{o['exact']:.2f}, within one frame {o['within_one']:.2f}, late {o['late']:.2f}, "
                     f"mean error {o['mean_abs_frames']:.2f} frames")
        for n, b in enumerate(o["by_order"], 1):
            lines.append(f"  event {n} ({b['events']}): at the true frame {b['exact']:.2f}, within one frame "
                         f"{b['within_one']:.2f}, late {b['late']:.2f}")
    locations = result.get("locations") or {}
    if locations:
        lines.append("object boxes from the same frame's features of one camera (ridge; IoU >= 0.5 as eval-vqa "
                     "scores a box):")
        lines.append(f"{'camera/object':<28}{'frames':>8}{'box w x h':>14}{'IoU>=0.5':>10}{'(mean box)':>12}"
                     f"{'px error':>10}{'(mean box)':>12}")
        for key, r in locations.items():
            w, h = r["box_wh_px"]
            lines.append(f"{key:<28}{r['frames']:>8}{f'{w:.1f} x {h:.1f}':>14}{r['iou50']:>10.2f}"
                         f"{r['mean_box_iou50']:>12.2f}{r['mae_px']:>10.2f}{r['mean_box_mae_px']:>12.2f}")
        for key, r in locations.items():
            if "pixel_cnn" in r:
                c = r["pixel_cnn"]
                moved = f", moved by up to {c['shift']} px," if c.get("shift") else ""
                lines.append(f"{key}: a conv net trained on the raw frames of {c['train_frames']} frames{moved} "
                             f"places {c['iou50']:.2f} of {c['test_frames']} held-out boxes ({c['mae_px']:.2f} px off) "
                             f"and {c['train_iou50']:.2f} of the boxes it trained on")
    return "\n".join(lines)


def plot_probe(result: dict[str, Any], path: Path) -> Path:
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    locations = result.get("locations") or {}
    fig, axes = plt.subplots(1, 2 if locations else 1, figsize=(12.8 if locations else 6.4, 4), squeeze=False)
    ax = axes[0, 0]
    for i, (name, v) in enumerate(result["variables"].items()):
        colour = f"C{i}"
        ax.plot(v["curve"]["t"], v["curve"]["accuracy"], "o-", color=colour, label=name)
        ax.plot(v["curve"]["t"], v["curve"]["chance"], ":", color=colour, label=f"{name}: chance")
    ax.set_xlabel("normalised episode time of the probed frame")
    ax.set_ylabel(f"{result['folds']}-fold probe accuracy")
    ax.set_ylim(0, 1.05)
    ax.set_title(f"{result['task']}: hidden state read from one frame ({result['backbone']})", fontsize=9)
    ax.legend(fontsize=7)
    if locations:
        ax, keys = axes[0, 1], list(locations)
        at = np.arange(len(keys))
        ax.barh(at + 0.2, [locations[k]["iou50"] for k in keys], 0.4, label="ridge probe")
        ax.barh(at - 0.2, [locations[k]["mean_box_iou50"] for k in keys], 0.4, color="0.7", label="mean box")
        ax.set_yticks(at, keys, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlim(0, 1.05)
        ax.set_xlabel("share of boxes within IoU 0.5")
        ax.set_title("object boxes from the same frame's features of one camera", fontsize=9)
        ax.legend(fontsize=7)
    return save_figure(fig, path, dpi=120)
