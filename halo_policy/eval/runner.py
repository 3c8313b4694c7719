"""Closed-loop evaluation of a trained run in its MuJoCo task, on seeds disjoint from training.

The policy is queried at the memory stride (``policy.config.stride``): the env renders every
``stride`` steps, both cameras are encoded by the run's frozen backbone, one
``predict_action_chunk`` returns a chunk, and its first ``stride`` actions are executed (receding
horizon); those executed actions are passed as ``ACTIONS_SINCE`` at the next query. With
``replan`` below the stride, the policy is also queried in between (rendering every ``replan``
steps) and executes ``replan`` actions a query; only the stride's queries write the memory.

Episode ``i`` uses seed ``seed + i`` (default ``seed = 1_000_000``); seeds inside the run's
``config["data"]["train_seeds"]`` are refused. Each episode is deterministic given its seed:
torch runs with one thread everywhere, in-process (``workers=1``) and in each spawned worker.

`evaluate` writes nothing but the optional videos; it returns a dict (the CLI writes JSON).
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch

from halo_policy import recipe
from halo_policy.envs.base import CAMERAS
from halo_policy.eval.metrics import summarize
from halo_policy.models import batch_keys as K
from halo_policy.workers import process_pool

DEFAULT_SEED = 1_000_000


@dataclass(frozen=True)
class EvalSpec:
    """What a worker needs to rebuild the policy, the backbone and the env (picklable)."""

    run_dir: str
    task: str
    preset: str
    image_size: int
    backbone: str
    backbone_weights: str | None
    max_steps: int | None = None
    video_dir: str | None = None
    weights: str = "last"  # the run's last weights, or "best" (best validation l1)
    ensemble: float | None = None  # chunk ensembling decay (ClosedLoopAgent); None executes the newest chunk
    stress: str = ""  # drift stressors, "name=value,..." (envs/stressors.py); "" for none
    replan: int | None = None  # control steps between queries (ClosedLoopAgent); None: the memory stride
    device: str = "cpu"  # where the policy and the backbone run: cpu, cuda or cuda:N (train.loop.resolve_device)


# --- loading -------------------------------------------------------------------------------------
def load_backbone(name: str, weights: str | None):
    """The run's frozen image backbone (`halo_policy.models.vision.build_backbone`)."""
    from halo_policy.models.vision import build_backbone

    return build_backbone(name, weights)


def make_eval_env(spec: EvalSpec, every: int):
    """The task's env for `spec`, rendering every `every` steps (the agent's query interval)."""
    from halo_policy.envs.registry import make_env

    from halo_policy.envs.stressors import StressedEnv, Stressors

    overrides = {} if spec.max_steps is None else {"max_steps": spec.max_steps}
    env = make_env(spec.task, spec.preset, image_size=spec.image_size, render_every=every, **overrides)
    stressors = Stressors.parse(spec.stress)
    return StressedEnv(env, stressors) if stressors.active else env


def _data_config(config: dict, run_dir) -> dict:
    data = config.get("data")
    if not isinstance(data, dict):
        raise ValueError(f"{run_dir}/config.json has no 'data' section: cannot tell the task and backbone")
    missing = [k for k in ("task", "preset", "image_size", "backbone") if k not in data]
    if missing:
        raise ValueError(f"{run_dir}/config.json: data section lacks {missing}")
    return data


def untrained_offsets_warning(replan: int, stride: int, frame_every: int | None) -> str | None:
    """A warning when queries between memory strides fall on step offsets that the training data
    had no frames at (a policy trained on frames every `stride` steps, asked every `replan`);
    None when they are covered or the run does not record its data's `frame_every`."""
    if frame_every is None or replan >= stride or replan % int(frame_every) == 0:
        return None
    return (f"--replan {replan} queries the policy {replan} steps after a memory entry, but it was trained on "
            f"frames every {frame_every} steps, so those queries are out of its training distribution; "
            f"collect with --frame-every {math.gcd(replan, stride)} and retrain, or use --replan {stride}")


def load_run(run_dir, task: str | None = None, weights: str = "last"):
    """(policy, config, data section, task) of a run; a `task` other than the run's is refused."""
    from halo_policy.train.checkpoint import load_policy

    policy, config = load_policy(run_dir, weights_file(weights))
    data = _data_config(config, run_dir)
    if task is not None and task != data["task"]:
        raise ValueError(f"run {run_dir} was trained on {data['task']!r}, not {task!r}; use {data['task']!r}")
    return policy, config, data, data["task"]


