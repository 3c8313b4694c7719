"""On-disk dataset format: one HDF5 file per :class:`~halo_policy.data.episode.Episode`.

Layout of a dataset directory ``DIR``::

    DIR/
      dataset.json                    manifest (JSON object, written atomically)
      episodes/
        episode_000000.h5             one episode per file, index zero-padded to 6 digits
        episode_000001.h5
        episode_000002.h5.tmp         partial write of a killed run: ignored, see clean_partial()

``dataset.json`` holds what the collector knows about the whole dataset (task id, preset,
seed, cameras, image size, ...) plus ``format_version``. Its keys beyond ``format_version``
are free-form; :meth:`DatasetStore.check_compatible` compares whichever ones it is given.

Each ``episode_XXXXXX.h5`` (T control steps, F frames, C cameras, O objects) holds:

=========================  ========  ==================  =====================================
dataset                    dtype     shape               meaning
=========================  ========  ==================  =====================================
``frames/{camera}``        uint8     (F, H, W, 3)        RGB, one chunk per frame
``frame_steps``            int32     (F,)                control step each frame was rendered at
``proprio``                float32   (T, P)              observation before action t
``actions``                float32   (T, A)              action t
``gripper``                float32   (T,)                finger opening, metres
``object_positions``       float32   (T, O, 3)           world positions of annotated objects
``object_boxes``           int16     (F, C, O, 4)        pixel boxes (x0, y0, x1, y1), -1 = unseen
``object_pixels``          int32     (F, C, O)           visible pixel count per object
``cue_visible``            bool      (F,)                remembered information visible
=========================  ========  ==================  =====================================

Every non-empty dataset is gzip-compressed (level 4) with the shuffle filter; camera ``C``
in ``object_boxes``/``object_pixels`` follows the order of the ``cameras`` attribute.

Root attributes: ``format_version`` (int, currently 1), ``task``, ``preset``, ``instruction``
(str), ``seed``, ``decision_step`` (int), ``success``, ``reactive`` (bool), ``cameras``,
``object_names`` (arrays of str) and ``events``, ``hidden``, ``meta`` (JSON strings).

Files are written to ``episode_XXXXXX.h5.tmp`` in the same folder, fsynced and then renamed
with ``os.replace``, so a final ``.h5`` name never refers to a partially written file.
"""

from __future__ import annotations

import gzip
import io
import json
import os
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import TracebackType
from typing import IO, Any

import h5py
import numpy as np

from halo_policy.data.episode import SAFE_ID, SAFE_NAME, Episode, check_name
from halo_policy.suite import removed_task_error

FORMAT_VERSION = 1
MANIFEST_NAME = "dataset.json"
EPISODES_DIR = "episodes"
TMP_SUFFIX = ".tmp"
COMPRESSION = "gzip"
COMPRESSION_LEVEL = 4

# Canonical dtype of every array dataset; frames are handled separately (uint8 per camera).
ARRAY_DTYPES: dict[str, np.dtype] = {
    "frame_steps": np.dtype(np.int32),
    "proprio": np.dtype(np.float32),
    "actions": np.dtype(np.float32),
    "gripper": np.dtype(np.float32),
    "object_positions": np.dtype(np.float32),
    "object_boxes": np.dtype(np.int16),
    "object_pixels": np.dtype(np.int32),
    "cue_visible": np.dtype(np.bool_),
}
REQUIRED_ATTRS = (
    "format_version", "task", "preset", "seed", "instruction", "success", "reactive",
    "decision_step", "cameras", "object_names", "events", "hidden", "meta",
)
_EPISODE_RE = re.compile(r"^episode_(\d{6,})\.h5$")


class DatasetError(ValueError):
    """A dataset directory or episode file is unusable; the message names the path and the problem."""


def episode_filename(index: int) -> str:
    if index < 0:
        raise ValueError(f"episode index must be >= 0, got {index}")
    return f"episode_{index:06d}.h5"


def parse_episode_index(path: str | os.PathLike[str]) -> int | None:
    """Index encoded in an episode file name, or None for anything else (including ``.tmp``)."""
    m = _EPISODE_RE.match(Path(path).name)
    return int(m.group(1)) if m else None


# ----------------------------------------------------------------------------- writing


def _json_default(obj: Any) -> Any:
    # numpy scalars/arrays creep into hidden/meta from env code; store them as plain JSON.
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"{type(obj).__name__} is not JSON serialisable")


