"""Drift: how far a policy's closed-loop actions stray from the expert's (paper, Appendix: model drift).

The policy is rolled out from the same initial states as the expert demonstrations of its
dataset (privileged resets: episode i of a dataset was recorded from `env.reset(seed=its seed)`,
and a reset with that seed rebuilds the same scene, which is checked), every action dimension is
cut into `bins` fixed bins over [-1, 1], and the Jensen-Shannon divergence (base 2, so in [0, 1])
is taken between the normalised joint histograms of the policy's executed actions and the
expert's recorded ones, flattened over the bins^A cells: one number per task and policy. The
marginal JSD of each dimension is reported beside it.

The run's validation episodes come first (the policy never trained on them), then its training
episodes. The paper found 0.06 for top-k against 0.07 for full attention.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

KIND = "halo.drift"


# --- the statistic -------------------------------------------------------------------------------
def bin_edges(bins: int, low: float = -1.0, high: float = 1.0) -> np.ndarray:
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    return np.linspace(low, high, bins + 1)


def joint_histogram(actions: np.ndarray, bins: int, low: float = -1.0, high: float = 1.0) -> np.ndarray:
    """Counts over the bins^A cells of the joint action space, flattened (row-major over dims).
    Values outside [low, high] fall in the edge bins."""
    actions = np.asarray(actions, np.float64)
    if actions.ndim != 2:
        raise ValueError(f"actions must be (T, A), got shape {actions.shape}")
    idx = np.clip(np.floor((actions - low) / (high - low) * bins).astype(np.int64), 0, bins - 1)  # (T, A)
    flat = np.ravel_multi_index(tuple(idx.T), (bins,) * actions.shape[1])
    return np.bincount(flat, minlength=bins ** actions.shape[1]).astype(np.float64)


def marginal_histograms(actions: np.ndarray, bins: int, low: float = -1.0, high: float = 1.0) -> np.ndarray:
    """(A, bins) counts per action dimension."""
    actions = np.clip(np.asarray(actions, np.float64), low, high)
    return np.stack([np.histogram(actions[:, a], bins=bin_edges(bins, low, high))[0] for a in range(actions.shape[1])]
                    ).astype(np.float64)


def js_divergence(p: np.ndarray, q: np.ndarray) -> float:
    """Jensen-Shannon divergence (base 2, in [0, 1]) between two histograms (normalised here)."""
    p, q = np.asarray(p, np.float64).ravel(), np.asarray(q, np.float64).ravel()
    if p.shape != q.shape:
        raise ValueError(f"histograms differ in size: {p.shape} vs {q.shape}")
    if p.sum() <= 0 or q.sum() <= 0:
        raise ValueError("a histogram is empty: nothing to compare")
    p, q = p / p.sum(), q / q.sum()
    m = 0.5 * (p + q)

    def kl(a, b):
        nz = a > 0
        return float(np.sum(a[nz] * np.log2(a[nz] / b[nz])))

    return max(0.0, 0.5 * kl(p, m) + 0.5 * kl(q, m))


def bootstrap_interval(policy_eps: list[np.ndarray], expert_eps: list[np.ndarray], bins: int,
                       reps: int = 500, seed: int = 0) -> list[float] | None:
    """95% percentile interval of the joint JSD over initial states resampled with replacement
    (a state's rollout and demonstration stay together); None for fewer than 2 states."""
    n = len(policy_eps)
    if n < 2:
        return None
    hp = np.stack([joint_histogram(a, bins) for a in policy_eps])  # counts add over episodes
    he = np.stack([joint_histogram(a, bins) for a in expert_eps])
    rng = np.random.default_rng(seed)
    draws = [js_divergence(hp[i].sum(0), he[i].sum(0)) for i in (rng.integers(n, size=n) for _ in range(reps))]
    lo, hi = np.percentile(draws, [2.5, 97.5])
    return [float(lo), float(hi)]


# --- rollouts from the demonstrations' initial states ----------------------------------------------
def _same_initial_state(env, seed: int, proprio0: np.ndarray, positions0: np.ndarray) -> bool:
    obs, _ = env.reset(seed=int(seed))
    return bool(np.allclose(obs["proprio"], proprio0, atol=1e-5)
                and np.allclose(env.object_positions(), positions0, atol=1e-5))


def _rollout(ctx, job: dict) -> dict:
    from halo_policy.eval.runner import run_episode

    same = _same_initial_state(ctx.env, job["seed"], job["proprio0"], job["positions0"])
    res = run_episode(ctx.agent, ctx.env, job["seed"], keep_actions=True)
    return {"seed": job["seed"], "same_initial_state": same, "actions": res.pop("actions"),
            **{k: res[k] for k in ("success", "decision_correct", "failure", "steps")}}


def _demonstrations(store, config: dict, episodes: int, task: str) -> list[dict]:
    """The chosen demonstrations: validation episodes first, then training ones, then any others."""
    data = config["data"]
    val = [int(i) for i in data.get("val_episodes", [])]
    train = [int(i) for i in data.get("train_episodes", [])]
    existing = store.existing_indices()
    order = [i for i in val if i in existing] + [i for i in train if i in existing]
    order += [i for i in existing if i not in order]
    chosen = []
    for i in order[:episodes]:
        with store.open_episode(i) as ep:
            if ep.task != task:
                raise ValueError(f"{store.episode_path(i)} is an episode of {ep.task!r}, the run's task is {task!r}")
            chosen.append({"index": i, "seed": int(ep.seed), "split": "val" if i in val else
                           ("train" if i in train else "other"), "expert_actions": np.asarray(ep.read("actions")),
                           "proprio0": np.asarray(ep.read("proprio")[0]),
                           "positions0": np.asarray(ep.read("object_positions")[0])})
    if not chosen:
        raise ValueError(f"{store.directory} holds no demonstrations to start from")
    return chosen


def drift(run_dir, task: str | None = None, data=None, episodes: int = 10, bins: int = 5, weights: str = "last",
          workers: int = 1, max_steps: int | None = None, progress: bool = True) -> dict[str, Any]:
    """Roll the run's policy out from `episodes` of its dataset's initial states and compare its
    action histograms with the expert's. `data` defaults to the run's dataset directory."""
    from tqdm import tqdm

    from halo_policy.data.store import DatasetStore
    from halo_policy.eval.runner import EvalSpec, backbone_fields, load_backbone, load_run, run_jobs

    for name, value in (("episodes", episodes), ("workers", workers)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    t0 = time.perf_counter()
    policy, config, dcfg, task = load_run(run_dir, task, weights)
    data_dir = Path(data if data is not None else dcfg.get("dir", ""))
    if not (data_dir / "episodes").is_dir():
        raise ValueError(f"no demonstrations at {data_dir!s}: give the dataset with --data")
    demos = _demonstrations(DatasetStore(data_dir), config, episodes, task)
    name, bb_weights = backbone_fields(dcfg)
    spec = EvalSpec(run_dir=str(run_dir), task=task, preset=dcfg["preset"], image_size=int(dcfg["image_size"]),
                    backbone=name, backbone_weights=bb_weights, max_steps=max_steps, weights=weights)
    jobs = [{k: d[k] for k in ("seed", "proprio0", "positions0")} for d in demos]
    bar = tqdm(total=len(jobs), desc=f"drift {task}", unit="ep", disable=not progress, leave=False)
    try:
        results = run_jobs(spec, _rollout, jobs, min(workers, len(jobs)), policy, load_backbone(name, bb_weights), bar)
    finally:
        bar.close()

    policy_actions = np.concatenate([r["actions"] for r in results])
    expert_actions = np.concatenate([d["expert_actions"] for d in demos])
    A = policy_actions.shape[1]
    p_marg, e_marg = marginal_histograms(policy_actions, bins), marginal_histograms(expert_actions, bins)
    pc = policy.config
    # the statistic's floor at this sample size: the expert against itself, on two halves of the demos
    half = len(demos) // 2
    floor = None
    if half:
        a = np.concatenate([d["expert_actions"] for d in demos[:half]])
        b = np.concatenate([d["expert_actions"] for d in demos[half:]])
        floor = js_divergence(joint_histogram(a, bins), joint_histogram(b, bins))
    ci = bootstrap_interval([r["actions"] for r in results], [d["expert_actions"] for d in demos], bins)
    return {
        "kind": KIND,
        "run_dir": str(run_dir),
        "data": str(data_dir),
        "task": task,
        "policy": pc.policy,
        "attention": pc.attention,
        "k": pc.k,
        "weights": weights,
        "bins": bins,
        "bin_edges": bin_edges(bins).tolist(),
        "num_episodes": len(results),
        "js_divergence": js_divergence(joint_histogram(policy_actions, bins), joint_histogram(expert_actions, bins)),
        "js_ci95": ci,
        "js_per_dim": [js_divergence(p_marg[a], e_marg[a]) for a in range(A)],
        "expert_split_js": floor,
        "policy_success_rate": float(np.mean([r["success"] for r in results])),
        "all_same_initial_state": all(r["same_initial_state"] for r in results),
        "policy_actions": int(len(policy_actions)),
        "expert_actions": int(len(expert_actions)),
        "policy_histograms": p_marg.tolist(),
        "expert_histograms": e_marg.tolist(),
        "episodes": [{"index": d["index"], "seed": d["seed"], "split": d["split"],
                      "expert_steps": int(len(d["expert_actions"])), "policy_steps": r["steps"],
                      "success": r["success"], "decision_correct": r["decision_correct"],
                      "failure": r["failure"], "same_initial_state": r["same_initial_state"]}
                     for d, r in zip(demos, results)],
        "wall_s": time.perf_counter() - t0,
    }


def format_drift(result: dict[str, Any]) -> str:
    dims = ", ".join(f"{j:.3f}" for j in result["js_per_dim"])
    splits = {}
    for e in result["episodes"]:
        splits[e["split"]] = splits.get(e["split"], 0) + 1
    lines = [
        f"{result['task']}  {result['policy']} ({result['attention']}, k={result['k']})  run {result['run_dir']}",
        f"JS divergence (joint, {result['bins']} bins per dim, base 2)  {result['js_divergence']:.4f}"
        + ("" if result.get("js_ci95") is None else
           f"  (95% bootstrap over initial states [{result['js_ci95'][0]:.4f}, {result['js_ci95'][1]:.4f}])"),
        f"JS divergence per action dim                     {dims}",
        f"expert against expert (two halves of the demos)  "
        f"{'n/a' if result['expert_split_js'] is None else format(result['expert_split_js'], '.4f')}"
        "  (the floor at this sample size)",
        f"episodes {result['num_episodes']} ({', '.join(f'{n} {s}' for s, n in splits.items())}), "
        f"policy success {result['policy_success_rate']:.2f}, actions policy {result['policy_actions']} / "
        f"expert {result['expert_actions']}",
        f"same initial states as the demonstrations: {'yes' if result['all_same_initial_state'] else 'NO'}",
        f"wall time {result['wall_s']:.1f} s",
    ]
    return "\n".join(lines)


def plot_drift(result: dict[str, Any], path: Path) -> Path:
    """Marginal action histograms per dimension, policy against expert."""
    from halo_policy.plotting import pyplot, save_figure

    plt = pyplot()

    edges = np.asarray(result["bin_edges"])
    centres, width = 0.5 * (edges[1:] + edges[:-1]), edges[1] - edges[0]
    pol, exp = np.asarray(result["policy_histograms"]), np.asarray(result["expert_histograms"])
    A = pol.shape[0]
    names = ["dx", "dy", "dz", "grip"] if A == 4 else [f"a{i}" for i in range(A)]
    fig, axes = plt.subplots(1, A, figsize=(2.6 * A, 2.6), squeeze=False)
    for a, ax in enumerate(axes[0]):
        ax.bar(centres - width * 0.2, exp[a] / exp[a].sum(), width * 0.4, label="expert")
        ax.bar(centres + width * 0.2, pol[a] / pol[a].sum(), width * 0.4, label=result["policy"])
        ax.set_title(f"{names[a]}: JSD {result['js_per_dim'][a]:.3f}", fontsize=9)
        ax.set_xlim(edges[0], edges[-1])
    axes[0][0].set_ylabel("share of actions")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{result['task']} {result['policy']}: joint JSD {result['js_divergence']:.3f} "
                 f"({result['num_episodes']} episodes from the demonstrations' initial states)", fontsize=9)
    return save_figure(fig, path, dpi=110)