def run_cameras(data: dict) -> list[str]:
    """The cameras a run was trained on, in the policy's order, from its config["data"] (runs saved
    before they were recorded were trained on the simulator's two)."""
    return list(data.get("cameras") or CAMERAS)


def to_device(policy, backbone, device) -> None:
    """Move the policy and its frozen backbone to `device` (left where they are on the CPU)."""
    if str(device) != "cpu":
        policy.to(device)
        backbone.to(device)


def backbone_fields(data: dict) -> tuple[str, str | None]:
    """(backbone name, weights file or None) from a run's config["data"] (older runs saved the name alone)."""
    bb = data["backbone"]
    if isinstance(bb, str):
        return bb, None
    return bb["name"], bb.get("weights")


class ClosedLoopAgent:
    """A policy and its frozen backbone, driven one query at a time.

    `ensemble`: temporal ensembling of the overlapping chunks (ACT's, at the query stride): the
    actions for the next stride are a weighted mean of what every earlier chunk still covering them
    predicted, weight exp(-ensemble * age in queries); None executes the newest chunk alone.

    `replan`: control steps between queries, a divisor of the memory stride (default: the stride).
    Below the stride, the queries between two memory entries replan on the memory as it stands
    (`HaloPolicy.predict_action_chunk`'s offset): closed-loop corrections more often, for the cost of
    more renders and queries. Policies trained on every-step frames (`halo collect --frame-every 1`)
    have seen such queries; others see them only at the stride."""

    def __init__(self, policy, backbone, ensemble: float | None = None, replan: int | None = None,
                 cameras=CAMERAS):
        if ensemble is not None and ensemble < 0:
            raise ValueError(f"ensemble decay must be >= 0, got {ensemble}")
        self.policy = policy
        self.backbone = backbone
        self.ensemble = ensemble
        self._chunks: list[tuple[int, np.ndarray]] = []  # (age in queries, chunk) still covering steps
        c = policy.config
        self.stride = c.stride
        self.replan = c.stride if replan is None else int(replan)
        if not 1 <= self.replan <= c.stride or c.stride % self.replan:
            divisors = [d for d in range(1, c.stride + 1) if c.stride % d == 0]
            raise ValueError(f"replan must divide the memory stride {c.stride}: one of {divisors}, got {replan}")
        if c.horizon < c.stride:
            raise ValueError(f"policy horizon ({c.horizon}) is shorter than its stride ({c.stride})")
        self.cameras = list(cameras)  # the observation keys of the policy's cameras, in its order
        if c.num_cameras != len(self.cameras):
            raise ValueError(f"policy expects {c.num_cameras} cameras, got {len(self.cameras)}: {self.cameras}")
        self.device = next(policy.parameters()).device
        self._text: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}

    def text(self, instruction: str) -> tuple[torch.Tensor, torch.Tensor]:
        if instruction not in self._text:
            from halo_policy.models.text import encode_text

            ids = encode_text(instruction, self.policy.config.max_text_tokens) or [0]
            t = torch.tensor([ids], dtype=torch.long, device=self.device)
            self._text[instruction] = (t, torch.ones_like(t, dtype=torch.bool))
        return self._text[instruction]

    def check(self, image_size: int) -> None:
        """Encode and infer once on blank input: checks the backbone fits the policy, and warms up
        both (the first call of a torch module is slower and would skew the latencies)."""
        c = self.policy.config
        blank = np.zeros((len(self.cameras), image_size, image_size, 3), np.uint8)
        feats = self.backbone.encode(blank)
        if tuple(feats.shape[1:]) != (c.n_tokens, c.feature_dim):
            raise ValueError(f"backbone gives tokens of shape {tuple(feats.shape[1:])} at {image_size} px, the policy "
                             f"was trained on (n_tokens, feature_dim) = ({c.n_tokens}, {c.feature_dim})")
        self.policy.reset()
        warm = {cam: blank[i] for i, cam in enumerate(self.cameras)} | {"proprio": np.zeros(c.proprio_dim, np.float32)}
        if self.uses_oracle:
            warm["oracle"] = np.zeros(c.oracle_dim, np.float32)
        if self.uses_keyframes:
            warm["keyframe"] = True
        if self.uses_memory_input:
            warm["memory_input"] = np.zeros((len(self.cameras), c.memory_input_dim), np.float32)
        self.query(warm, "warm up", None)
        self.policy.reset()

    @property
    def uses_oracle(self) -> bool:
        return self.policy.config.oracle_dim > 0

    @property
    def uses_memory_input(self) -> bool:
        return self.policy.config.memory_input != "images"

    @property
    def uses_keyframes(self) -> bool:
        return self.policy.config.keyframes_only

    def query(self, obs: dict, instruction: str, actions_since: np.ndarray | None, offset: int = 0
              ) -> tuple[np.ndarray, float, float]:
        """(the next `replan` actions clipped to [-1, 1], encode ms, infer ms). `offset`: steps since
        the last stride query (0 at a stride query, which writes the memory)."""
        t0 = time.perf_counter()
        images = np.stack([obs[cam] for cam in self.cameras])
        feats = self.backbone.encode(images).to(self.device, torch.float32)[None]  # (1, C, n, f)
        t1 = time.perf_counter()
        text, mask = self.text(instruction)
        batch = {
            K.FEATURES: feats,
            K.PROPRIO: torch.as_tensor(obs["proprio"], dtype=torch.float32, device=self.device)[None],
            K.TEXT: text,
            K.TEXT_MASK: mask,
            K.ACTIONS_SINCE: None if actions_since is None else
            torch.as_tensor(actions_since, dtype=torch.float32, device=self.device)[None],
        }
        if "oracle" in obs:
            batch[K.ORACLE] = torch.as_tensor(obs["oracle"], dtype=torch.float32, device=self.device)[None]
        if "keyframe" in obs:
            batch[K.KEYFRAME] = torch.tensor([bool(obs["keyframe"])], device=self.device)
        if "memory_input" in obs:
            batch[K.MEMORY_INPUT_NOW] = torch.as_tensor(obs["memory_input"], dtype=torch.float32, device=self.device)[None]
        chunk = self.policy.predict_action_chunk(batch, offset=offset)[0].detach().cpu().numpy().astype(np.float64)
        first = actions_since is None and offset == 0
        actions = np.clip(self._blend(chunk, first=first), -1.0, 1.0).astype(np.float32)
        t2 = time.perf_counter()
        return actions, 1e3 * (t1 - t0), 1e3 * (t2 - t1)


    def _blend(self, chunk: np.ndarray, first: bool) -> np.ndarray:
        s = self.replan
        if self.ensemble is None:
            return chunk[:s]
        if first:
            self._chunks = []
        self._chunks = [(age + 1, c) for age, c in self._chunks if (age + 2) * s <= len(c)] + [(0, chunk)]
        weights = np.array([np.exp(-self.ensemble * age) for age, _ in self._chunks])
        parts = np.stack([c[age * s:(age + 1) * s] for age, c in self._chunks])
        out = np.tensordot(weights / weights.sum(), parts, axes=1)
        dims = list(self.policy.config.binary_actions)  # a weighted vote, still open or closed
        out[:, dims] = np.where(out[:, dims] >= 0, 1.0, -1.0)
        return out


