"""Where the hand closes: the gripper closes of a `halo eval` result, measured against one object.

`halo eval` records every close of the executed gripper command (`GripperCloses` in
eval/runner.py): the hand's position, each annotated object's offset from it, and which objects
rose within the next steps. Split into the closes that picked the object up and those that did not,
the offsets say whether a missed grasp closed beside the object (x or y off), above it (the fingers
came down on its top), or over another place altogether.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

KIND = "halo.grasps"
NEAR = 0.01  # metres: a close this near the object in x and y counts as centred


def load_eval(path) -> dict[str, Any]:
    path = Path(path)
    try:
        result = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path}: not a readable `halo eval` result: {exc}") from exc
    if not isinstance(result, dict) or not isinstance(result.get("episodes"), list):
        raise ValueError(f"{path}: not a `halo eval` result (no 'episodes' list)")
    return result


def grasp_summary(result: dict[str, Any], obj: str, source: str = "the result") -> dict[str, Any]:
    """Every close's offset from `obj`, and per group (picked `obj` up, or not) the count, the
    median |dx|, |dy| and height above the object's centre, and the share centred within NEAR."""
    rows = [{"seed": ep["seed"], "success": bool(ep["success"]), **close}
            for ep in result["episodes"] for close in ep.get("closes") or []]
    if not rows:
        raise ValueError(f"{source} records no gripper closes: evaluated before `halo eval` recorded them, or "
                         "the policy never closed the gripper; rerun `halo eval`")
    names = sorted(rows[0]["offsets"])
    if obj not in rows[0]["offsets"]:
        raise ValueError(f"object {obj!r} is not annotated in {result.get('task', 'this task')}; choose one of {names}")
    table = []
    for r in rows:
        dx, dy, dz = r["offsets"][obj]
        table.append({"seed": r["seed"], "step": r["step"], "episode_success": r["success"],
                      "picked": obj in (r["lifted"] or []), "dx": dx, "dy": dy, "height": -dz})
    groups = {}
    for name, picked in (("picked", True), ("missed", False)):
        sel = [t for t in table if t["picked"] == picked]
        if not sel:
            groups[name] = {"closes": 0}
            continue
        dx, dy, h = (np.array([t[k] for t in sel]) for k in ("dx", "dy", "height"))
        groups[name] = {"closes": len(sel), "median_abs_dx": float(np.median(np.abs(dx))),
                        "median_abs_dy": float(np.median(np.abs(dy))), "median_height": float(np.median(h)),
                        "centred": float(np.mean((np.abs(dx) < NEAR) & (np.abs(dy) < NEAR)))}
    return {"kind": KIND, "task": result.get("task"), "run_dir": result.get("run_dir"), "object": obj,
            "episodes": len(result["episodes"]), "closes": len(table), "groups": groups, "rows": table}


def format_grasps(summary: dict[str, Any]) -> str:
    lines = [f"{summary['task']}: {summary['closes']} gripper closes in {summary['episodes']} episodes, "
             f"offsets from {summary['object']!r} (cm)",
             f"{'closes':<8} {'n':>4} {'|dx|':>6} {'|dy|':>6} {'height':>7} {'centred':>8}"]
    for name, g in summary["groups"].items():
        if not g["closes"]:
            lines.append(f"{name:<8} {0:>4}")
            continue
        lines.append(f"{name:<8} {g['closes']:>4} {100 * g['median_abs_dx']:>6.1f} {100 * g['median_abs_dy']:>6.1f} "
                     f"{100 * g['median_height']:>7.1f} {g['centred']:>8.2f}")
    lines.append(f"(medians; height: the hand above the object's centre; centred: within {100 * NEAR:.0f} cm in x and y)")
    return "\n".join(lines)


def plot_grasps(summary: dict[str, Any], path) -> Path:
    """Where each close happened relative to the object (x, y), and how high the hand was."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()
    fig, (top, side) = plt.subplots(1, 2, figsize=(8, 3.6))
    bins = np.histogram_bin_edges([100 * r["height"] for r in summary["rows"]], bins=20)  # shared by both groups
    for picked, colour, label in ((True, "tab:green", "picked up"), (False, "tab:red", "missed")):
        sel = [r for r in summary["rows"] if r["picked"] == picked]
        if not sel:
            continue
        top.scatter([100 * r["dx"] for r in sel], [100 * r["dy"] for r in sel], s=14, c=colour, alpha=0.7, label=label)
        side.hist([100 * r["height"] for r in sel], bins=bins, color=colour, alpha=0.6, label=label)
    top.axhline(0, color="grey", lw=0.5)
    top.axvline(0, color="grey", lw=0.5)
    top.set_xlabel(f"{summary['object']} - hand, x (cm)")
    top.set_ylabel("y (cm)")
    top.set_aspect("equal", adjustable="datalim")
    top.legend(fontsize=7)
    side.set_xlabel(f"hand above the {summary['object']}'s centre (cm)")
    side.set_ylabel("closes")
    fig.suptitle(f"{summary['task']}: {summary['closes']} gripper closes in {summary['episodes']} episodes", fontsize=9)
    return save_figure(fig, path)
