"""A trained run as a policy for your own control loop: ``HaloPolicy.from_pretrained(RUN).select_action(obs)``.

>>> from halo_policy.deploy import DeployConfig, HaloPolicy
>>> policy = HaloPolicy.from_pretrained("runs/my_robot", DeployConfig(cameras={"top": "front", "wrist": "hand"},
...                                                                   proprio_key="state"))
>>> policy.reset()                                   # at every episode start: clears the memory
>>> while True:                                      # at policy.fps (the data's rate)
...     action = policy.select_action({"front": rgb0, "hand": rgb1, "state": q})   # (A,) float32
...     robot.apply(action)

Memory and the action queue live inside: every ``stride`` calls (8) one query encodes the cameras with
the run's frozen backbone, writes the previous observation and the ``stride`` actions returned since
into the memory, and predicts a chunk; the calls in between pop the queued actions (microseconds).
``DeployConfig.replan`` and ``ensemble`` are ``halo eval``'s ``--replan`` and ``--ensemble``: queries
between the strides (reading the memory, not writing it) and blended overlapping chunks.
Every action ``select_action`` returns is assumed executed. The query itself is
:class:`halo_policy.eval.runner.ClosedLoopAgent`'s, the same code as ``halo eval``; only the mapping
from your observation dict to the policy's inputs (camera keys, proprio key, image layout and size,
checked dimensions) is added here. See docs/deploy.md.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np



@dataclass
class DeployConfig:
    """How your observations map to the run's inputs. Only this changes between robots and envs."""

    # the run's camera (as its training data named it) -> your observation key; None: the same names
    cameras: dict[str, str] | None = None
    proprio_key: str = "proprio"
    proprio_dim: int | None = None  # checked against the run when given
    action_dim: int | None = None  # checked against the run when given
    image_size: int | None = None  # your cameras' square size when known (checked); any size is resized anyway
    instruction: str | None = None  # default: the instruction of the run's training data
    weights: str = "last"  # or "best" (best validation l1)
    device: str = "cpu"
    threads: int | None = None  # torch threads for inference; None leaves torch's setting
    replan: int | None = None  # calls between queries, a divisor of the stride (`halo eval --replan`); None: the stride
    ensemble: float | None = None  # chunk ensembling decay (`halo eval --ensemble`); None: the newest chunk alone

    def __post_init__(self):
        for name in ("proprio_dim", "action_dim", "image_size", "threads", "replan"):
            v = getattr(self, name)
            if v is not None and v < 1:
                raise ValueError(f"DeployConfig.{name} must be >= 1, got {v}")
        if self.weights not in ("best", "last"):
            raise ValueError(f"DeployConfig.weights must be 'best' or 'last', got {self.weights!r}")


def camera_keys(cameras: list[str], mapping: dict[str, str] | None) -> dict[str, str]:
    """The run's cameras -> observation keys: `mapping` (DeployConfig.cameras) checked against the
    cameras the run was trained on, or each camera's own name."""
    if mapping is None:
        return {c: c for c in cameras}
    missing = [c for c in cameras if c not in mapping]
    if missing:
        raise ValueError(f"DeployConfig.cameras must map the run's cameras {cameras} to observation keys; "
                         f"missing {missing} (one camera? map both to it)")
    extra = sorted(set(mapping) - set(cameras))
    if extra:
        raise ValueError(f"DeployConfig.cameras: the run has no camera(s) {extra}; it was trained on {cameras}")
    return dict(mapping)