def _to_json(name: str, value: Any) -> str:
    try:
        return json.dumps(value, default=_json_default, sort_keys=True)
    except (TypeError, ValueError) as exc:
        raise DatasetError(f"episode field {name!r} is not JSON serialisable: {exc}") from exc


def _canonical(name: str, value: Any, dtype: np.dtype) -> np.ndarray:
    """Cast to the on-disk dtype, refusing casts that would silently change values."""
    arr = np.asarray(value)
    if arr.dtype == dtype:
        return arr
    if dtype.kind in "biu":
        if arr.dtype.kind not in "biu":
            raise DatasetError(f"episode field {name!r} has dtype {arr.dtype}, expected {dtype}")
        out = arr.astype(dtype)
        if not np.array_equal(out, arr):
            raise DatasetError(f"episode field {name!r} has values that do not fit {dtype}")
        return out
    if arr.dtype.kind not in "biuf":
        raise DatasetError(f"episode field {name!r} has dtype {arr.dtype}, expected {dtype}")
    return arr.astype(dtype)


def _check_episode(episode: Episode) -> None:
    try:
        episode.validate()
    except (ValueError, KeyError) as exc:
        raise DatasetError(f"cannot write episode: {exc}") from exc
    if np.ndim(episode.actions) != 2:
        raise DatasetError(f"episode field 'actions' has shape {np.shape(episode.actions)}, expected (T, A)")
    if np.ndim(episode.frame_steps) != 1:
        raise DatasetError(f"episode field 'frame_steps' has shape {np.shape(episode.frame_steps)}, expected (F,)")
    for cam in episode.cameras:
        if np.asarray(episode.frames[cam]).dtype != np.uint8:
            raise DatasetError(f"episode field 'frames[{cam}]' has dtype {episode.frames[cam].dtype}, expected uint8")


def _create(group: h5py.Group, name: str, data: np.ndarray, chunks: tuple[int, ...] | bool = True) -> None:
    if data.size == 0:
        # HDF5 cannot chunk a zero-sized dimension; an empty dataset needs no compression anyway.
        group.create_dataset(name, data=data)
        return
    group.create_dataset(
        name, data=data, chunks=chunks, compression=COMPRESSION,
        compression_opts=COMPRESSION_LEVEL, shuffle=True,
    )


def _write_contents(f: h5py.File, episode: Episode) -> None:
    strings = h5py.string_dtype()
    f.attrs["format_version"] = FORMAT_VERSION
    f.attrs["task"] = str(episode.task)
    f.attrs["preset"] = str(episode.preset)
    f.attrs["seed"] = int(episode.seed)
    f.attrs["instruction"] = str(episode.instruction)
    f.attrs["success"] = bool(episode.success)
    f.attrs["reactive"] = bool(episode.reactive)
    f.attrs["decision_step"] = int(episode.decision_step)
    f.attrs.create("cameras", np.array([str(c) for c in episode.cameras], dtype=strings))
    f.attrs.create("object_names", np.array([str(n) for n in episode.object_names], dtype=strings))
    f.attrs["events"] = _to_json("events", episode.events)
    f.attrs["hidden"] = _to_json("hidden", episode.hidden)
    f.attrs["meta"] = _to_json("meta", episode.meta)

    frames = f.create_group("frames")
    for cam in episode.cameras:
        arr = np.ascontiguousarray(episode.frames[cam])
        _create(frames, cam, arr, chunks=(1, *arr.shape[1:]))
    for name, dtype in ARRAY_DTYPES.items():
        _create(f, name, _canonical(name, getattr(episode, name), dtype))


