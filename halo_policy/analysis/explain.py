"""Retrieval views (paper, Appendix: retrieved information): which memory entries a policy's
retrieval layers selected at every decision point of one closed-loop episode.

The policy is driven exactly as in evaluation (`halo_policy.eval.runner`); forward hooks on its
retrieval layers recompute, from the layer's own inputs, what each head of the readout token (the
token the action head reads) picked: for `topk` the k entries of highest cosine similarity
(`TopKAttention.logits`, the same selection as its forward), with their softmax weight; for `full`
attention the k entries of highest attention weight. The model is not modified.

Memory entry i of a policy with E entries per stride (one per camera, one for the actions) is
entry i % E of stride i // E: the camera frame rendered at step stride * 8, or the 8 actions
executed from that step on.

Outputs in OUT: explain.json, timeline.png (entry time against decision time, coloured by weight),
views/query_NNN.png (the current view and the selected frames and actions, per layer) and
explain.html; with attribution steps also attribution_step_NNN.png (`attribution.py`).
"""

from __future__ import annotations

import html
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from halo_policy.models import batch_keys as K
from halo_policy.models.attention import rotate

KIND = "halo.explain"
ACTION_NAMES = ("dx", "dy", "dz", "grip")


class SelectionRecorder:
    """Forward hooks on every retrieval layer's attention; `calls` gets one list per policy query
    (call `start_query()` before each) of per-layer dicts with, for the readout token and each
    head, the selected entry indices, their scores (cosine for topk, logit for full) and weights."""

    def __init__(self, policy, token: int = -1):
        self.token = token
        self.calls: list[list[dict]] = []
        self._active = False
        self._hooks = []
        for layer in policy.backbone.retrieval:
            name = getattr(layer.attn, "name", "")
            if name not in ("topk", "full"):
                raise ValueError(f"retrieval views need 'topk' or 'full' attention, this policy has {name!r}")
            self._hooks.append(layer.attn.register_forward_hook(self._hook))

    def start_query(self) -> None:
        self.calls.append([])
        self._active = True

    def close(self) -> None:
        for h in self._hooks:
            h.remove()
        self._active = False

    @torch.no_grad()
    def _hook(self, module, args, output) -> None:
        if not self._active:
            return
        x, own_mask, mem_k, mem_v, memory_mask, steps = (*args, None)[:6]  # steps: rotary time codes
        if mem_k is None or mem_k.shape[2] == 0:
            self.calls[-1].append({"indices": [], "scores": [], "weights": []})
            return
        B, Lq = x.shape[0], x.shape[1]
        q = rotate(module.split(module.q(x)), steps if module.rotary else None)  # (B, H, Lq, dh)
        k_own, _ = module.memory_kv(x, steps)
        visible = memory_mask.expand(B, -1, -1)[:, None]  # (B, 1, Lq, N)
        if module.name == "topk":
            mem = module.logits(q, mem_k).masked_fill(~visible, -1e9)
            own = module.logits(q, k_own).masked_fill(~own_mask, -1e9)
            k = min(module.k, mem.shape[-1])
            top = mem.topk(k, dim=-1).indices
            selected = torch.zeros_like(mem, dtype=torch.bool).scatter_(-1, top, True) & visible
            weights = torch.cat([mem.masked_fill(~selected, -1e9), own], dim=-1).softmax(-1)[..., :mem.shape[-1]]
            scores = mem / module.log_scale.exp()  # the cosine similarity
        else:  # full attention: the dense weights (as scaled_dot_product_attention computes them)
            scale = 1.0 / math.sqrt(module.dh)
            mem = (q @ mem_k.transpose(-1, -2) * scale).masked_fill(~visible, -1e9)
            own = (q @ k_own.transpose(-1, -2) * scale).masked_fill(~own_mask, -1e9)
            weights = torch.cat([mem, own], dim=-1).softmax(-1)[..., :mem.shape[-1]]
            top = weights.topk(min(module.k, mem.shape[-1]), dim=-1).indices
            scores = mem
        t = self.token % Lq
        self.calls[-1].append({"indices": top[0, :, t].tolist(),  # (H, k)
                               "scores": scores[0, :, t].gather(-1, top[0, :, t]).tolist(),
                               "weights": weights[0, :, t].gather(-1, top[0, :, t]).tolist()})


def describe_entry(index: int, entries_per_stride: int, cameras: list[str], stride: int) -> dict[str, Any]:
    s, slot = divmod(int(index), entries_per_stride)
    kind = cameras[slot] if slot < len(cameras) else "actions"
    return {"index": int(index), "stride": s, "step": s * stride, "kind": kind}


