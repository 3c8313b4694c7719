"""What every importer shares: the spec, the source interface, and the writer into our format.

An importer reads one source episode at a time as a :class:`SourceEpisode` (full-rate frames per
camera, the state vector, the actions, the instruction) and :func:`run_import` turns it into an
:class:`~halo_policy.data.episode.Episode` and writes it atomically. Real data has no privileged
annotations: imported episodes hold zero annotated objects, no events, ``gripper`` NaN (not
recorded), ``cue_visible`` False, and ``meta["annotations"] = False`` (also in ``dataset.json``), which
is how ``halo vqa`` knows it needs a perception plug-in.

Before anything is written, ``source.preflight()`` checks every episode's keys, shapes, lengths and
files (cheap: metadata and headers); a problem found later (a corrupt chunk, a video that stops early)
still stops the run with a message naming the episode and key, and what was written until then is
complete episodes only. Rerunning the same command resumes; a different source or mapping is refused.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from halo_policy.data.episode import Episode
from halo_policy.data.store import DatasetError, DatasetStore
from halo_policy.data.lock import HOLDER, holds

PRESET = "imported"  # the `preset` recorded for imported data
MEMORY_STRIDE = 8  # the policy's default stride: kept frames must include every multiple of it


class DataImportError(DatasetError):
    """A source dataset cannot be imported; the message names the file, episode and key."""


@dataclass
class ImportSpec:
    source_format: str  # "lerobot" or "robomimic"
    src: Path
    out: Path
    cameras: dict[str, str] | None = None  # our camera name -> source key; None: the importer's defaults
    state_keys: list[str] | None = None  # concatenated into `proprio`; None: defaults
    action_key: str | None = None
    instruction: str | None = None  # overrides the source's text
    task: str | None = None  # recorded task id; default "<format>:<source name>"
    fps: float | None = None  # robomimic: the control rate; lerobot: an integer divisor of the source rate
    image_size: int | None = None  # square side to centre-crop and resize to; None: keep (must be square)
    frame_every: int = 1  # keep frames every N steps (a divisor of the memory stride, 8)
    episodes: int | None = None  # only the first N source episodes
    progress: bool = True

    def __post_init__(self):
        self.src, self.out = Path(self.src), Path(self.out)
        if self.frame_every < 1 or MEMORY_STRIDE % self.frame_every:
            raise ValueError(f"--frame-every must divide the memory stride {MEMORY_STRIDE}, got {self.frame_every}")
        if self.image_size is not None and not 16 <= self.image_size <= 512:
            raise ValueError(f"--image-size must be in [16, 512], got {self.image_size}")
        if self.episodes is not None and self.episodes < 1:
            raise ValueError(f"--episodes must be >= 1, got {self.episodes}")
        if self.fps is not None and not self.fps > 0:
            raise ValueError(f"--fps must be positive, got {self.fps}")


@dataclass
class SourceEpisode:
    """One source episode at the source rate: T steps, one frame per step and camera."""

    name: str  # how messages refer to it, e.g. "demo_3" or "episode 3"
    instruction: str
    frames: dict[str, np.ndarray]  # our camera name -> (T, H, W, 3) uint8
    state: np.ndarray  # (T, P)
    actions: np.ndarray  # (T, A)
    meta: dict[str, Any] = field(default_factory=dict)


class Source(Protocol):
    format: str
    fps: float

    def identity(self) -> dict[str, Any]:
        """What the output was made from (path, key mapping): a resumed import must match it."""
        ...

    def episode_names(self) -> list[str]: ...

    def preflight(self, names: list[str]) -> None:
        """Check every episode's keys, shapes and files without decoding pixels; raise DataImportError."""
        ...

    def load(self, name: str) -> SourceEpisode: ...


# ----------------------------------------------------------------------------- images


def square_resize(frames: np.ndarray, size: int | None, where: str) -> np.ndarray:
    """(T, H, W, 3) uint8 -> (T, size, size, 3): centre crop to a square, then an area resize (PIL)."""
    T, H, W = frames.shape[:3]
    if size is None:
        if H != W:
            raise DataImportError(f"{where}: frames are {H}x{W}; HALO stores square frames, pass --image-size N "
                                  "to centre-crop and resize them")
        return frames
    if (H, W) == (size, size):
        return frames
    from PIL import Image

    side = min(H, W)
    top, left = (H - side) // 2, (W - side) // 2
    out = np.empty((T, size, size, 3), np.uint8)
    for t in range(T):
        img = Image.fromarray(frames[t, top:top + side, left:left + side])
        out[t] = np.asarray(img.resize((size, size), Image.BOX if side > size else Image.BILINEAR))
    return out