def _fsync_path(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _fsync_dir(directory: Path) -> None:
    # Makes the rename itself durable; not supported everywhere (e.g. some network filesystems).
    try:
        _fsync_path(directory)
    except OSError:
        pass


def write_episode(directory: str | os.PathLike[str], index: int, episode: Episode) -> Path:
    """Write ``episode`` to ``directory/episodes/episode_{index:06d}.h5`` atomically; return the path.

    An existing file at that index is replaced only once the new one is complete.
    """
    _check_episode(episode)
    episodes_dir = Path(directory) / EPISODES_DIR
    episodes_dir.mkdir(parents=True, exist_ok=True)
    final = episodes_dir / episode_filename(index)
    tmp = final.with_name(final.name + TMP_SUFFIX)
    try:
        with h5py.File(tmp, "w") as f:
            _write_contents(f, episode)
            f.flush()
        _fsync_path(tmp)
        os.replace(tmp, final)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(episodes_dir)
    return final


@contextmanager
def atomic_writer(path: Path, gzip_level: int | None = None) -> Iterator[IO[str]]:
    """A UTF-8 text stream to ``path`` that appears there only once complete and fsynced (tmp file in the
    same folder, then ``os.replace``); gzip-compressed at ``gzip_level`` if given. On error nothing is left."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        with open(tmp, "wb") as raw:
            # mtime=0 and no file name in the gzip header: the same text gives the same bytes
            zipped = None if gzip_level is None else gzip.GzipFile(
                filename="", mode="wb", fileobj=raw, mtime=0, compresslevel=gzip_level)
            text = io.TextIOWrapper(zipped or raw, encoding="utf-8", newline="\n")
            yield text
            text.flush()
            text.detach()
            if zipped is not None:
                zipped.close()
            raw.flush()
            os.fsync(raw.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)


def _atomic_write_text(path: Path, text: str) -> None:
    with atomic_writer(path) as fh:
        fh.write(text)


def write_json(path, obj) -> Path:
    """Write `obj` as indented JSON, atomically (numpy scalars and paths as strings)."""
    path = Path(path)
    _atomic_write_text(path, json.dumps(obj, indent=2, default=str) + "\n")
    return path


# ----------------------------------------------------------------------------- reading


class EpisodeReader:
    """Lazy, read-only view of one episode file; arrays stay on disk until sliced.

    >>> with open_episode(path) as ep:
    ...     first = ep.frames("agentview")[0]      # reads one chunk
    ...     actions = ep.read("actions")           # small arrays as numpy
    ...     full = ep.load()                       # everything as an Episode
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise DatasetError(f"{self.path}: episode file does not exist")
        try:
            self._file = h5py.File(self.path, "r")
        except OSError as exc:
            raise DatasetError(f"{self.path}: not a readable HDF5 episode file (truncated or corrupted?): {exc}") from exc
        try:
            self._check_structure()
        except BaseException:
            self._file.close()
            raise

    def _check_structure(self) -> None:
        f = self._file
        try:
            missing_attrs = [a for a in REQUIRED_ATTRS if a not in f.attrs]
            if missing_attrs:
                raise DatasetError(f"{self.path}: missing attribute(s) {', '.join(missing_attrs)}")
            version = int(f.attrs["format_version"])
            if version > FORMAT_VERSION:
                raise DatasetError(
                    f"{self.path}: format_version {version} is newer than this library supports ({FORMAT_VERSION})"
                )
            removed = removed_task_error(str(f.attrs["task"]), f"{self.path}")
            if removed:
                raise DatasetError(removed)
            self.cameras: list[str] = [str(c) for c in f.attrs["cameras"]]
            for name, what, pattern in [(str(f.attrs["task"]), "task", SAFE_ID)] + [
                    (c, "camera", SAFE_NAME) for c in self.cameras]:
                try:
                    check_name(name, what, pattern)
                except ValueError as exc:  # a received episode naming a path
                    raise DatasetError(f"{self.path}: {exc}") from exc
            self.object_names: list[str] = [str(n) for n in f.attrs["object_names"]]
            required = list(ARRAY_DTYPES) + [f"frames/{cam}" for cam in self.cameras]
            missing = [name for name in required if not isinstance(f.get(name), h5py.Dataset)]
        except DatasetError:
            raise
        except (OSError, KeyError, ValueError, TypeError) as exc:
            raise DatasetError(f"{self.path}: unreadable episode metadata: {exc}") from exc
        if missing:
            raise DatasetError(f"{self.path}: missing dataset(s) {', '.join(missing)}")

    # -- metadata (attributes only, no array reads)

    @property
    def attrs(self) -> h5py.AttributeManager:
        return self._file.attrs

    def _attr_json(self, name: str) -> Any:
        try:
            return json.loads(self._file.attrs[name])
        except (json.JSONDecodeError, TypeError) as exc:
            raise DatasetError(f"{self.path}: attribute {name!r} is not valid JSON: {exc}") from exc

    @property
    def format_version(self) -> int:
        return int(self._file.attrs["format_version"])

    @property
    def task(self) -> str:
        return str(self._file.attrs["task"])

    @property
    def preset(self) -> str:
        return str(self._file.attrs["preset"])

    @property
    def seed(self) -> int:
        return int(self._file.attrs["seed"])

    @property
    def instruction(self) -> str:
        return str(self._file.attrs["instruction"])

    @property
    def success(self) -> bool:
        return bool(self._file.attrs["success"])

    @property
    def reactive(self) -> bool:
        return bool(self._file.attrs["reactive"])

    @property
    def decision_step(self) -> int:
        return int(self._file.attrs["decision_step"])

    @property
    def events(self) -> list[dict[str, Any]]:
        return self._attr_json("events")

    @property
    def hidden(self) -> dict[str, Any]:
        return self._attr_json("hidden")

    @property
    def meta(self) -> dict[str, Any]:
        return self._attr_json("meta")

    @property
    def num_steps(self) -> int:
        return int(self._file["actions"].shape[0])

    @property
    def num_frames(self) -> int:
        return int(self._file["frame_steps"].shape[0])

    def image_shape(self, camera: str) -> tuple[int, int, int]:
        return tuple(int(s) for s in self.frames(camera).shape[1:])  # type: ignore[return-value]

    # -- arrays

    def frames(self, camera: str) -> h5py.Dataset:
        """The (F, H, W, 3) uint8 dataset of one camera; slice it to read (``[i]``, ``[a:b]``)."""
        if camera not in self.cameras:
            raise DatasetError(f"{self.path}: no camera {camera!r} (cameras: {', '.join(self.cameras)})")
        return self._file["frames"][camera]

    def array(self, name: str) -> h5py.Dataset:
        """The on-disk dataset for one of the array fields (``actions``, ``proprio``, ...)."""
        if name not in ARRAY_DTYPES:
            raise DatasetError(f"{self.path}: unknown array field {name!r} (known: {', '.join(ARRAY_DTYPES)})")
        return self._file[name]

    def read(self, name: str) -> np.ndarray:
        """Read one array field (or ``frames/{camera}``) fully into memory."""
        ds = self._file[name] if name.startswith("frames/") else self.array(name)
        try:
            return ds[()]
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{self.path}: cannot read dataset {name!r} (corrupted data?): {exc}") from exc

    def load(self) -> Episode:
        """Read the whole episode, pixels included, into an :class:`Episode`."""
        return Episode(
            task=self.task,
            preset=self.preset,
            seed=self.seed,
            instruction=self.instruction,
            success=self.success,
            cameras=list(self.cameras),
            frames={cam: self.read(f"frames/{cam}") for cam in self.cameras},
            frame_steps=self.read("frame_steps"),
            proprio=self.read("proprio"),
            actions=self.read("actions"),
            object_names=list(self.object_names),
            object_positions=self.read("object_positions"),
            object_boxes=self.read("object_boxes"),
            object_pixels=self.read("object_pixels"),
            gripper=self.read("gripper"),
            cue_visible=self.read("cue_visible"),
            events=self.events,
            hidden=self.hidden,
            decision_step=self.decision_step,
            reactive=self.reactive,
            meta=self.meta,
        )

    def shape_view(self) -> Episode:
        """An Episode whose array fields are the unread h5py datasets: enough for ``validate()``.

        Only shapes are meaningful on it; use :meth:`load` for values.
        """
        f = self._file
        return Episode(
            task=self.task, preset=self.preset, seed=self.seed, instruction=self.instruction,
            success=self.success, cameras=list(self.cameras),
            frames={cam: f["frames"][cam] for cam in self.cameras},
            object_names=list(self.object_names), events=[], hidden={},
            decision_step=self.decision_step, reactive=self.reactive,
            **{name: f[name] for name in ARRAY_DTYPES},
        )

    # -- lifetime

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"EpisodeReader({str(self.path)!r})"


def open_episode(path: str | os.PathLike[str]) -> EpisodeReader:
    """Open one episode file lazily; raises :class:`DatasetError` naming the file if it is unusable."""
    return EpisodeReader(path)


def read_episode(path: str | os.PathLike[str]) -> Episode:
    """Load one episode file fully."""
    with open_episode(path) as reader:
        return reader.load()


# ----------------------------------------------------------------------------- directory


def _normalise(value: Any) -> Any:
    # JSON has no tuples; compare (128, 128) from code equal to [128, 128] from dataset.json.
    if isinstance(value, (tuple, list)):
        return [_normalise(v) for v in value]
    if isinstance(value, np.ndarray):
        return _normalise(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


class DatasetStore:
    """A dataset directory: the episode files under ``episodes/`` plus ``dataset.json``."""

    def __init__(self, directory: str | os.PathLike[str]) -> None:
        self.directory = Path(directory)

    @property
    def episodes_dir(self) -> Path:
        return self.directory / EPISODES_DIR

    @property
    def manifest_path(self) -> Path:
        return self.directory / MANIFEST_NAME

    def episode_path(self, index: int) -> Path:
        return self.episodes_dir / episode_filename(index)

    def episode_paths(self) -> list[Path]:
        """Complete episode files, sorted by index; ``*.h5.tmp`` leftovers are not listed."""
        if not self.episodes_dir.is_dir():
            return []
        found = [(parse_episode_index(p), p) for p in self.episodes_dir.iterdir() if p.is_file()]
        return [p for i, p in sorted((i, p) for i, p in found if i is not None)]

    def existing_indices(self) -> list[int]:
        return [parse_episode_index(p) for p in self.episode_paths()]  # type: ignore[misc]

    def next_index(self) -> int:
        """One past the highest stored index (0 for an empty store): where a resumed run continues."""
        indices = self.existing_indices()
        return indices[-1] + 1 if indices else 0

    def __len__(self) -> int:
        return len(self.episode_paths())

    def partial_paths(self) -> list[Path]:
        """Leftover ``*.tmp`` files from interrupted writes."""
        if not self.episodes_dir.is_dir():
            return []
        return sorted(p for p in self.episodes_dir.iterdir() if p.name.endswith(".h5" + TMP_SUFFIX))

    def clean_partial(self) -> list[Path]:
        """Delete leftover partial writes; returns what was removed."""
        removed = self.partial_paths()
        for p in removed:
            p.unlink(missing_ok=True)
        return removed

    def write_episode(self, index: int, episode: Episode) -> Path:
        return write_episode(self.directory, index, episode)

    def open_episode(self, index: int) -> EpisodeReader:
        return open_episode(self.episode_path(index))

    def read_episode(self, index: int) -> Episode:
        return read_episode(self.episode_path(index))

    # -- manifest

    def read_manifest(self) -> dict[str, Any]:
        """The contents of ``dataset.json``, or ``{}`` when there is none yet."""
        if not self.manifest_path.exists():
            return {}
        try:
            data = json.loads(self.manifest_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise DatasetError(f"{self.manifest_path}: unreadable manifest: {exc}") from exc
        if not isinstance(data, dict):
            raise DatasetError(f"{self.manifest_path}: manifest must be a JSON object, got {type(data).__name__}")
        removed = removed_task_error(str(data.get("task")), f"dataset {self.directory}")
        if removed:  # its episodes, and the feature caches built from them, are v0's
            raise DatasetError(removed)
        return data

    def write_manifest(self, manifest: dict[str, Any]) -> Path:
        """Write ``dataset.json`` atomically (``format_version`` is added if absent)."""
        data = {"format_version": FORMAT_VERSION, **manifest}
        text = json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n"
        self.directory.mkdir(parents=True, exist_ok=True)
        _atomic_write_text(self.manifest_path, text)
        return self.manifest_path

    def update_manifest(self, **fields: Any) -> dict[str, Any]:
        """Merge ``fields`` into the manifest and write it back."""
        data = {**self.read_manifest(), **fields}
        self.write_manifest(data)
        return data

    def _recorded_identity(self) -> tuple[dict[str, Any], str]:
        """What the directory says it holds, and where that came from (manifest or first episode)."""
        manifest = self.read_manifest()
        if manifest:
            return manifest, str(self.manifest_path)
        for path in self.episode_paths():
            try:
                with open_episode(path) as ep:
                    return {"task": ep.task, "preset": ep.preset, "cameras": ep.cameras}, str(path)
            except DatasetError:
                continue  # a broken file says nothing about the dataset; validate_dataset reports it
        return {}, ""

    def check_compatible(self, task: str, preset: str, **fields: Any) -> None:
        """Raise :class:`DatasetError` if the directory already holds data for another task/preset/...

        ``fields`` (e.g. ``cameras=[...]``, ``image_size=128``) are compared only where the
        directory records them; an empty or new directory is always compatible.
        """
        recorded, source = self._recorded_identity()
        wanted = {"task": task, "preset": preset, **fields}
        for name, want in wanted.items():
            if name not in recorded or want is None:
                continue
            have = recorded[name]
            if _normalise(have) != _normalise(want):
                raise DatasetError(
                    f"{self.directory} holds a different dataset: {name} is {have!r} (from {source}) "
                    f"but {want!r} was requested; use another output directory or remove this one"
                )

    def __repr__(self) -> str:
        return f"DatasetStore({str(self.directory)!r})"