def aggregate_layer(layer: dict, n_heads: int) -> list[dict]:
    """Entries a layer's heads selected, merged over heads: mean weight over heads (0 where a head
    did not pick it), the best score, how many heads picked it; highest weight first."""
    merged: dict[int, dict] = {}
    for h, (idx, sc, w) in enumerate(zip(layer["indices"], layer["scores"], layer["weights"])):
        for i, s, wt in zip(idx, sc, w):
            m = merged.setdefault(int(i), {"index": int(i), "weight": 0.0, "score": -math.inf, "heads": 0})
            m["weight"] += wt / n_heads
            m["score"] = max(m["score"], s)
            m["heads"] += 1
    return sorted(merged.values(), key=lambda m: -m["weight"])


class _Capture:
    """Wraps predict_action_chunk: keeps every query's inputs and output, opens a recorder slot."""

    def __init__(self, policy, recorder: SelectionRecorder):
        self.policy, self.recorder, self.inputs, self.chunks = policy, recorder, [], []
        self._original = policy.predict_action_chunk

    def __call__(self, obs, offset: int = 0):
        self.recorder.start_query()
        self.inputs.append({k: (None if v is None else v.detach().clone()) for k, v in obs.items()})
        chunk = self._original(obs, offset=offset)
        self.chunks.append(chunk.detach().clone())
        return chunk


def choose_views(queries: list[dict], events: list[dict], stride: int, views: int) -> list[int]:
    """Queries shown in detail: the first query after each task event, then evenly spaced ones."""
    n = len(queries)
    chosen = []
    for e in events:
        q = min(n - 1, math.ceil(int(e["step"]) / stride))
        if q not in chosen and q > 0:
            chosen.append(q)
    for q in np.linspace(1, n - 1, num=max(views, 1)).round().astype(int).tolist() if n > 1 else []:
        if len(chosen) >= views:
            break
        if q not in chosen:
            chosen.append(q)
    return sorted(chosen[:views])