def check_frames(frames: Any, where: str) -> np.ndarray:
    arr = np.asarray(frames)
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise DataImportError(f"{where}: expected (T, H, W, 3) RGB frames, got shape {arr.shape}")
    if arr.dtype != np.uint8:
        if arr.dtype.kind == "f" and arr.size and float(np.nanmax(arr)) <= 1.0 + 1e-6:
            arr = np.round(np.clip(arr, 0, 1) * 255)  # images stored as floats in [0, 1]
        elif arr.dtype.kind not in "uif" or (arr.size and (arr.min() < 0 or arr.max() > 255)):
            raise DataImportError(f"{where}: frames have dtype {arr.dtype} with values outside [0, 255]")
        arr = arr.astype(np.uint8)
    return arr


def check_vector(arr: Any, where: str, steps: int | None = None) -> np.ndarray:
    a = np.asarray(arr)
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.dtype.kind not in "biuf":
        raise DataImportError(f"{where}: expected a numeric (T, D) array, got shape {a.shape} dtype {a.dtype}")
    if steps is not None and a.shape[0] != steps:
        raise DataImportError(f"{where}: has {a.shape[0]} steps, the episode has {steps}")
    a = a.astype(np.float32)
    if not np.all(np.isfinite(a)):
        raise DataImportError(f"{where}: holds NaN or infinite values")
    return a


def default_camera_map(keys: list[str], where: str, short=lambda k: k) -> dict[str, str]:
    """Every camera of the source, under its short name (``observation.images.top`` -> ``top``): the
    dataset keeps the source's cameras, and a policy trained on it reads them by those names."""
    if not keys:
        raise DataImportError(f"{where}: no camera (image or video) keys found")
    names = {}
    for k in keys:
        name = short(k)
        if name in names:
            raise DataImportError(f"{where}: cameras {names[name]!r} and {k!r} both shorten to {name!r}; name them "
                                  f"with --cameras NAME=KEY")
        names[name] = k
    return names


# ----------------------------------------------------------------------------- conversion


def to_episode(src: SourceEpisode, spec: ImportSpec, task: str, index: int, fps: float, where: str) -> Episode:
    T = int(src.actions.shape[0])
    if T < 1:
        raise DataImportError(f"{where}: episode has no steps")
    cameras = list(src.frames)
    steps = np.arange(0, T, spec.frame_every, dtype=np.int32)
    frames = {}
    for cam in cameras:
        f = src.frames[cam]
        if f.shape[0] != T:
            raise DataImportError(f"{where}: camera {cam!r} has {f.shape[0]} frames for {T} steps")
        frames[cam] = np.ascontiguousarray(square_resize(f[steps], spec.image_size, f"{where}, camera {cam!r}"))
    sizes = {frames[c].shape[1:] for c in cameras}
    if len(sizes) > 1:
        raise DataImportError(f"{where}: cameras have different image sizes {sorted(sizes)}; pass --image-size N")
    F, C = len(steps), len(cameras)
    return Episode(
        task=task, preset=PRESET, seed=index, instruction=src.instruction, success=True, cameras=cameras,
        frames=frames, frame_steps=steps, proprio=src.state, actions=src.actions, object_names=[],
        object_positions=np.zeros((T, 0, 3), np.float32), object_boxes=np.zeros((F, C, 0, 4), np.int16),
        object_pixels=np.zeros((F, C, 0), np.int32), gripper=np.full(T, np.nan, np.float32),
        cue_visible=np.zeros(F, bool), events=[], hidden={}, decision_step=0, reactive=False,
        meta={"annotations": False, "frame_every": spec.frame_every, "fps": fps, "source": src.meta},
    )


def _make_source(spec: ImportSpec) -> Source:
    if spec.source_format == "lerobot":
        from halo_policy.data.importers.lerobot import LeRobotSource

        return LeRobotSource(spec)
    if spec.source_format == "robomimic":
        from halo_policy.data.importers.robomimic import RobomimicSource

        return RobomimicSource(spec)
    raise ValueError(f"--from must be lerobot or robomimic, got {spec.source_format!r}")


