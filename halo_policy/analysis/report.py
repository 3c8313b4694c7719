"""`halo report DIR`: one static HTML page from whatever our commands left in a directory.

Recognised (searched recursively; anything else is listed, not parsed):
- the main job's report.json / report.png (`halo run`): a table per task and policy;
- bench results.json / results.md (`halo bench`): records of task x policy x seed;
- evaluation results (`halo eval`: success_rate, ci95, outcomes, failure shares, episodes);
- drift, probe, toy and explain outputs (`halo drift`, `halo probe`, `halo toy`, `halo explain`: their "kind"
  field);
- VQA audits (*.audit.json with the *.audit.png beside it);
- training summaries (train_summary.json);
- rollout videos (*.mp4) and every other PNG.

Paths in the page are relative to it, so the directory can be copied or served as it is. The page
is written to DIR/report.html, an index of what went where to DIR/report_index.json.
"""

from __future__ import annotations

import html
import json
import os
from pathlib import Path
from typing import Any

KIND = "halo.report"
HTML_NAME, INDEX_NAME = "report.html", "report_index.json"
_e = html.escape


def _load(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None


def _is_eval(d) -> bool:
    return isinstance(d, dict) and "success_rate" in d and "ci95" in d and isinstance(d.get("episodes"), list)


def _is_job(d) -> bool:
    return isinstance(d, dict) and isinstance(d.get("tasks"), dict) and all(
        isinstance(t, dict) and "policies" in t for t in d["tasks"].values()) and bool(d["tasks"])


def _bench_records(d) -> list[dict] | None:
    rows = d if isinstance(d, list) else (d.get("records") or d.get("results") if isinstance(d, dict) else None)
    # `halo bench` records: one per cell, a failed cell carries "error" instead of the results
    if isinstance(rows, list) and rows and all(isinstance(r, dict) and ("success_rate" in r or "error" in r)
                                               for r in rows) and any("success_rate" in r for r in rows):
        return rows
    return None


def classify(path: Path, data) -> str:
    name = path.name
    if isinstance(data, dict) and str(data.get("kind", "")).startswith("halo."):
        return data["kind"].removeprefix("halo.")
    if name.endswith(".audit.json"):
        return "audit"
    if _is_job(data):
        return "job"
    if _bench_records(data) is not None:
        return "bench"
    if _is_eval(data):
        return "eval"
    if name == "train_summary.json":
        return "train"
    return "other"


def _fmt(v, spec=".3f") -> str:
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return format(v, spec)
    if isinstance(v, (list, tuple)) and len(v) == 2 and all(isinstance(x, (int, float)) for x in v):
        return f"[{v[0]:.2f}, {v[1]:.2f}]"
    return str(v)


def _table(head: list[str], rows: list[list]) -> str:
    th = "".join(f"<th>{_e(h)}</th>" for h in head)
    body = "".join("<tr>" + "".join(f"<td>{_e(_fmt(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{th}</tr>{body}</table>"


class _Page:
    def __init__(self, root: Path, out: Path):
        self.root, self.base, self.sections, self.used = root, out.parent, [], set()

    def rel(self, p: Path) -> str:
        self.used.add(Path(p).resolve())
        return _e(os.path.relpath(p, self.base).replace(os.sep, "/"))

    def img(self, p: Path, caption: str = "") -> str:
        cap = f"<figcaption>{_e(caption)}</figcaption>" if caption else ""
        return f"<figure><img src='{self.rel(p)}' alt='{_e(caption or p.name)}'>{cap}</figure>"

    def add(self, title: str, body: str) -> None:
        if body:
            self.sections.append((title, body))


def build_report(directory, out=None) -> dict[str, Any]:
    """Scan `directory`, write the page (default DIR/report.html) and DIR/report_index.json."""
    from halo_policy.data.store import write_json

    root = Path(directory)
    if not root.is_dir():
        raise ValueError(f"report: {directory!r} is not a directory")
    out = Path(out) if out is not None else root / HTML_NAME
    files = sorted(p for p in root.rglob("*") if p.is_file() and not any(part.startswith(".") for part in
                                                                        p.relative_to(root).parts))
    jsons: dict[str, list[tuple[Path, Any]]] = {}
    for p in files:
        if p.suffix == ".json" and p.name != INDEX_NAME:
            data = _load(p)
            if data is not None:
                jsons.setdefault(classify(p, data), []).append((p, data))
    page = _Page(root, out)
    rel_name = lambda p: str(p.relative_to(root))  # noqa: E731

    # main job
    body = ""
    for p, d in jsons.get("job", []):
        rows = []
        for task, t in d["tasks"].items():
            for pol, r in t["policies"].items():
                rows.append([task, pol, r.get("success_rate"), r.get("ci95"), r.get("decision_accuracy"),
                             r.get("best_val_l1"), r.get("mean_latency_ms")])
        body += f"<h3>{_e(rel_name(p))}</h3>" + _table(
            ["task", "policy", "success", "95% CI", "decision acc.", "best val l1", "latency ms"], rows)
        png = p.with_suffix(".png")
        if png.is_file():
            body += page.img(png, rel_name(png))
    page.add("Main job", body)

    # bench
    body = ""
    for p, d in jsons.get("bench", []):
        recs = _bench_records(d)
        keys = [k for k in ("task", "policy", "seed", "success_rate", "ci95", "memory_failure_rate",
                            "manipulation_failure_rate", "decision_accuracy", "episodes", "epochs", "error")
                if any(k in r for r in recs)]
        body += f"<h3>{_e(rel_name(p))}</h3>" + _table(keys, [[r.get(k) for k in keys] for r in recs])
        png = p.with_suffix(".png")
        if png.is_file():
            body += page.img(png, rel_name(png))
    for p in files:
        if p.name == "results.md":
            body += f"<h3>{_e(rel_name(p))}</h3><pre>{_e(p.read_text(errors='replace'))}</pre>"
    page.add("Benchmark", body)

    # evaluations
    evals = jsons.get("eval", [])
    if evals:
        rows = [[rel_name(p), d.get("task"), d.get("policy"), d.get("attention"), d.get("num_episodes"),
                 d.get("success_rate"), d.get("ci95"), d.get("decision_accuracy"), d.get("memory_failure_rate"),
                 d.get("manipulation_failure_rate"), d.get("mean_latency_ms")] for p, d in evals]
        body = _table(["file", "task", "policy", "attention", "episodes", "success", "95% CI", "decision acc.",
                       "memory fail", "manip. fail", "latency ms"], rows)
        body += "<p>Outcomes per episode (S success, f failed with the memory decision right, x wrong, . none):</p>"
        body += "".join(f"<p><code>{_e(rel_name(p))}</code>: <code>{_e(d.get('outcomes', ''))}</code></p>"
                        for p, d in evals)
        details = [[rel_name(p), k, v] for p, d in evals for k, v in (d.get("failure_details") or {}).items()]
        if details:
            body += _table(["file", "failure", "episodes"], details)
        page.add("Closed-loop evaluations", body)

    # drift
    drifts = jsons.get("drift", [])
    if drifts:
        rows = [[d.get("task"), d.get("policy"), d.get("attention"), d.get("num_episodes"), d.get("js_divergence"),
                 d.get("js_ci95"),
                 ", ".join(f"{x:.3f}" for x in d.get("js_per_dim", [])), d.get("expert_split_js"),
                 d.get("policy_success_rate"), rel_name(p)] for p, d in drifts]
        body = _table(["task", "policy", "attention", "episodes", "JSD (joint)", "95% bootstrap", "JSD per dim",
                       "expert vs expert",
                       "success", "file"], rows)
        body += "".join(page.img(p.with_suffix(".png"), rel_name(p.with_suffix(".png")))
                        for p, _ in drifts if p.with_suffix(".png").is_file())
        page.add("Drift: Jensen-Shannon divergence to the expert", body)

    # probe
    probes = jsons.get("probe", [])
    if probes:
        rows = [[d.get("task"), name, v["first"]["accuracy"], v["decision"]["accuracy"], v["decision"]["chance"],
                 d.get("episodes"), rel_name(p)] for p, d in probes for name, v in d.get("variables", {}).items()]
        body = _table(["task", "variable", "first frame", "decision frame", "chance", "episodes", "file"], rows)
        body += "".join(page.img(p.with_suffix(".png"), rel_name(p.with_suffix(".png")))
                        for p, _ in probes if p.with_suffix(".png").is_file())
        page.add("Probe: the hidden state in one frame's frozen features", body)

    # toy
    body = ""
    for p, d in jsons.get("toy", []):
        cfg = d.get("config", {})
        rows = [[c.get("bits"), c.get("context"), c.get("k"), c.get("accuracy"), c.get("bit_accuracy"),
                 c.get("chance"), c.get("steps")] for c in d.get("cells", [])]
        body += f"<h3>{_e(rel_name(p))}</h3><p>{len(rows)} cells, {_fmt(d.get('wall_s'), '.0f')} s, " \
                f"up to {_e(str(cfg.get('steps')))} updates per cell</p>"
        png = p.with_suffix(".png")
        if png.is_file():
            body += page.img(png, rel_name(png))
        body += "<details><summary>every cell</summary>" + _table(
            ["bits", "N", "k", "accuracy", "bits right", "chance", "updates"], rows) + "</details>"
    page.add("Toy study: k against context length N", body)

    # retrieval views
    body = ""
    for p, d in jsons.get("explain", []):
        folder = p.parent
        link = folder / d.get("html", "explain.html")
        body += f"<h3>{_e(d.get('task', ''))} seed {_e(str(d.get('seed')))}: {_e(str(d.get('policy')))} " \
                f"({'success' if d.get('success') else 'failure'} in {d.get('steps')} steps)</h3>"
        if link.is_file():
            body += f"<p><a href='{page.rel(link)}'>all decision points</a></p>"
        if d.get("timeline_png") and (folder / d["timeline_png"]).is_file():
            body += page.img(folder / d["timeline_png"], "retrievals over the episode")
        for v in d.get("views", [])[:4]:
            if (folder / v["png"]).is_file():
                body += page.img(folder / v["png"], f"decision at step {v['step']}")
        for a in d.get("attributions", []):
            if a.get("png") and (folder / a["png"]).is_file():
                body += page.img(folder / a["png"], f"Grad-CAM at step {a['step']}")
    page.add("Retrieval views and attribution", body)

    # VQA audits
    body = ""
    for p, d in jsons.get("audit", []):
        scalars = [[k, v] for k, v in (d.items() if isinstance(d, dict) else []) if isinstance(v, (int, float, str))]
        body += f"<h3>{_e(rel_name(p))}</h3>" + (_table(["field", "value"], scalars[:30]) if scalars else "")
        png = p.with_name(p.name.removesuffix(".json") + ".png")
        if png.is_file():
            body += page.img(png, rel_name(png))
    page.add("VQA audits", body)

    # training
    trains = jsons.get("train", [])
    if trains:
        keys = ["epochs", "steps", "best_val_l1", "best_epoch", "train_seconds", "stop"]
        page.add("Training", _table(["run"] + keys, [[rel_name(p.parent)] + [d.get(k) for k in keys]
                                                     for p, d in trains]))

    # videos
    videos = [p for p in files if p.suffix == ".mp4"]
    if videos:
        page.add("Rollout videos", "".join(
            f"<figure><video controls muted preload='metadata' src='{page.rel(v)}'></video>"
            f"<figcaption>{_e(rel_name(v))}</figcaption></figure>" for v in videos[:24]))

    # everything else
    rest = [p for p in files if p.suffix == ".png" and p.resolve() not in page.used and p.name != "report_screenshot.png"]
    page.add("Other figures", "".join(page.img(p, rel_name(p)) for p in rest[:60]))
    others = [p for p, _ in jsons.get("other", [])]
    if others:
        page.add("Other results", "<ul>" + "".join(f"<li><a href='{page.rel(p)}'>{_e(rel_name(p))}</a></li>"
                                                   for p in others) + "</ul>")

    toc = "".join(f"<li><a href='#s{i}'>{_e(t)}</a></li>" for i, (t, _) in enumerate(page.sections))
    sections = "".join(f"<section id='s{i}'><h2>{_e(t)}</h2>{b}</section>" for i, (t, b) in enumerate(page.sections))
    text = f"""<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>HALO report: {_e(root.resolve().name)}</title>
<link rel="icon" href="data:,">
<style>body{{font-family:sans-serif;margin:1.5em auto;max-width:1250px;padding:0 1em}}
img{{max-width:100%}} video{{max-width:420px}} table{{border-collapse:collapse;font-size:0.85em;margin:0.5em 0}}
td,th{{border:1px solid #ccc;padding:2px 6px;text-align:left}} figure{{margin:0.8em 0}}
figcaption{{font-size:0.8em;color:#555}} pre{{background:#f6f6f6;padding:0.5em;overflow-x:auto}}</style>
</head><body>
<h1>HALO report: {_e(str(root))}</h1>
<p>{len(files)} files scanned; {len(page.sections)} sections.</p>
<ul>{toc}</ul>
{sections or '<p>Nothing recognised in this directory.</p>'}
</body></html>
"""
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(text)
    index = {"kind": KIND, "directory": str(root), "html": str(out),
             "sections": [t for t, _ in page.sections],
             "files": {kind: [rel_name(p) for p, _ in items] for kind, items in sorted(jsons.items())},
             "images": sum(1 for _ in page.used if str(_).endswith(".png")), "videos": len(videos)}
    write_json(root / INDEX_NAME, index)
    return index


def format_report_index(index: dict[str, Any]) -> str:
    lines = [f"report written to {index['html']}: {index['images']} images, {index['videos']} videos"]
    for kind, names in index["files"].items():
        lines.append(f"  {kind:<8} {len(names):>3}  {', '.join(names[:4])}{' ...' if len(names) > 4 else ''}")
    lines.append("sections: " + ", ".join(index["sections"]))
    return "\n".join(lines)
