"""Evaluation statistics: Wilson score intervals, per-run summaries, and a readable table.

Per-episode results (what `halo_policy.eval.runner` produces) are dicts with at least
``seed``, ``success`` (bool), ``decision_correct`` (bool or None: no decision taken), ``steps``,
``wall_s`` and ``latencies_ms`` (one entry per policy query: backbone encoding + inference).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

# one character per episode in `outcomes`
OUTCOME_LEGEND = {
    "S": "success",
    "f": "failed, memory decision right",
    "x": "failed, memory decision wrong",
    ".": "failed, no decision taken",
}


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when n == 0."""
    if n < 0 or successes < 0 or successes > n:
        raise ValueError(f"need 0 <= successes <= n, got successes={successes}, n={n}")
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    z2 = z * z
    denom = 1.0 + z2 / n
    centre = (p + z2 / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def outcome_char(result: dict[str, Any]) -> str:
    if result["success"]:
        return "S"
    dc = result.get("decision_correct")
    return "." if dc is None else ("f" if dc else "x")


def failure_breakdown(results: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Shares of all episodes that failed on memory and on manipulation (the taxonomy of
    docs/failures.md, from each result's "failure"), and counts per detail, most frequent first.
    Results without a "failure" field (older runs) count as "unclassified"."""
    n = len(results)
    kinds = {"memory": 0, "manipulation": 0, "unclassified": 0}
    details: dict[str, int] = {}
    for r in results:
        if r["success"]:
            continue
        f = r.get("failure")
        kind = f["kind"] if f else "unclassified"
        kinds[kind] += 1
        if f:
            key = f"{kind}: {f['detail']}"
            details[key] = details.get(key, 0) + 1
    return {
        "memory_failure_rate": kinds["memory"] / n if n else None,
        "manipulation_failure_rate": kinds["manipulation"] / n if n else None,
        "failure_counts": kinds,
        "failure_details": dict(sorted(details.items(), key=lambda kv: (-kv[1], kv[0]))),
    }


def summarize(results: Sequence[dict[str, Any]], wall_s: float | None = None) -> dict[str, Any]:
    """Aggregate per-episode results. `wall_s` is the whole evaluation's wall time (default: the
    sum of the episodes' wall times, i.e. what one worker would have taken)."""
    n = len(results)
    successes = sum(bool(r["success"]) for r in results)
    lo, hi = wilson_interval(successes, n)
    decisions = [bool(r["decision_correct"]) for r in results if r.get("decision_correct") is not None]
    latencies = np.asarray([x for r in results for x in r.get("latencies_ms", [])], dtype=np.float64)
    steps = [int(r["steps"]) for r in results]
    episode_wall = float(sum(float(r.get("wall_s", 0.0)) for r in results))
    return {
        "num_episodes": n,
        "successes": successes,
        "success_rate": successes / n if n else None,
        "ci95": [lo, hi],
        "decisions": len(decisions),
        "decision_accuracy": float(np.mean(decisions)) if decisions else None,
        "queries": int(latencies.size),
        "mean_latency_ms": float(latencies.mean()) if latencies.size else None,
        "p95_latency_ms": float(np.percentile(latencies, 95)) if latencies.size else None,
        "mean_episode_steps": float(np.mean(steps)) if steps else None,
        "wall_s": float(wall_s) if wall_s is not None else episode_wall,
        "episode_wall_s": episode_wall,
        "outcomes": "".join(outcome_char(r) for r in results),
        **failure_breakdown(results),
    }


def _fmt(value, spec: str = ".3f", none: str = "n/a") -> str:
    return none if value is None else format(value, spec)


def format_summary(summary: dict[str, Any], width: int = 50) -> str:
    """A readable table of `summarize`'s dict, or of `evaluate`'s (which also has the run's header
    fields and the per-episode list)."""
    lines = []
    header = [(k, summary[k]) for k in ("task", "preset", "policy", "backbone", "run_dir") if summary.get(k) is not None]
    rows = header + [
        ("episodes", summary["num_episodes"]),
        ("success rate", f"{_fmt(summary['success_rate'])}  ({summary['successes']}/{summary['num_episodes']}, "
                         f"95% CI [{summary['ci95'][0]:.3f}, {summary['ci95'][1]:.3f}])"),
        ("decision accuracy", f"{_fmt(summary['decision_accuracy'])}  ({summary['decisions']} episodes decided)"),
        ("latency / query", f"mean {_fmt(summary['mean_latency_ms'], '.1f')} ms, "
                            f"p95 {_fmt(summary['p95_latency_ms'], '.1f')} ms  ({summary['queries']} queries)"),
        ("failures", f"memory {_fmt(summary.get('memory_failure_rate'), '.2f')}, "
                     f"manipulation {_fmt(summary.get('manipulation_failure_rate'), '.2f')}  (shares of all episodes)"),
        ("mean episode steps", _fmt(summary["mean_episode_steps"], ".1f")),
        ("wall time", f"{summary['wall_s']:.1f} s"),
    ]
    key_w = max(len(k) for k, _ in rows)
    lines += [f"{k:<{key_w}}  {v}" for k, v in rows]
    for detail, count in summary.get("failure_details", {}).items():
        lines.append(f"  {count:>4} x {detail}")
    outcomes = summary.get("outcomes", "")
    if outcomes:
        episodes = summary.get("episodes")
        seeds = [int(r["seed"]) for r in episodes] if isinstance(episodes, list) and episodes else None
        legend = ", ".join(f"{c} {d}" for c, d in OUTCOME_LEGEND.items())
        lines.append(f"outcomes ({legend}):")
        for i in range(0, len(outcomes), width):
            label = f"seed {seeds[i]}" if seeds else f"#{i}"
            lines.append(f"  {label:>14}  {outcomes[i:i + width]}")
        if seeds:
            failed = [s for s, c in zip(seeds, outcomes) if c != "S"]
            if failed:
                shown = ", ".join(map(str, failed[:20])) + (f" (+{len(failed) - 20} more)" if len(failed) > 20 else "")
                lines.append(f"failed seeds: {shown}")
    return "\n".join(lines)