def explain(run_dir, seed: int, task: str | None = None, out=None, weights: str = "last", views: int = 8,
            max_steps: int | None = None, attribution_steps=(), attribution_target: str = "norm",
            gradient: str = "hard", top_entries: int = 8) -> dict[str, Any]:
    """Run one episode of the run's policy on `seed`, record its retrievals, write the views to `out`
    (default RUN/explain/seed_S). Returns the JSON-able result (also written as explain.json)."""
    from halo_policy.data.store import write_json
    from halo_policy.envs.base import CAMERAS
    from halo_policy.eval.runner import EvalSpec, backbone_fields, EvalContext, load_run, run_episode

    t0 = time.perf_counter()
    policy, config, dcfg, task = load_run(run_dir, task, weights)
    if not policy.config.use_memory:
        raise ValueError(f"run {run_dir} has no memory ({policy.config.policy}): there is nothing retrieved to show")
    out = Path(out) if out is not None else Path(run_dir) / "explain" / f"seed_{seed}"
    name, bb_weights = backbone_fields(dcfg)
    spec = EvalSpec(run_dir=str(run_dir), task=task, preset=dcfg["preset"], image_size=int(dcfg["image_size"]),
                    backbone=name, backbone_weights=bb_weights, max_steps=max_steps, weights=weights)
    from halo_policy.eval.runner import load_backbone

    backbone = load_backbone(name, bb_weights)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    ctx = None
    try:
        ctx = EvalContext(spec, policy, backbone)  # checks and warms up the agent first
        recorder = SelectionRecorder(policy)
        capture = _Capture(policy, recorder)
        policy.predict_action_chunk = capture
        try:
            res = run_episode(ctx.agent, ctx.env, seed, record_frames=True, keep_actions=True)
        finally:
            del policy.predict_action_chunk  # the instance attribute; the method shows through again
            recorder.close()
        events = [{"name": e.name, "step": int(e.step)} for e in ctx.env.task.events]
    finally:
        if ctx is not None:
            ctx.close()
        torch.set_num_threads(threads)

    c = policy.config
    stride, E, H = c.stride, c.entries_per_stride, c.n_heads
    cams = list(CAMERAS)
    queries = []
    for q, layers in enumerate(recorder.calls):
        entry = {"query": q, "step": q * stride, "memory_entries": q * E if c.use_memory else 0, "layers": []}
        for li, layer in enumerate(layers):
            merged = aggregate_layer(layer, H) if layer["indices"] else []
            for m in merged:
                m.update(describe_entry(m["index"], E, cams, stride))
            entry["layers"].append({"layer": li, "heads": [
                [describe_entry(i, E, cams, stride) | {"score": s, "weight": w} for i, s, w in zip(idx, sc, ws)]
                for idx, sc, ws in zip(layer["indices"], layer["scores"], layer["weights"])], "merged": merged})
        queries.append(entry)

    out.mkdir(parents=True, exist_ok=True)
    frames, actions = res["frames"], res["actions"]
    shown = choose_views(queries, events, stride, views)
    view_files = []
    for q in shown:
        path = out / "views" / f"query_{q:03d}.png"
        plot_view(queries[q], frames, actions, stride, path, top_entries, task)
        view_files.append(str(path.relative_to(out)))
    timeline = plot_timeline(queries, events, E, cams, stride, out / "timeline.png", res, task, c)

    attributions = []
    if attribution_steps:
        from halo_policy.analysis.attribution import attribute, plot_attribution

        for step in attribution_steps:
            q = min(len(capture.inputs) - 1, max(0, int(step) // stride))
            a = attribute(policy, capture.inputs, capture.chunks, q, target=attribution_target, gradient=gradient)
            png = plot_attribution(a, frames, out / f"attribution_step_{q * stride:03d}.png", task)
            a["png"] = str(png.relative_to(out))
            attributions.append(a)

    result = {
        "kind": KIND, "run_dir": str(run_dir), "task": task, "policy": c.policy, "attention": c.attention, "k": c.k,
        "weights": weights, "seed": int(seed), "success": res["success"], "decision_correct": res["decision_correct"],
        "failure": res["failure"], "steps": res["steps"], "stride": stride, "entries_per_stride": E,
        "cameras": cams, "events": events, "views": [{"query": q, "step": q * stride, "png": f}
                                                     for q, f in zip(shown, view_files)],
        "timeline_png": str(timeline.relative_to(out)), "queries": queries, "attributions": attributions,
        "html": "explain.html", "wall_s": time.perf_counter() - t0,
    }
    write_json(out / "explain.json", result)
    write_explain_html(result, out / "explain.html")
    return result


# --- pictures ------------------------------------------------------------------------------------
def _action_text(actions: np.ndarray, start: int, stride: int) -> str:
    seg = actions[start:start + stride]
    if len(seg) == 0:
        return "(none)"
    mean = seg.mean(0)
    lines = [f"{n} {v:+.2f}" for n, v in zip(ACTION_NAMES, mean[:3])]
    if len(mean) > 3:
        lines.append("grip " + ("closed" if mean[3] > 0 else "open"))
    return "\n".join(lines)


def plot_view(query: dict, frames: dict, actions: np.ndarray, stride: int, path: Path, top: int, task: str) -> Path:
    """One decision point: the current views, then per retrieval layer its top entries."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    layers = [layer for layer in query["layers"] if layer["merged"]]
    cols = 1 + top
    rows = max(1, len(layers))
    fig, axes = plt.subplots(rows, cols, figsize=(1.45 * cols, 1.75 * rows), squeeze=False)
    q = query["query"]
    cams = list(frames)
    now = np.concatenate([frames[cam][q] for cam in cams], axis=0)  # cameras stacked
    for r in range(rows):
        ax = axes[r][0]
        ax.imshow(now)
        ax.set_title(f"now t={query['step']}" if r == 0 else "", fontsize=7)
        ax.set_ylabel(f"layer {layers[r]['layer']}" if layers else "", fontsize=7)
        ax.set_xticks([])
        ax.set_yticks([])
        merged = layers[r]["merged"][:top] if layers else []
        for j in range(top):
            ax = axes[r][1 + j]
            ax.set_xticks([])
            ax.set_yticks([])
            if j >= len(merged):
                ax.axis("off")
                continue
            m = merged[j]
            if m["kind"] == "actions":
                ax.set_facecolor("#f3f0e6")
                ax.text(0.5, 0.5, _action_text(actions, m["step"], stride), ha="center", va="center", fontsize=6,
                        family="monospace", transform=ax.transAxes)
            else:
                ax.imshow(frames[m["kind"]][m["stride"]])
            ax.set_title(f"t={m['step']} {'acts' if m['kind'] == 'actions' else m['kind'][:5]}\nw {m['weight']:.2f} s {m['score']:.2f} h{m['heads']}",
                         fontsize=6)
    fig.suptitle(f"{task}: decision at step {query['step']}, {query['memory_entries']} entries in memory "
                 f"(w weight, s score, h heads)", fontsize=8)
    return save_figure(fig, path, dpi=100)


def plot_timeline(queries, events, E, cams, stride, path: Path, res: dict, task: str, cfg) -> Path:
    """Decision time (x) against the time of the entries selected (y), one marker per entry and
    kind, size and colour by mean weight over the last retrieval layer's heads."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    kinds = cams + ["actions"]
    marks = dict(zip(kinds, ("o", "s", "^", "D", "v")))
    fig, ax = plt.subplots(figsize=(7.5, 3.6))
    last_sc = None
    for kind in kinds:
        xs, ys, ws = [], [], []
        for q in queries:
            if not q["layers"] or not q["layers"][-1]["merged"]:
                continue
            for m in q["layers"][-1]["merged"]:
                if m["kind"] == kind:
                    xs.append(q["step"])
                    ys.append(m["step"])
                    ws.append(m["weight"])
        if xs:
            last_sc = ax.scatter(xs, ys, c=ws, s=8 + 60 * np.asarray(ws), marker=marks[kind], cmap="viridis",
                                 vmin=0, vmax=max(0.05, max(ws)), label=kind, edgecolors="none")
    for e in events:
        ax.axvline(e["step"], color="tab:red", lw=0.8, alpha=0.6)
        ax.axhline(e["step"], color="tab:red", lw=0.5, alpha=0.25)
        ax.text(e["step"], ax.get_ylim()[1] if queries else 0, e["name"], rotation=90, fontsize=6, va="top",
                ha="right", color="tab:red")
    top = max([q["step"] for q in queries] + [stride])
    ax.plot([0, top], [0, top], color="grey", lw=0.5, ls=":")
    ax.set_xlabel("decision step")
    ax.set_ylabel("step of the selected entry")
    if last_sc is not None:
        fig.colorbar(last_sc, ax=ax, label="weight (last retrieval layer)")
        ax.legend(fontsize=7, loc="upper left")
    ax.set_title(f"{task}, seed {res['seed']}: {cfg.policy} ({cfg.attention}, k={cfg.k}) "
                 f"{'success' if res['success'] else 'failure'} in {res['steps']} steps", fontsize=9)
    return save_figure(fig, path, dpi=110)


def write_explain_html(result: dict, path: Path) -> Path:
    """A static page: the timeline, every detailed view and attribution, and a table of all queries."""
    e = html.escape
    rows = []
    for q in result["queries"]:
        layers = q["layers"]
        if not layers or not layers[-1]["merged"]:
            continue
        picked = ", ".join(f"{m['kind']}@{m['step']} ({m['weight']:.2f})" for m in layers[-1]["merged"][:6])
        rows.append(f"<tr><td>{q['step']}</td><td>{q['memory_entries']}</td><td>{e(picked)}</td></tr>")
    views = "\n".join(f"<figure><img src='{e(v['png'])}' alt='retrieval at step {v['step']}'>"
                      f"<figcaption>decision at step {v['step']}</figcaption></figure>" for v in result["views"])
    attrs = "\n".join(f"<figure><img src='{e(a['png'])}' alt='attribution at step {a['step']}'>"
                      f"<figcaption>Grad-CAM at step {a['step']} (target {e(a['target'])}, "
                      f"{e(a['gradient'])} gradient)</figcaption></figure>" for a in result["attributions"])
    events = ", ".join(f"{e(ev['name'])} at {ev['step']}" for ev in result["events"]) or "none"
    page = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>retrieval views: {e(result['task'])} seed {result['seed']}</title>
<style>body{{font-family:sans-serif;margin:1.5em;max-width:1200px}} img{{max-width:100%}}
table{{border-collapse:collapse;font-size:0.85em}} td,th{{border:1px solid #ccc;padding:2px 6px}}
figure{{margin:0.8em 0}}</style></head><body>
<h1>Retrieval views: {e(result['task'])}, seed {result['seed']}</h1>
<p>{e(result['policy'])} ({e(result['attention'])}, k={result['k']}), run {e(result['run_dir'])};
{'success' if result['success'] else 'failure'} in {result['steps']} steps; task events: {events}.</p>
<figure><img src="{e(result['timeline_png'])}" alt="timeline of retrievals"></figure>
<h2>Decision points</h2>
{views}
{'<h2>Attribution</h2>' + attrs if attrs else ''}
<h2>Every query (last retrieval layer, mean weight over heads)</h2>
<table><tr><th>step</th><th>entries</th><th>selected (kind@step (weight))</th></tr>
{''.join(rows)}</table>
</body></html>
"""
    path.write_text(page)
    return path
