"""Read a LeRobotDataset v3 directory (``codebase_version`` "v3.x") from its files, without the lerobot package.

The layout read (see docs/import_export.md)::

    meta/info.json                               fps, features, data_path / video_path templates
    meta/tasks.parquet                           task strings (the pandas index) -> task_index
    meta/episodes/chunk-XXX/file-YYY.parquet     per episode: length, dataset_from/to_index,
                                                 data/{chunk,file}_index, videos/{key}/{chunk,file}_index,
                                                 videos/{key}/{from,to}_timestamp, tasks
    data/chunk-XXX/file-YYY.parquet              one row per frame: feature columns, timestamp,
                                                 frame_index, episode_index, index, task_index
    videos/{key}/chunk-XXX/file-YYY.mp4          episodes one after another; an episode's frames
                                                 start at its videos/{key}/from_timestamp

Camera features are ``dtype`` "video" (decoded with PyAV, any codec its FFmpeg has: AV1, H.264,
HEVC, ...) or "image" (PNG/JPEG bytes in the parquet column). A row's frame is the one whose
presentation time is nearest ``from_timestamp + timestamp``.
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from halo_policy.data.episode import check_name
from halo_policy.data.importers.base import (
    DataImportError, ImportSpec, SourceEpisode, check_frames, check_vector, default_camera_map,
)

DEFAULT_STATE = "observation.state"
DEFAULT_ACTION = "action"
DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


def _deps():
    try:
        import pyarrow.parquet as pq
    except ImportError as exc:  # a declared dependency; say so rather than fail obscurely
        raise DataImportError("reading LeRobot datasets needs pyarrow: pip install pyarrow") from exc
    return pq


def read_tasks(path: Path) -> dict[int, str]:
    """task_index -> task string from ``meta/tasks.parquet`` (tasks are the pandas index there)."""
    import pandas as pd

    try:
        df = pd.read_parquet(path)
    except Exception as exc:  # noqa: BLE001 - pyarrow raises several types for a damaged file
        raise DataImportError(f"{path}: unreadable tasks file: {exc}") from exc
    if "task_index" not in df.columns:
        raise DataImportError(f"{path}: no task_index column")
    texts = df["task"].tolist() if "task" in df.columns else [str(i) for i in df.index]
    return {int(i): str(t) for i, t in zip(df["task_index"].tolist(), texts)}


def decode_video_segment(path: Path, start_s: float, count: int, fps: float, where: str) -> np.ndarray:
    """``count`` RGB frames from ``start_s`` on, one per 1/fps, (count, H, W, 3) uint8; the nearest decoded
    frame to each wanted time (within half a frame)."""
    import av

    try:
        container = av.open(str(path))
    except Exception as exc:  # noqa: BLE001 - av raises per FFmpeg error code
        raise DataImportError(f"{where}: cannot open video {path} (truncated or not a video?): {exc}") from exc
    wanted = start_s + np.arange(count) / fps
    tol = 0.5 / fps
    out: list[np.ndarray | None] = [None] * count
    try:
        stream = container.streams.video[0]
        tb = stream.time_base or Fraction(1, 1_000_000)
        if start_s > 0:
            container.seek(int(max(0.0, start_s - tol) / tb), stream=stream, backward=True, any_frame=False)
        for frame in container.decode(stream):
            if frame.pts is None:
                continue
            t = float(frame.pts * tb)
            if t > wanted[-1] + tol:
                break
            j = int(np.argmin(np.abs(wanted - t)))
            if abs(wanted[j] - t) <= tol and out[j] is None:
                out[j] = frame.to_ndarray(format="rgb24")
    except av.error.FFmpegError as exc:
        raise DataImportError(f"{where}: video {path} is damaged: {exc}") from exc
    finally:
        container.close()
    missing = [j for j, f in enumerate(out) if f is None]
    if missing:
        raise DataImportError(f"{where}: video {path} has no frame at {wanted[missing[0]]:.3f} s ({len(missing)} of "
                              f"{count} frames missing from {start_s:.3f} s on): truncated or shorter than the data")
    return np.stack(out)  # type: ignore[arg-type]


def _decode_image(cell: Any, where: str) -> np.ndarray:
    import io

    from PIL import Image

    data = cell.get("bytes") if isinstance(cell, dict) else cell
    if not data:
        raise DataImportError(f"{where}: image cell holds no bytes (images stored as paths are not supported)")
    try:
        return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))
    except Exception as exc:  # noqa: BLE001
        raise DataImportError(f"{where}: undecodable image: {exc}") from exc


class LeRobotSource:
    format = "lerobot"

    def __init__(self, spec: ImportSpec) -> None:
        self.spec = spec
        self.root = spec.src
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise DataImportError(f"{self.root}: not a LeRobot dataset (no meta/info.json)")
        try:
            self.info = json.loads(info_path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise DataImportError(f"{info_path}: unreadable: {exc}") from exc
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise DataImportError(f"{info_path}: codebase_version {version!r}; only LeRobotDataset v3 is read "
                                  "(convert v2.1 with lerobot's convert_dataset_v21_to_v30)")
        for key in ("fps", "features"):
            if key not in self.info:
                raise DataImportError(f"{info_path}: missing {key!r}")
        self.features: dict[str, dict] = self.info["features"]
        self.source_fps = float(self.info["fps"])
        self.step = 1
        if spec.fps is not None and abs(spec.fps - self.source_fps) > 1e-6:
            ratio = self.source_fps / spec.fps
            if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
                raise DataImportError(f"--fps {spec.fps} must divide the source rate {self.source_fps} (every k-th "
                                      "step is kept)")
            self.step = int(round(ratio))
        self.fps = self.source_fps / self.step
        cams = [k for k, f in self.features.items() if f.get("dtype") in ("video", "image")]
        self.cameras = dict(spec.cameras) if spec.cameras else default_camera_map(
            cams, str(info_path), short=lambda k: k.rsplit(".", 1)[-1])
        self.state_keys = list(spec.state_keys or [DEFAULT_STATE])
        self.action_key = spec.action_key or DEFAULT_ACTION
        for role, key in [*((f"camera {c}", k) for c, k in self.cameras.items()),
                          *(("state", k) for k in self.state_keys), ("action", self.action_key)]:
            if key not in self.features:
                raise DataImportError(f"{info_path}: no feature {key!r} for the {role} (features: "
                                      f"{', '.join(self.features)})")
        for cam, key in self.cameras.items():
            try:  # the camera names our episodes; the key names the source's video folder
                check_name(cam, "camera"), check_name(key, "feature key")
            except ValueError as exc:
                raise DataImportError(f"{info_path}: {exc}") from exc
            if self.features[key]["dtype"] not in ("video", "image"):
                raise DataImportError(f"{info_path}: feature {key!r} is {self.features[key]['dtype']}, not a camera")
        self.data_path = self.info.get("data_path") or DEFAULT_DATA_PATH
        self.video_path = self.info.get("video_path") or DEFAULT_VIDEO_PATH
        self.tasks = read_tasks(self.root / "meta" / "tasks.parquet") if (
            self.root / "meta" / "tasks.parquet").is_file() else {}
        self.episodes = self._read_episodes()
        self._table_cache: tuple[Path, Any] | None = None

    # -- metadata

    def _read_episodes(self) -> dict[str, dict]:
        pq = _deps()
        files = sorted((self.root / "meta" / "episodes").glob("*/*.parquet"))
        if not files:
            raise DataImportError(f"{self.root}: no episode metadata (meta/episodes/chunk-*/file-*.parquet)")
        rows: list[dict] = []
        for path in files:
            try:
                rows += pq.read_table(path).to_pylist()
            except Exception as exc:  # noqa: BLE001
                raise DataImportError(f"{path}: unreadable episode metadata: {exc}") from exc
        out = {}
        for r in sorted(rows, key=lambda r: int(r["episode_index"])):
            for key in ("episode_index", "length", "dataset_from_index", "dataset_to_index"):
                if r.get(key) is None:
                    raise DataImportError(f"{self.root}/meta/episodes: episode {r.get('episode_index')} lacks {key!r}")
            out[f"episode {int(r['episode_index'])}"] = r
        return out

    def identity(self) -> dict[str, Any]:
        return {"format": self.format, "path": str(self.root.resolve()),
                "codebase_version": str(self.info["codebase_version"]), "cameras": dict(self.cameras),
                "state_keys": list(self.state_keys), "action_key": self.action_key, "step": self.step,
                "instruction": self.spec.instruction}

    def episode_names(self) -> list[str]:
        return list(self.episodes)

    def _data_file(self, ep: dict) -> Path:
        return self.root / self.data_path.format(chunk_index=int(ep.get("data/chunk_index", 0) or 0),
                                                 file_index=int(ep.get("data/file_index", 0) or 0))

    def _video_file(self, ep: dict, key: str) -> Path:
        return self.root / self.video_path.format(video_key=key,
                                                  chunk_index=int(ep.get(f"videos/{key}/chunk_index", 0) or 0),
                                                  file_index=int(ep.get(f"videos/{key}/file_index", 0) or 0))

    def preflight(self, names: list[str]) -> None:
        import av

        pq = _deps()
        checked_data: set[Path] = set()
        probed: dict[Path, float] = {}
        for name in names:
            ep, where = self.episodes[name], f"{self.root}: {name}"
            length = int(ep["length"])
            if int(ep["dataset_to_index"]) - int(ep["dataset_from_index"]) != length:
                raise DataImportError(f"{where}: length {length} disagrees with dataset_from/to_index")
            path = self._data_file(ep)
            if path not in checked_data:
                if not path.is_file():
                    raise DataImportError(f"{where}: data file {path} is missing")
                try:
                    schema = pq.read_schema(path)
                except Exception as exc:  # noqa: BLE001
                    raise DataImportError(f"{where}: data file {path} is unreadable (truncated?): {exc}") from exc
                needed = [*self.state_keys, self.action_key, "episode_index", "index"] + [
                    k for k in self.cameras.values() if self.features[k]["dtype"] == "image"]
                missing = [k for k in needed if k not in schema.names]
                if missing:
                    raise DataImportError(f"{where}: data file {path} has no column(s) {', '.join(missing)}")
                checked_data.add(path)
            for cam, key in self.cameras.items():
                if self.features[key]["dtype"] != "video":
                    continue
                vpath = self._video_file(ep, key)
                if f"videos/{key}/from_timestamp" not in ep:
                    raise DataImportError(f"{where}: episode metadata lacks videos/{key}/from_timestamp")
                if vpath not in probed:
                    if not vpath.is_file():
                        raise DataImportError(f"{where}: video for {key!r} is missing ({vpath})")
                    try:
                        with av.open(str(vpath)) as c:
                            s = c.streams.video[0]
                            dur = float(s.duration * s.time_base) if s.duration else (
                                c.duration / 1e6 if c.duration else float("inf"))
                    except Exception as exc:  # noqa: BLE001
                        raise DataImportError(f"{where}: video for {key!r} ({vpath}) cannot be opened (truncated?): "
                                              f"{exc}") from exc
                    probed[vpath] = dur
                end = float(ep.get(f"videos/{key}/to_timestamp") or
                            float(ep[f"videos/{key}/from_timestamp"]) + length / self.source_fps)
                if end > probed[vpath] + 1.5 / self.source_fps:
                    raise DataImportError(f"{where}: video for {key!r} ({vpath}) lasts {probed[vpath]:.2f} s but the "
                                          f"episode runs to {end:.2f} s: truncated")

    # -- one episode

    def _table(self, path: Path):
        pq = _deps()
        if self._table_cache is None or self._table_cache[0] != path:
            columns = [*self.state_keys, self.action_key, "episode_index", "index", "timestamp", "task_index"]
            columns += [k for k in self.cameras.values() if self.features[k]["dtype"] == "image"]
            schema = pq.read_schema(path)
            try:
                table = pq.read_table(path, columns=[c for c in dict.fromkeys(columns) if c in schema.names])
            except Exception as exc:  # noqa: BLE001
                raise DataImportError(f"{path}: unreadable data file (truncated or corrupted?): {exc}") from exc
            self._table_cache = (path, table)
        return self._table_cache[1]

    def load(self, name: str) -> SourceEpisode:
        import pyarrow.compute as pc

        ep, where = self.episodes[name], f"{self.root}: {name}"
        path = self._data_file(ep)
        table = self._table(path)
        rows = table.filter(pc.equal(table["episode_index"], int(ep["episode_index"])))
        rows = rows.sort_by("index")
        length = int(ep["length"])
        if rows.num_rows != length:
            raise DataImportError(f"{where}: {path} holds {rows.num_rows} rows for it, its metadata says {length}")
        keep = np.arange(0, length, self.step)

        def vector(key: str) -> np.ndarray:
            col = rows[key].to_pylist()
            try:
                arr = np.asarray(col, np.float64)
            except ValueError as exc:
                raise DataImportError(f"{where}: column {key!r} has rows of different lengths") from exc
            shape = tuple(self.features[key].get("shape") or ())
            if shape and arr.shape[1:] != shape and not (arr.ndim == 1 and shape == (1,)):
                raise DataImportError(f"{where}: column {key!r} has shape {arr.shape[1:]}, info.json says {shape}")
            return check_vector(arr, f"{where}, key {key!r}")[keep]

        state = np.concatenate([vector(k) for k in self.state_keys], axis=1)
        actions = vector(self.action_key)
        frames = {}
        for cam, key in self.cameras.items():
            kw = f"{where}, key {key!r}"
            if self.features[key]["dtype"] == "image":
                imgs = np.stack([_decode_image(c, kw) for c in rows[key].to_pylist()])
            else:
                start = float(ep[f"videos/{key}/from_timestamp"])
                first_ts = float(rows["timestamp"][0].as_py()) if "timestamp" in rows.column_names else 0.0
                imgs = decode_video_segment(self._video_file(ep, key), start + first_ts, length, self.source_fps, kw)
            frames[cam] = check_frames(imgs, kw)[keep]
            want = tuple(self.features[key].get("shape") or ())
            if len(want) == 3 and sorted(want) != sorted(frames[cam].shape[1:]):
                raise DataImportError(f"{kw}: frames are {frames[cam].shape[1:]}, info.json says {want}")
        tasks = ep.get("tasks") or []
        task_index = rows["task_index"][0].as_py() if "task_index" in rows.column_names else None
        instruction = self.spec.instruction or (self.tasks.get(int(task_index)) if task_index is not None else None) \
            or (tasks[0] if tasks else None)
        if not instruction:
            raise DataImportError(f"{where}: no task text (meta/tasks.parquet or the episode's tasks); pass "
                                  "--instruction TEXT")
        return SourceEpisode(name=name, instruction=str(instruction), frames=frames, state=state, actions=actions,
                             meta={"format": self.format, "episode_index": int(ep["episode_index"]),
                                   "keys": {"cameras": dict(self.cameras), "state": list(self.state_keys),
                                            "action": self.action_key}})