class GripperCloses:
    """Every time the executed gripper command (the action's last dim) turns from open to closed:
    the step, the hand's position and each annotated object's offset from it (metres), and which
    objects rose by LIFT metres within the WINDOW steps after (what the close picked up).
    `halo grasps` reads them (analysis/grasps.py)."""

    WINDOW, LIFT = 15, 0.03

    def __init__(self):
        self.records: list[dict[str, Any]] = []
        self._open = True
        self._pending: list[tuple[dict, np.ndarray]] = []  # (record, object positions at the close)

    def observe(self, env, step: int, action) -> None:
        """Before `action` is executed at `step`."""
        self._settle(env, step)
        closing = float(action[-1]) > 0
        if closing and self._open:
            hand, objects = env.hand_pos(), env.object_positions()
            record = {"step": int(step), "hand": np.round(hand, 4).tolist(),
                      "offsets": {n: np.round(p - hand, 4).tolist() for n, p in zip(env.object_names, objects)},
                      "lifted": None}
            self.records.append(record)
            self._pending.append((record, objects.copy()))
        self._open = not closing

    def finish(self, env) -> None:
        self._settle(env, None)

    def _settle(self, env, step: int | None) -> None:
        keep = []
        for record, before in self._pending:
            if step is None or step >= record["step"] + self.WINDOW:
                rose = env.object_positions()[:, 2] - before[:, 2] > self.LIFT
                record["lifted"] = [n for n, r in zip(env.object_names, rose) if r]
            else:
                keep.append((record, before))
        self._pending = keep