def to_hwc_uint8(image: Any, where: str) -> np.ndarray:
    """(H, W, 3) uint8 from HWC or CHW, uint8 or float in [0, 1], numpy or torch."""
    if hasattr(image, "detach"):
        image = image.detach().cpu().numpy()
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[0] in (1, 3) and a.shape[-1] not in (1, 3):
        a = np.moveaxis(a, 0, -1)
    if a.ndim == 3 and a.shape[-1] == 1:
        a = np.repeat(a, 3, axis=-1)
    if a.ndim != 3 or a.shape[-1] != 3:
        raise ValueError(f"{where}: expected an RGB image (H, W, 3) or (3, H, W), got shape {a.shape}")
    if a.dtype != np.uint8:
        if a.dtype.kind != "f":
            a = np.clip(a, 0, 255).astype(np.uint8)
        else:
            a = np.round(np.clip(a, 0.0, 1.0) * 255).astype(np.uint8)
    return a


class HaloPolicy:
    """A trained HALO run behind ``reset()`` / ``select_action(obs)``, memory handled inside."""

    def __init__(self, agent, run_config: dict, config: DeployConfig, run_dir: Path) -> None:
        from halo_policy.data.importers.base import square_resize

        self._resize = square_resize
        self.agent, self.run_config, self.config, self.run_dir = agent, run_config, config, run_dir
        c = agent.policy.config
        self.stride, self.action_dim, self.proprio_dim = c.stride, c.action_dim, c.proprio_dim
        data = run_config.get("data") or {}
        self.cameras = camera_keys(agent.cameras, config.cameras)  # the run's camera -> your observation key
        self.image_size = int(data.get("image_size", 64))
        # the rate the data was recorded at (call select_action at it) and its instruction: saved in the
        # run; runs saved before they were read them from the training dataset, if it is still there
        self.fps = float(data["fps"]) if data.get("fps") else float(self._manifest().get("fps", 10.0))
        self.instruction = config.instruction or data.get("instruction") or self._data_instruction()
        for name, have in (("proprio_dim", self.proprio_dim), ("action_dim", self.action_dim)):
            want = getattr(config, name)
            if want is not None and want != have:
                raise ValueError(f"DeployConfig.{name} is {want} but the run {run_dir} was trained with {have}")
        if config.image_size is not None and config.image_size != self.image_size:
            self.note = (f"images of {config.image_size} px are resized to the run's {self.image_size} px "
                         "(centre crop + area resize, as at import)")
        else:
            self.note = ""
        self.latencies_ms: list[float] = []  # per query (encode + infer), for your own timing
        self.reset()

    # -- construction

    @classmethod
    def from_pretrained(cls, run: str | Path, config: DeployConfig | None = None, **overrides) -> HaloPolicy:
        """Load a run directory (``halo train --out RUN``): policy weights, its frozen backbone, the data's rate
        and instruction. ``overrides`` are DeployConfig fields (``cameras=...``, ``proprio_key=...``)."""
        import dataclasses

        import torch

        import warnings

        from halo_policy.eval.runner import (ClosedLoopAgent, backbone_fields, load_backbone, run_cameras,
                                             to_device, untrained_offsets_warning, weights_file)
        from halo_policy.train.checkpoint import load_policy

        config = dataclasses.replace(config or DeployConfig(), **overrides) if overrides else (config or DeployConfig())
        if config.threads is not None:
            torch.set_num_threads(config.threads)
        run = Path(run)
        policy, run_config = load_policy(run, weights_file(config.weights))
        data = run_config.get("data") or {}
        if "backbone" not in data:
            raise ValueError(f"{run}/config.json has no data.backbone: cannot rebuild the frozen image encoder")
        name, bb_weights = backbone_fields(data)
        backbone = load_backbone(name, bb_weights)
        to_device(policy, backbone, config.device)
        agent = ClosedLoopAgent(policy, backbone, config.ensemble, config.replan, run_cameras(data))
        agent.check(int(data.get("image_size", 64)))  # backbone fits the policy; warms both up
        warning = untrained_offsets_warning(agent.replan, agent.stride, data.get("frame_every"))
        if warning:
            warnings.warn(warning.replace("--replan", "DeployConfig.replan"), stacklevel=2)
        return cls(agent, run_config, config, run)

    def _manifest(self) -> dict:
        from halo_policy.data.store import DatasetError, DatasetStore

        d = (self.run_config.get("data") or {}).get("dir")
        try:
            return DatasetStore(d).read_manifest() if d and Path(d).is_dir() else {}
        except DatasetError:
            return {}

    def _data_instruction(self) -> str | None:
        from halo_policy.data.store import DatasetError, DatasetStore

        d = (self.run_config.get("data") or {}).get("dir")
        if not d or not Path(d).is_dir():
            return None
        try:
            paths = DatasetStore(d).episode_paths()
            if paths:
                from halo_policy.data.store import open_episode

                with open_episode(paths[0]) as ep:
                    return ep.instruction
        except DatasetError:
            return None
        return None

    # -- the control-loop interface

    def reset(self) -> None:
        """Start an episode: clears the memory and the action queue."""
        self.agent.policy.reset()
        self._queue: deque[np.ndarray] = deque()
        self._recent: deque[np.ndarray] = deque(maxlen=self.stride)  # the last stride's returned actions
        self._planned = 0  # actions returned by queries so far, all assumed executed
        self.steps = 0

    def _inputs(self, obs: dict) -> dict:
        mapped = {}
        for cam, key in self.cameras.items():
            if key not in obs:
                raise KeyError(f"observation has no {key!r} (the policy's {cam} camera; DeployConfig.cameras maps it); "
                               f"keys: {sorted(obs)}")
            img = to_hwc_uint8(obs[key], f"observation {key!r}")
            mapped[cam] = self._resize(img[None], self.image_size, f"observation {key!r}")[0] \
                if img.shape[:2] != (self.image_size, self.image_size) else img
        if self.config.proprio_key not in obs:
            raise KeyError(f"observation has no {self.config.proprio_key!r} (DeployConfig.proprio_key); keys: "
                           f"{sorted(obs)}")
        p = obs[self.config.proprio_key]
        p = np.asarray(p.detach().cpu().numpy() if hasattr(p, "detach") else p, np.float32).reshape(-1)
        if p.shape != (self.proprio_dim,):
            raise ValueError(f"observation {self.config.proprio_key!r} has {p.size} values, the run was trained on "
                             f"{self.proprio_dim}")
        mapped["proprio"] = p
        return mapped

    def predict_action_chunk(self, obs: dict, instruction: str | None = None) -> np.ndarray:
        """One query now: the next ``replan`` actions (replan, A; replan is the stride unless
        DeployConfig.replan says otherwise), assumed all executed before the next query."""
        text = instruction or self.instruction
        if not text:
            raise ValueError("no instruction: the run's dataset is not at hand; pass DeployConfig(instruction=...) "
                             "or select_action(obs, instruction=...)")
        t0 = time.perf_counter()
        offset = self._planned % self.stride  # 0: a memory stride, whose query writes the memory
        since = np.stack(self._recent) if self._planned and offset == 0 else None
        chunk, _, _ = self.agent.query(self._inputs(obs), text, since, offset)
        self.latencies_ms.append(1e3 * (time.perf_counter() - t0))
        self._recent.extend(chunk)
        self._planned += len(chunk)
        return chunk

    def select_action(self, obs: dict, instruction: str | None = None) -> np.ndarray:
        """The action (A,) to execute now; queries the policy every ``stride`` (or ``replan``) calls."""
        if not self._queue:
            self._queue.extend(self.predict_action_chunk(obs, instruction))
        self.steps += 1
        return self._queue.popleft()

    def __repr__(self) -> str:
        c = self.agent.policy.config
        return (f"HaloPolicy(run={str(self.run_dir)!r}, policy={c.policy!r}, cameras={self.cameras}, "
                f"proprio_dim={self.proprio_dim}, action_dim={self.action_dim}, image_size={self.image_size}, "
                f"stride={self.stride}, replan={self.agent.replan}, fps={self.fps:g})")
