"""Frozen-backbone features of every stored frame, computed once and memory-mapped from disk.

Layout inside a dataset directory ``DIR`` (see :mod:`halo_policy.data.store`)::

    DIR/cache/
      efficientnet_lite0@block10_64px/      {backbone identity}_{image size}px
        index.json                          what was encoded, from which episode files
        features_agentview.npy              float16 (total frames, n_tokens, C), one per camera
        features_wrist.npy
      .tmp-4242-efficientnet_lite0@block10_64px-k3j2/   a build in progress (or killed): ignored

Rows of ``features_{camera}.npy`` are the frames of every episode, in episode order: episode
``i`` owns rows ``offset .. offset + num_frames`` (``index.json``), the same rows in every camera.
``index.json`` records each episode file's size and ``mtime_ns``; :func:`open_cache` compares
them with the files on disk so that features are never paired with episodes they were not
computed from.

A cache is built in a temporary folder under ``DIR/cache/`` and renamed into place once
complete, so a killed run leaves no half cache behind (its temporary folder is removed by the
next build on the same machine).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import numpy as np

from halo_policy.data.store import DatasetError, DatasetStore, open_episode, parse_episode_index
from halo_policy.data.lock import holds



class FrozenBackbone(Protocol):
    """What the cache needs of an image encoder (`models.vision.FrozenBackbone` is one): the caller
    builds it, so the data layer imports no network."""

    feature_dim: int

    def identity(self) -> str: ...  # names the cache folder: another encoder gets another cache

    def num_tokens(self, image_size: tuple[int, int]) -> int: ...

    def encode(self, images): ...  # uint8 (N, H, W, 3) -> (N, tokens, feature_dim) tensor

CACHE_DIRNAME = "cache"
INDEX_NAME = "index.json"
CACHE_FORMAT_VERSION = 1
FEATURE_DTYPE = np.dtype(np.float16)  # half the bytes of float32; the policy's pooling is learned on top
_TMP_RE = re.compile(r"^\.(?:tmp|old)-(\d+)-")
_SAFE_NAME_RE = re.compile(r"^[A-Za-z0-9_.@+\-]+$")

ImageSize = int | tuple[int, int]


class CacheError(ValueError):
    """A feature cache is missing, stale or unreadable; the message names the directory and the fix."""


def _hw(image_size: ImageSize) -> tuple[int, int]:
    hw = (image_size, image_size) if isinstance(image_size, (int, np.integer)) else tuple(image_size)
    if len(hw) != 2 or any(int(s) <= 0 for s in hw):
        raise ValueError(f"image_size must be a positive int or (H, W), got {image_size!r}")
    return int(hw[0]), int(hw[1])


def _size_label(hw: tuple[int, int]) -> str:
    return f"{hw[0]}" if hw[0] == hw[1] else f"{hw[0]}x{hw[1]}"


def cache_path(dataset_dir: str | os.PathLike[str], backbone_identity: str, image_size: ImageSize) -> Path:
    """Where the cache of ``backbone_identity`` at ``image_size`` lives (whether or not it exists)."""
    # identities like "timm:resnet18+1a2b3c4d" hold characters some filesystems refuse
    safe = re.sub(r"[^A-Za-z0-9_.@+\-]", "-", backbone_identity)
    return Path(dataset_dir) / CACHE_DIRNAME / f"{safe}_{_size_label(_hw(image_size))}px"


def _encode_hint(dataset_dir: str | os.PathLike[str]) -> str:
    return f"run `halo encode --data {dataset_dir}`"


# ----------------------------------------------------------------------------- reading


class FeatureCache:
    """An opened cache: per-camera float16 memmaps sliced per episode (nothing is read until used)."""

    def __init__(self, path: Path, index: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        self.path = path
        self.index = index
        self._arrays = arrays
        self._episodes = {int(e["index"]): e for e in index["episodes"]}

    @property
    def identity(self) -> str:
        return str(self.index["identity"])

    @property
    def image_size(self) -> tuple[int, int]:
        return _hw(self.index["image_size"])

    @property
    def cameras(self) -> list[str]:
        return list(self.index["cameras"])

    @property
    def n_tokens(self) -> int:
        return int(self.index["n_tokens"])

    @property
    def feature_dim(self) -> int:
        return int(self.index["feature_dim"])

    @property
    def num_episodes(self) -> int:
        return len(self._episodes)

    @property
    def episode_indices(self) -> list[int]:
        """Dataset indices of the cached episodes (``episode_000003.h5`` is index 3)."""
        return list(self._episodes)

    @property
    def total_frames(self) -> int:
        return int(self.index["total_frames"])

    @property
    def nbytes(self) -> int:
        """Bytes on disk (feature files and index)."""
        return sum(p.stat().st_size for p in self.path.iterdir() if p.is_file())

    def num_frames(self, episode_index: int) -> int:
        return int(self._entry(episode_index)["num_frames"])

    def _entry(self, episode_index: int) -> dict[str, Any]:
        try:
            return self._episodes[int(episode_index)]
        except KeyError:
            known = self.episode_indices
            span = f"{known[0]}..{known[-1]}" if known else "none"
            raise IndexError(f"{self.path}: no episode {episode_index} in the cache (episodes {span})") from None

    def features(self, episode_index: int, camera: str) -> np.ndarray:
        """float16 (F, n_tokens, C) view into the memmap for one episode and camera (no copy)."""
        if camera not in self._arrays:
            raise KeyError(f"{self.path}: no camera {camera!r} in the cache (cameras: {', '.join(self.cameras)})")
        e = self._entry(episode_index)
        start = int(e["offset"])
        return self._arrays[camera][start:start + int(e["num_frames"])]

    def __repr__(self) -> str:
        return (f"FeatureCache({str(self.path)!r}, episodes={self.num_episodes}, cameras={self.cameras}, "
                f"tokens={self.n_tokens}x{self.feature_dim})")


def _stale_reasons(store: DatasetStore, index: dict[str, Any]) -> list[str]:
    recorded = {e["file"]: e for e in index["episodes"]}
    current = {p.name: p for p in store.episode_paths()}
    reasons = []
    for name, entry in recorded.items():
        path = current.get(name)
        if path is None:
            reasons.append(f"episode file {name} was removed")
            continue
        st = path.stat()
        if st.st_size != entry["size"] or st.st_mtime_ns != entry["mtime_ns"]:
            reasons.append(
                f"episode file {name} changed (size {entry['size']} -> {st.st_size} bytes, "
                f"mtime_ns {entry['mtime_ns']} -> {st.st_mtime_ns})"
            )
    reasons += [f"episode file {name} was added" for name in sorted(set(current) - set(recorded))]
    return reasons


def _read_index(path: Path, dataset_dir: str | os.PathLike[str]) -> dict[str, Any]:
    index_path = path / INDEX_NAME
    try:
        index = json.loads(index_path.read_text(encoding="utf-8"))
        for key in ("format_version", "identity", "image_size", "dtype", "n_tokens", "feature_dim",
                    "cameras", "total_frames", "episodes"):
            if key not in index:
                raise KeyError(key)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as exc:
        raise CacheError(
            f"{index_path}: unreadable cache index ({exc!r}); {_encode_hint(dataset_dir)} to rebuild"
        ) from exc
    if index["format_version"] > CACHE_FORMAT_VERSION:
        raise CacheError(
            f"{index_path}: cache format_version {index['format_version']} is newer than this library "
            f"supports ({CACHE_FORMAT_VERSION})"
        )
    return index


def _open_array(file: Path, shape: tuple[int, ...], dataset_dir: str | os.PathLike[str]) -> np.ndarray:
    try:
        # an empty array cannot be memory-mapped; there is nothing to map anyway
        arr = np.load(file, mmap_mode=None if 0 in shape else "r")
    except (OSError, ValueError) as exc:
        raise CacheError(f"{file}: unreadable feature file ({exc}); {_encode_hint(dataset_dir)} to rebuild") from exc
    if arr.shape != shape or arr.dtype != FEATURE_DTYPE:
        raise CacheError(
            f"{file}: holds {arr.dtype} {arr.shape}, index.json says {FEATURE_DTYPE} {shape}; "
            f"{_encode_hint(dataset_dir)} to rebuild"
        )
    return arr


def open_cache(dataset_dir: str | os.PathLike[str], backbone_identity: str, image_size: ImageSize) -> FeatureCache:
    """Open the cache of ``backbone_identity`` at ``image_size``; :class:`CacheError` if missing or stale."""
    path = cache_path(dataset_dir, backbone_identity, image_size)
    hw = _hw(image_size)
    if not (path / INDEX_NAME).is_file():
        others = sorted(p.name for p in path.parent.glob("*") if (p / INDEX_NAME).is_file())
        have = f" (caches there: {', '.join(others)})" if others else ""
        raise CacheError(
            f"{dataset_dir}: no feature cache for {backbone_identity} at {_size_label(hw)} px in {path.parent}{have}; "
            f"{_encode_hint(dataset_dir)}"
        )
    index = _read_index(path, dataset_dir)
    if index["identity"] != backbone_identity or _hw(index["image_size"]) != hw:
        raise CacheError(
            f"{path / INDEX_NAME}: holds {index['identity']} at {index['image_size']} px, expected "
            f"{backbone_identity} at {list(hw)} px; {_encode_hint(dataset_dir)} to rebuild"
        )
    reasons = _stale_reasons(DatasetStore(dataset_dir), index)
    if reasons:
        more = f" (and {len(reasons) - 3} more changes)" if len(reasons) > 3 else ""
        raise CacheError(
            f"{path} is stale: {'; '.join(reasons[:3])}{more} since it was built; "
            f"{_encode_hint(dataset_dir)} to rebuild"
        )
    shape = (int(index["total_frames"]), int(index["n_tokens"]), int(index["feature_dim"]))
    arrays = {cam: _open_array(path / f"features_{cam}.npy", shape, dataset_dir) for cam in index["cameras"]}
    return FeatureCache(path, index, arrays)


# ----------------------------------------------------------------------------- building


@dataclass
class _Plan:
    """What a build will encode, from one metadata-only pass over the episode files."""

    cameras: list[str]
    image_size: tuple[int, int]
    episodes: list[dict[str, Any]]  # index.json entries (file, index, offset, num_frames, size, mtime_ns)
    paths: list[Path]

    @property
    def total_frames(self) -> int:
        return sum(e["num_frames"] for e in self.episodes)


def _plan(store: DatasetStore) -> _Plan:
    paths = store.episode_paths()
    if not paths:
        raise DatasetError(f"{store.episodes_dir}: no episode files to encode")
    cameras: list[str] | None = None
    image_size: tuple[int, int] | None = None
    episodes, offset = [], 0
    for path in paths:
        st = path.stat()  # before reading: a later change then shows up as stale
        with open_episode(path) as ep:
            if cameras is None:
                cameras = list(ep.cameras)
                if not cameras:
                    raise DatasetError(f"{path}: episode has no cameras, nothing to encode")
                for cam in cameras:
                    if not _SAFE_NAME_RE.match(cam):
                        raise DatasetError(f"{path}: camera name {cam!r} cannot be used in a file name")
            elif sorted(ep.cameras) != sorted(cameras):
                raise DatasetError(
                    f"{path}: cameras {ep.cameras} differ from {paths[0].name}'s {cameras}; "
                    f"a feature cache needs the same cameras in every episode"
                )
            counts = set()
            for cam in cameras:
                shape = ep.frames(cam).shape
                hw = (int(shape[1]), int(shape[2]))
                if image_size is None:
                    image_size = hw
                elif hw != image_size:
                    raise DatasetError(
                        f"{path}: frames/{cam} are {hw[0]}x{hw[1]} px but {paths[0].name} has "
                        f"{image_size[0]}x{image_size[1]}; a feature cache needs one image size"
                    )
                counts.add(int(shape[0]))
            if len(counts) != 1:
                raise DatasetError(f"{path}: cameras hold different frame counts {sorted(counts)}")
            n = counts.pop()
        episodes.append({"file": path.name, "index": parse_episode_index(path), "offset": offset,
                         "num_frames": n, "size": st.st_size, "mtime_ns": st.st_mtime_ns})
        offset += n
    assert cameras is not None and image_size is not None
    return _Plan(cameras, image_size, episodes, paths)


class _Encoder:
    """Collects frames per camera and encodes them in full batches, writing rows in order."""

    def __init__(self, backbone: FrozenBackbone, arrays: dict[str, np.ndarray], batch_size: int, bar: Any) -> None:
        self.backbone, self.arrays, self.batch_size, self.bar = backbone, arrays, batch_size, bar
        self.pending: dict[str, list[np.ndarray]] = {cam: [] for cam in arrays}
        self.rows = dict.fromkeys(arrays, 0)

    def add(self, camera: str, frames: np.ndarray) -> None:
        self.pending[camera].append(frames)
        # batches span episode boundaries: short episodes still fill the backbone's batches
        while sum(len(f) for f in self.pending[camera]) >= self.batch_size:
            self._flush(camera, self.batch_size)

    def finish(self) -> None:
        for cam in self.arrays:
            if self.pending[cam]:
                self._flush(cam, sum(len(f) for f in self.pending[cam]))

    def _flush(self, camera: str, n: int) -> None:
        stacked = np.concatenate(self.pending[camera]) if len(self.pending[camera]) > 1 else self.pending[camera][0]
        batch, rest = stacked[:n], stacked[n:]
        self.pending[camera] = [rest] if len(rest) else []
        feats = self.backbone.encode(batch).cpu().numpy().astype(FEATURE_DTYPE)
        if not np.isfinite(feats).all():
            raise CacheError(f"backbone {self.backbone.identity()} produced values that overflow float16")
        row = self.rows[camera]
        self.arrays[camera][row:row + n] = feats
        self.rows[camera] = row + n
        self.bar.update(n)


def _fsync(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # directories cannot be fsynced on every filesystem
    finally:
        os.close(fd)


def _write_cache(folder: Path, plan: _Plan, backbone: FrozenBackbone, batch_size: int, progress: bool) -> int:
    from tqdm.auto import tqdm

    n_tokens, dim = backbone.num_tokens(plan.image_size), backbone.feature_dim
    shape = (plan.total_frames, n_tokens, dim)
    files = {cam: folder / f"features_{cam}.npy" for cam in plan.cameras}
    if plan.total_frames == 0:
        for file in files.values():
            np.save(file, np.zeros(shape, FEATURE_DTYPE))
        arrays: dict[str, np.ndarray] = {}
    else:
        arrays = {cam: np.lib.format.open_memmap(f, mode="w+", dtype=FEATURE_DTYPE, shape=shape)
                  for cam, f in files.items()}
    total_images = plan.total_frames * len(plan.cameras)
    with tqdm(total=total_images, unit="img", desc=f"encode {backbone.identity()}", disable=not progress) as bar:
        encoder = _Encoder(backbone, arrays, batch_size, bar)
        for entry, path in zip(plan.episodes, plan.paths, strict=True):
            with open_episode(path) as ep:
                for cam in (plan.cameras if arrays else []):
                    ds = ep.frames(cam)
                    if ds.shape[0] != entry["num_frames"]:
                        raise CacheError(f"{path}: changed while being encoded ({cam} frame count {ds.shape[0]})")
                    for start in range(0, ds.shape[0], batch_size):  # one chunk read at a time
                        try:
                            frames = ds[start:start + batch_size]
                        except OSError as exc:  # h5py's decompression error names no file
                            last = min(start + batch_size, ds.shape[0]) - 1
                            raise DatasetError(f"{path}: frames/{cam} {start}-{last} unreadable (a damaged chunk: "
                                               f"{exc}); `halo data validate --deep` lists every damaged episode") from exc
                        encoder.add(cam, frames)
        encoder.finish()
    for cam, arr in arrays.items():
        assert encoder.rows[cam] == plan.total_frames, (cam, encoder.rows[cam])
        arr.flush()
    del arrays, encoder
    index = {
        "format_version": CACHE_FORMAT_VERSION,
        "identity": backbone.identity(),
        "image_size": list(plan.image_size),
        "dtype": FEATURE_DTYPE.name,
        "n_tokens": n_tokens,
        "feature_dim": dim,
        "cameras": plan.cameras,
        "total_frames": plan.total_frames,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "episodes": plan.episodes,
    }
    (folder / INDEX_NAME).write_text(json.dumps(index, indent=1) + "\n", encoding="utf-8")
    for f in [*files.values(), folder / INDEX_NAME, folder]:
        _fsync(f)
    return total_images


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _remove_abandoned(root: Path) -> None:
    """Delete temporary folders of builds whose process is gone (killed runs on this machine)."""
    for child in root.iterdir():
        m = _TMP_RE.match(child.name)
        if m and child.is_dir() and int(m[1]) != os.getpid() and not _pid_alive(int(m[1])):
            shutil.rmtree(child, ignore_errors=True)


def _install(folder: Path, final: Path) -> None:
    # rename() cannot replace a non-empty folder: move an old cache aside first, then delete it
    old = None
    if final.exists():
        old = final.with_name(f".old-{os.getpid()}-{final.name}-{time.monotonic_ns()}")
        os.rename(final, old)
    os.rename(folder, final)
    _fsync(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _first_image_size(store: DatasetStore) -> tuple[int, int] | None:
    paths = store.episode_paths()
    if not paths:
        return None
    with open_episode(paths[0]) as ep:
        return ep.image_shape(ep.cameras[0])[:2] if ep.cameras else None


def _build(dataset_dir: str | os.PathLike[str], backbone: FrozenBackbone, batch_size: int,
           progress: bool, force: bool) -> tuple[FeatureCache, int, bool]:
    """Build or reuse the cache; returns it, the number of images encoded and whether it was reused."""
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1, got {batch_size}")
    store = DatasetStore(dataset_dir)
    identity = backbone.identity()
    size = _first_image_size(store)
    if not force and size is not None:
        # cheap check first (one file opened, the rest only stat()ed): a valid cache needs no plan
        try:
            return open_cache(dataset_dir, identity, size), 0, True
        except CacheError:
            pass  # missing or stale: rebuild
    plan = _plan(store)
    final = cache_path(dataset_dir, identity, plan.image_size)
    final.parent.mkdir(parents=True, exist_ok=True)
    _remove_abandoned(final.parent)
    folder = Path(tempfile.mkdtemp(prefix=f".tmp-{os.getpid()}-{final.name}-", dir=final.parent))
    try:
        encoded = _write_cache(folder, plan, backbone, batch_size, progress)
        _install(folder, final)
    except BaseException:
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return open_cache(dataset_dir, identity, plan.image_size), encoded, False


def build_cache(dataset_dir: str | os.PathLike[str], backbone: FrozenBackbone, batch_size: int = 128,
                progress: bool = True, *, force: bool = False) -> FeatureCache:
    """Encode every frame of every camera once and cache it; an up-to-date cache is reused as is.

    Frames are read ``batch_size`` at a time, so memory stays at a few batches whatever the
    dataset size. ``force`` rebuilds even a valid cache.
    """
    return _build(dataset_dir, backbone, batch_size, progress, force)[0]


# ----------------------------------------------------------------------------- CLI helpers


@holds(lambda data_dir, *a, **k: data_dir, "halo encode")
def encode_dataset(data_dir: str | os.PathLike[str], backbone: FrozenBackbone, batch_size: int = 128,
                   progress: bool = True, *, force: bool = False) -> dict[str, Any]:
    """Build (or reuse) the feature cache of ``data_dir``; returns a JSON-able summary.

    ``frames_encoded`` counts images run through the backbone in this call (frames x cameras;
    0 when the cache was up to date); ``images_per_s`` covers reading, encoding and writing.
    """
    t1 = time.perf_counter()
    cache, encoded, reused = _build(data_dir, backbone, batch_size, progress, force)
    seconds = time.perf_counter() - t1
    return {
        "dataset": str(data_dir),
        "backbone": cache.identity,
        "cache_path": str(cache.path),
        "reused": reused,
        "episodes": cache.num_episodes,
        "cameras": cache.cameras,
        "image_size": list(cache.image_size),
        "total_frames": cache.total_frames,
        "frames_encoded": encoded,
        "n_tokens": cache.n_tokens,
        "feature_dim": cache.feature_dim,
        "dtype": FEATURE_DTYPE.name,
        "seconds": round(seconds, 3),
        "images_per_s": round(encoded / seconds, 1) if encoded and seconds > 0 else 0.0,
        "bytes": cache.nbytes,
    }


def _human_bytes(n: int) -> str:
    for unit in ("B", "KiB", "MiB", "GiB"):
        if n < 1024 or unit == "GiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1024
    return f"{n} B"  # unreachable


def format_encode_summary(summary: dict[str, Any]) -> str:
    """Two-line human summary of :func:`encode_dataset`'s result."""
    s = summary
    h, w = s["image_size"]
    what = (f"{s['episodes']} episodes, {s['total_frames']} frames x {len(s['cameras'])} cameras "
            f"({', '.join(s['cameras'])}) at {h}x{w} px")
    if not s["reused"]:
        first = (f"encoded {s['frames_encoded']} images ({what}) with {s['backbone']} in {s['seconds']:.1f} s "
                 f"({s['images_per_s']:.0f} images/s)")
    else:
        first = f"feature cache up to date, nothing encoded ({what}, {s['backbone']})"
    second = (f"cache: {s['cache_path']} ({_human_bytes(s['bytes'])}; {s['n_tokens']} tokens x "
              f"{s['feature_dim']} {s['dtype']} per image)")
    return f"{first}\n{second}"