def run_episode(agent: ClosedLoopAgent, env, seed: int, record_frames: bool = False,
                keep_actions: bool = False) -> dict[str, Any]:
    """One closed-loop episode. The result has seed, success, decision_correct, failed, failure, steps,
    queries, wall_s, latencies_ms (encode + infer per query), encode_ms, infer_ms, action_digest
    (sha256 of the executed actions), closes (`GripperCloses.records`); plus `actions` (T, A) with keep_actions and `frames`
    {camera: (F, H, W, 3)} at the queries with record_frames."""
    stride, replan = agent.stride, agent.replan
    t_start = time.perf_counter()
    agent.policy.reset()
    obs, info = env.reset(seed=int(seed))
    instruction = info["instruction"]
    executed: list[np.ndarray] = []
    frames: dict[str, list[np.ndarray]] = {cam: [] for cam in CAMERAS}
    encode_ms, infer_ms = [], []
    step, done = 0, False
    closes = GripperCloses()
    keyframe = None
    if agent.uses_memory_input:
        from halo_policy.baselines.memory_inputs import memory_vectors
    if agent.uses_keyframes:
        from halo_policy.envs.keyframes import KeyframeTracker

        keyframe = KeyframeTracker()
    while not done:
        if record_frames:
            for cam in CAMERAS:
                frames[cam].append(obs[cam])
        offset = step % stride  # 0: a memory stride, whose query writes the memory
        if agent.uses_oracle:  # the privileged hidden variable, as the stored episodes give it in training
            obs = obs | {"oracle": env.task.oracle_features(step)}
        if offset == 0 and (keyframe is not None or agent.uses_memory_input):  # annotation inputs, as stored
            boxes, pixels, _ = env.frame_annotations()
            if keyframe is not None:
                obs = obs | {"keyframe": keyframe(pixels, step, [e.step for e in env.task.events])}
            if agent.uses_memory_input:
                obs = obs | {"memory_input": memory_vectors(agent.policy.config.memory_input, env.task.name,
                                                            env.object_names, boxes[None], pixels[None],
                                                            env.image_size)[0]}
        since = np.stack(executed[-stride:]) if step and offset == 0 else None  # the stride's actions
        chunk, enc, inf = agent.query(obs, instruction, since, offset)
        encode_ms.append(enc)
        infer_ms.append(inf)
        for action in chunk:
            closes.observe(env, step, action)
            obs, _, terminated, truncated, info = env.step(action)
            executed.append(action)
            step += 1
            if terminated or truncated:
                done = True
                break
    closes.finish(env)
    actions = np.stack(executed).astype(np.float32)
    result = {
        "seed": int(seed),
        "success": bool(info["success"]),
        "decision_correct": info["decision_correct"] if info["decision_correct"] is None else bool(info["decision_correct"]),
        "failed": bool(info["failed"]),
        "failure": info["failure"],  # None for a success; else kind and detail (docs/failures.md)
        "steps": step,
        "queries": len(encode_ms),
        "wall_s": time.perf_counter() - t_start,
        "latencies_ms": [round(e + i, 4) for e, i in zip(encode_ms, infer_ms)],
        "encode_ms": float(np.mean(encode_ms)),
        "infer_ms": float(np.mean(infer_ms)),
        "action_digest": hashlib.sha256(actions.tobytes()).hexdigest()[:16],
        "closes": closes.records,
    }
    assert result["queries"] == math.ceil(step / replan)
    if keep_actions:
        result["actions"] = actions
    if record_frames:
        result["frames"] = {cam: np.stack(f) for cam, f in frames.items()}
    return result


def write_video(frames: dict[str, np.ndarray], path: Path, every: int) -> Path:
    """MP4 of the frames seen at the queries, `every` steps apart (cameras side by side), played in
    real time."""
    from halo_policy.data.video import write_episode_video

    source = SimpleNamespace(num_frames=len(frames[CAMERAS[0]]), cameras=list(CAMERAS), frames=frames)
    return write_episode_video(source, path, fps=10 / every)