@holds(lambda spec: spec.out, "halo data import")
def run_import(spec: ImportSpec) -> dict[str, Any]:
    """Convert ``spec.src`` into a HALO dataset at ``spec.out``; resumable. Returns a summary dict."""
    from tqdm import tqdm

    from halo_policy.data.summary import validate_dataset

    t0 = time.perf_counter()
    source = _make_source(spec)
    names = source.episode_names()[: spec.episodes]
    if not names:
        raise DataImportError(f"{spec.src}: no episodes to import")
    task = spec.task or f"{source.format}:{spec.src.resolve().name}"
    identity = source.identity()
    store = DatasetStore(spec.out)
    if store.directory.exists() and any(p.name != HOLDER for p in store.directory.iterdir()) and not store.manifest_path.exists():
        raise DataImportError(f"{spec.out} exists and is not a HALO dataset (no dataset.json); choose an empty "
                              "or new --out")
    fields = {"source": identity, "image_size": spec.image_size, "frame_every": spec.frame_every,
              "fps": source.fps}
    manifest = store.read_manifest()
    if manifest and "source" not in manifest:
        raise DataImportError(f"{spec.out} holds a recorded (not imported) dataset; choose another --out")
    try:  # refuses another source, mapping or size, naming the field
        store.check_compatible(task, PRESET, **fields)
    except DataImportError:
        raise
    except DatasetError as exc:
        raise DataImportError(str(exc)) from exc
    source.preflight(names)  # every episode's keys, shapes and files, before anything is written

    store.clean_partial()
    done = set(store.existing_indices())
    base = {"task": task, "preset": PRESET, "seed": 0, "annotations": False, **fields,
            "source_format": source.format}
    store.write_manifest({**manifest, **base, "episodes": len(names), "import_complete": False})
    written, frames_in, shape = 0, 0, None
    bar = tqdm(total=len(names), desc=f"import {source.format}", unit="ep", disable=not spec.progress)
    bar.update(len(done & set(range(len(names)))))
    try:
        for i, name in enumerate(names):
            if i in done:
                continue
            where = f"{spec.src}: {name}"
            ep = to_episode(source.load(name), spec, task, i, source.fps, where)
            store.write_episode(i, ep)
            written += 1
            frames_in += ep.num_steps * len(ep.cameras)
            shape = (ep.proprio.shape[1], ep.actions.shape[1], ep.cameras, ep.frames[ep.cameras[0]].shape[1])
            bar.update()
    except BaseException:
        if not written and not done and not manifest:  # refused before its first episode: the retry the
            store.manifest_path.unlink(missing_ok=True)  # error suggests (e.g. --image-size) must not be refused
        raise
    finally:
        bar.close()
    if shape is None:  # everything was already there: read the dims from the first episode
        with store.open_episode(0) as ep:
            shape = (ep.array("proprio").shape[1], ep.array("actions").shape[1], ep.cameras,
                     ep.image_shape(ep.cameras[0])[0])
    proprio_dim, action_dim, cameras, size = shape
    store.update_manifest(import_complete=True, cameras=cameras, image_size=int(size), proprio_dim=int(proprio_dim),
                          action_dim=int(action_dim))
    problems = [p for p in validate_dataset(spec.out) if p.severity == "error"]
    if problems:
        raise DataImportError(f"{spec.out}: the imported dataset does not validate: {problems[0]}")
    seconds = time.perf_counter() - t0
    notes = []
    with store.open_episode(0) as ep:
        actions = ep.read("actions")
    if np.abs(actions).max() > 1.0 + 1e-6:
        notes.append("actions leave [-1, 1]; the closed loop and HaloPolicy.select_action clip to [-1, 1] "
                     "(docs/deploy.md)")
    return {"out": str(spec.out), "format": source.format, "task": task, "episodes": len(names),
            "imported_now": written, "already_there": len(names) - written, "cameras": cameras,
            "image_size": int(size), "proprio_dim": int(proprio_dim), "action_dim": int(action_dim),
            "fps": source.fps, "frame_every": spec.frame_every, "seconds": round(seconds, 2),
            "camera_frames_per_second": round(frames_in / seconds, 1) if written else None, "notes": notes}