# --- one evaluation context per process ----------------------------------------------------------
class EvalContext:
    """One evaluation's agent (policy and backbone, checked and warmed up) and env, in one process."""

    def __init__(self, spec: EvalSpec, policy=None, backbone=None):
        from halo_policy.train.checkpoint import load_policy

        if policy is None:
            policy, _ = load_policy(spec.run_dir, weights_file(spec.weights))
        if backbone is None:
            backbone = load_backbone(spec.backbone, spec.backbone_weights)
        to_device(policy, backbone, spec.device)
        self.spec = spec
        self.agent = ClosedLoopAgent(policy, backbone, spec.ensemble, spec.replan)
        self.agent.check(spec.image_size)
        self.env = make_eval_env(spec, self.agent.replan)
        self.env.reset(seed=0)  # creates the rendering context now, not inside the first episode's wall time

    def episode(self, seed: int) -> dict[str, Any]:
        video = self.spec.video_dir is not None
        result = run_episode(self.agent, self.env, seed, record_frames=video)
        if video:
            frames = result.pop("frames")
            result["video"] = str(write_video(frames, Path(self.spec.video_dir) / f"seed_{seed}.mp4",
                                              self.agent.replan))
        return result

    def close(self) -> None:
        self.env.close()


_WORKER: EvalContext | None = None


def _init_worker(spec: EvalSpec) -> None:
    # one torch thread per worker: with two, each worker ran 4x slower on these machines
    torch.set_num_threads(1)
    global _WORKER
    _WORKER = EvalContext(spec)


def _worker_call(fn, job):
    assert _WORKER is not None, "worker not initialised"
    return fn(_WORKER, job)


def _episode(ctx: EvalContext, seed: int) -> dict[str, Any]:
    return ctx.episode(seed)


def run_jobs(spec: EvalSpec, fn, jobs: list, workers: int, policy, backbone, bar) -> list:
    """`fn(context, job)` for every job, in order: in this process (one torch thread) on `policy` and
    `backbone`, or in `workers` spawned processes that each build their own context from `spec`.
    `fn` must be a module-level function (it is pickled by name). Updates `bar` per finished job."""
    results: dict[int, Any] = {}
    if workers == 1:
        threads = torch.get_num_threads()
        torch.set_num_threads(1)
        ctx = None
        try:
            ctx = EvalContext(spec, policy, backbone)
            for i, job in enumerate(jobs):
                results[i] = fn(ctx, job)
                bar.update()
        finally:
            if ctx is not None:
                ctx.close()
            torch.set_num_threads(threads)
        return [results[i] for i in range(len(jobs))]
    # spawn: each worker makes its own rendering context; forking one is not safe
    pool = process_pool(workers, initializer=_init_worker, initargs=(spec,))
    try:
        futures = {pool.submit(_worker_call, fn, job): i for i, job in enumerate(jobs)}
        for fut in cf.as_completed(futures):
            results[futures[fut]] = fut.result()
            bar.update()
    except cf.BrokenExecutor as e:  # a worker crashed or its initializer raised
        raise RuntimeError(f"an evaluation worker died ({e}); rerun with workers=1 to see its error "
                           f"in this process") from e
    finally:  # on an error (or Ctrl-C) do not run the remaining jobs first
        pool.shutdown(wait=True, cancel_futures=True)
    return [results[i] for i in range(len(jobs))]


# --- driver --------------------------------------------------------------------------------------
def weights_file(which: str) -> str:
    from halo_policy.train import checkpoint as ckpt

    files = {"best": ckpt.BEST, "last": ckpt.LAST}
    if which not in files:
        raise ValueError(f"weights must be 'best' or 'last', got {which!r}")
    return files[which]


def evaluate(run_dir, task: str | None = None, episodes: int = 50, workers: int = 1, seed: int | None = None,
             video_dir=None, progress: bool = True, max_steps: int | None = None, weights: str = "last",
             ensemble: float | None = None, stress: str = "", replan: int | None = None,
             device: str = "cpu") -> dict[str, Any]:
    """Evaluate the run's weights (`weights`: "last", the default, or "best" validation l1; in our
    runs the validation l1 stopped improving long before the closed loop did) in closed loop on
    `episodes` seeds `seed + i`; `ensemble` blends overlapping chunks and `replan` queries between
    memory strides (`ClosedLoopAgent`); `stress`
    applies drift stressors ("action_noise=0.1,push_prob=0.01", `halo_policy.envs.stressors`).
    `device` ("auto", "cpu", "cuda", "cuda:N") places the policy and the backbone; on a GPU the
    episodes run in this process (one GPU context), whatever `workers` says.

    Returns the run's header (task, preset, policy, backbone, "seeds": the half-open range
    [first, last + 1) like config["data"]["train_seeds"], ...), the `summarize` fields
    (`halo_policy.eval.metrics`) and "episodes": the per-episode results (`run_episode`) in seed
    order. Raises ValueError for a task other than the run's and for seeds inside its training
    seeds."""
    from tqdm import tqdm

    from halo_policy.envs.registry import get_spec

    for name, value in (("episodes", episodes), ("workers", workers)):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    from halo_policy.envs.stressors import Stressors

    stressors = Stressors.parse(stress)  # a bad stressor fails here, not in a worker
    base = DEFAULT_SEED if seed is None else int(seed)
    if base < 0:
        raise ValueError(f"seed must be >= 0, got {base}")

    from halo_policy.train.loop import resolve_device

    where = resolve_device(device)
    policy, config, data, run_task = load_run(run_dir, task, weights)
    get_spec(run_task)
    if run_cameras(data) != list(CAMERAS):
        raise ValueError(f"run {run_dir} was trained on cameras {run_cameras(data)}; the simulator renders "
                         f"{list(CAMERAS)}")
    seeds = [base + i for i in range(episodes)]
    train = data.get("train_seeds")
    if train is not None:
        lo, hi = int(train[0]), int(train[1])
        clash = [s for s in seeds if lo <= s < hi]
        if clash:
            raise ValueError(f"evaluation seed {clash[0]} (of {len(clash)}) lies inside the training seeds "
                             f"[{lo}, {hi}); pass --seed {hi} or larger (or one with seed + episodes <= {lo})")
    name, backbone_weights = backbone_fields(data)
    policy_cfg, stride = policy.config.to_dict(), policy.config.stride
    if replan is None:  # the recipe's, where the training frames cover its offsets
        replan = recipe.default_replan(stride, data.get("frame_every"))
    spec = EvalSpec(run_dir=str(run_dir), task=run_task, preset=data["preset"], image_size=int(data["image_size"]),
                    backbone=name, backbone_weights=backbone_weights, max_steps=max_steps,
                    video_dir=None if video_dir is None else str(video_dir), weights=weights, ensemble=ensemble,
                    stress=stress, replan=replan, device=str(where))
    if video_dir is not None:
        Path(video_dir).mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    # loaded here for both paths: a backbone that is missing or does not fit the policy fails
    # with its own message rather than as a broken worker pool
    backbone = load_backbone(name, backbone_weights)
    to_device(policy, backbone, where)
    if where.type != "cpu":  # one GPU context: the episodes run in this process
        workers = 1
    agent = ClosedLoopAgent(policy, backbone, ensemble, replan)
    agent.check(spec.image_size)
    warning = untrained_offsets_warning(agent.replan, stride, data.get("frame_every"))
    if warning:
        warnings.warn(warning, stacklevel=2)
    backbone_id = backbone.identity() if callable(getattr(backbone, "identity", None)) else name
    workers = min(workers, episodes)
    bar = tqdm(total=episodes, desc=f"eval {run_task}", unit="ep", disable=not progress, leave=False)
    try:
        ordered = run_jobs(spec, _episode, seeds, workers, policy, backbone, bar)
    finally:
        bar.close()
    wall = time.perf_counter() - t0

    return {
        "run_dir": str(run_dir),
        "task": run_task,
        "preset": data["preset"],
        "policy": policy_cfg.get("policy"),
        "attention": policy_cfg.get("attention"),
        "weights": weights,
        "ensemble": ensemble,
        "replan": agent.replan,
        "stress": stressors.to_dict() if stressors.active else None,
        "backbone": backbone_id,
        "image_size": spec.image_size,
        "stride": stride,
        "max_steps": max_steps,
        "workers": workers,
        "device": str(where),
        "seeds": [seeds[0], seeds[-1] + 1],
        **summarize(ordered, wall_s=wall),
        "episodes": ordered,
    }
