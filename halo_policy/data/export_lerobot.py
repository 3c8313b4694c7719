"""``halo data export --to lerobot``: a HALO dataset as a LeRobotDataset v3 directory (plus our VQA pairs).

Written (``codebase_version`` "v3.0"; one data file and one video file per camera, which v3 allows:
every episode row names its chunk/file)::

    OUT/meta/info.json                             fps, features, templates, totals, splits
    OUT/meta/stats.json                            min/max/mean/std/count (+ q01..q99) per feature
    OUT/meta/tasks.parquet                         task strings as the pandas index, column task_index
    OUT/meta/episodes/chunk-000/file-000.parquet   per-episode index ranges, video timestamps, tasks
    OUT/data/chunk-000/file-000.parquet            one row per control step
    OUT/videos/observation.images.<cam>/chunk-000/file-000.mp4   H.264, episodes back to back
    OUT/vqa/chunk-000/file-000.parquet             our VQA pairs, one row per (frame, question)

Rows are control steps. Our datasets keep frames every ``frame_every`` steps (8 for collected
demonstrations); between two frames a row's image is the latest frame, which is what our envs return
between renders, and ``image_is_fresh`` marks the rows whose frame is new. The whole
directory is built beside ``OUT`` and renamed into place at the end: it is never half-written.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from halo_policy.data.store import DatasetError, DatasetStore, open_episode, parse_episode_index

CODEBASE_VERSION = "v3.0"
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
VQA_PATH = "vqa/chunk-000/file-000.parquet"
DEFAULT_FPS = 10.0  # our tasks' control rate
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)


# our simulator's recordings (envs/base.py): a gripper on three slide joints, 10 Hz delta-xyz control
SIM_ROBOT_TYPE = "halo_sim_gripper"
SIM_STATE_NAMES = ["hand_x", "hand_y", "hand_z", "hand_vx", "hand_vy", "hand_vz", "finger_gap", "gripper_command"]
SIM_ACTION_NAMES = ["delta_x", "delta_y", "delta_z", "gripper"]


def image_key(camera: str) -> str:
    return f"observation.images.{camera}"


class _VideoWriter:
    """Frames of one camera, all episodes one after another, into one MP4 (PyAV)."""

    def __init__(self, path: Path, fps: float, size: tuple[int, int], codec: str, crf: int) -> None:
        import av

        path.parent.mkdir(parents=True, exist_ok=True)
        self.container = av.open(str(path), "w")
        self.rate = Fraction(fps).limit_denominator(1001)
        self.stream = self.container.add_stream(codec, rate=self.rate)
        h, w = size
        self.stream.height, self.stream.width = h, w
        self.stream.pix_fmt = "yuv420p" if h % 2 == 0 and w % 2 == 0 else "yuv444p"
        # a keyframe every 2 frames, as LeRobot encodes: cheap random access for readers that seek
        self.stream.options = {"crf": str(crf), "g": "2"} if codec in ("libx264", "h264", "libx265") else {"g": "2"}
        self.frames = 0
        self.codec_name = codec

    def write(self, frame: np.ndarray) -> None:
        import av

        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
        vf.pts = self.frames
        vf.time_base = 1 / self.rate
        for packet in self.stream.encode(vf):
            self.container.mux(packet)
        self.frames += 1

    def close(self) -> None:
        for packet in self.stream.encode():
            self.container.mux(packet)
        self.container.close()


def _stats(values: np.ndarray) -> dict[str, Any]:
    """Per-dimension statistics of (N, D) values, as lists (LeRobot's stats.json layout)."""
    v = values.astype(np.float64)
    out = {"min": v.min(0), "max": v.max(0), "mean": v.mean(0), "std": v.std(0), "count": np.array([len(v)])}
    for q in QUANTILES:
        out[f"q{int(round(q * 100)):02d}"] = np.quantile(v, q, axis=0)
    return {k: np.asarray(x).tolist() for k, x in out.items()}


class _ImageStats:
    """Per-channel statistics over the frames, in [0, 1], shaped (3, 1, 1) like LeRobot's."""

    def __init__(self) -> None:
        self.n, self.sum, self.sq = 0, np.zeros(3), np.zeros(3)
        self.lo, self.hi = np.full(3, np.inf), np.full(3, -np.inf)

    def add(self, frames: np.ndarray) -> None:
        x = frames.reshape(-1, 3).astype(np.float64) / 255.0
        self.n += len(x)
        self.sum += x.sum(0)
        self.sq += (x * x).sum(0)
        self.lo, self.hi = np.minimum(self.lo, x.min(0)), np.maximum(self.hi, x.max(0))

    def result(self, frames: int) -> dict[str, Any]:
        mean = self.sum / self.n
        std = np.sqrt(np.maximum(self.sq / self.n - mean ** 2, 0.0))
        shape = lambda a: [[[float(c)]] for c in a]  # noqa: E731
        return {"min": shape(self.lo), "max": shape(self.hi), "mean": shape(mean), "std": shape(std),
                "count": [int(frames)]}


def _vqa_rows(vqa_file: Path, data_dir: Path, offsets: dict[int, tuple[int, int, int]], fps: float,
              kept_only: bool) -> list[dict[str, Any]]:
    from halo_policy.vqa.io import load_vqa

    data = load_vqa(vqa_file, data_dir, kept_only=kept_only)  # refuses a file made from another dataset
    rows = []
    for r in data.records:
        if r.episode not in offsets:
            continue
        episode, start, length = offsets[r.episode]
        frame = min(int(r.query_step), length - 1)
        rows.append({"index": start + frame, "episode_index": episode, "frame_index": frame,
                     "timestamp": float(frame / fps), "query_step": int(r.query_step), "camera": r.camera,
                     "family": r.family, "question": r.question, "answer": r.answer, "answer_type": r.answer_type,
                     "score": r.score, "kept": bool(r.kept)})
    return rows


def export_lerobot(data_dir, out, vqa=None, fps: float | None = None, codec: str = "libx264", crf: int = 18,
                   robot_type: str | None = None, progress: bool = True, vqa_all: bool = False,
                   include_failed: bool = False) -> dict[str, Any]:
    """Write ``data_dir`` as a LeRobotDataset v3 at ``out`` (which must not exist or be empty).

    Only successful episodes by default (training skips the failed ones; a LeRobot user would train on
    them): ``include_failed`` keeps them, flagged in the ``success`` column. The exported episodes are
    numbered 0..n-1 in order, whatever gaps the source has. ``vqa``: a question file of this dataset
    (default ``data_dir/vqa.jsonl.gz`` when present); its kept pairs (all with ``vqa_all``) of the
    exported episodes become ``vqa/chunk-000/file-000.parquet``. Returns a summary dict."""
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq
    from tqdm import tqdm

    t0 = time.perf_counter()
    data_dir, out = Path(data_dir), Path(out)
    store = DatasetStore(data_dir)
    paths = store.episode_paths()
    if not paths:
        raise DatasetError(f"{data_dir}: no episode files to export")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise DatasetError(f"{out} already exists; remove it or choose another output directory")
    manifest = store.read_manifest()
    fps = float(fps or manifest.get("fps") or DEFAULT_FPS)
    if abs(fps - round(fps)) > 1e-6 or round(fps) < 1:  # LeRobot's info.json holds an integer rate
        raise DatasetError(f"{data_dir} records at {fps:g} fps; LeRobot datasets need an integer rate: pass --fps N "
                           "(the frames are then timed at N per second)")
    fps = int(round(fps))
    if vqa is None and (data_dir / "vqa.jsonl.gz").is_file():
        vqa = data_dir / "vqa.jsonl.gz"

    with open_episode(paths[0]) as ep:
        cameras = list(ep.cameras)
        P, A = ep.array("proprio").shape[1], ep.array("actions").shape[1]
        sizes = {cam: ep.image_shape(cam)[:2] for cam in cameras}
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        writers = {cam: _VideoWriter(tmp / VIDEO_PATH.format(video_key=image_key(cam), chunk_index=0, file_index=0),
                                     fps, sizes[cam], codec, crf) for cam in cameras}
        tasks: dict[str, int] = {}
        # our own columns stay outside `observation.*`: LeRobot makes every observation key a policy input
        columns: dict[str, list] = {k: [] for k in ("observation.state", "action", "image_is_fresh", "success",
                                                    "timestamp", "frame_index", "episode_index", "index",
                                                    "task_index")}
        episodes, offsets = [], {}
        img_stats = {cam: _ImageStats() for cam in cameras}
        total = 0
        for path in tqdm(paths, desc="export lerobot", unit="ep", disable=not progress):
            with open_episode(path) as ep:
                if not ep.success and not include_failed:
                    continue
                source_index, index = int(parse_episode_index(path)), len(episodes)
                if list(ep.cameras) != cameras:
                    raise DatasetError(f"{path}: cameras {ep.cameras} differ from the first episode's {cameras}")
                proprio, actions = ep.read("proprio"), ep.read("actions")
                if proprio.shape[1] != P or actions.shape[1] != A:
                    raise DatasetError(f"{path}: proprio/actions dims {proprio.shape[1]}/{actions.shape[1]} differ "
                                       f"from the first episode's {P}/{A}")
                T = int(actions.shape[0])
                steps = ep.read("frame_steps").astype(np.int64)
                held = np.clip(np.searchsorted(steps, np.arange(T), side="right") - 1, 0, len(steps) - 1)
                fresh = np.zeros(T, bool)
                fresh[steps[steps < T]] = True
                task_index = tasks.setdefault(ep.instruction, len(tasks))
                from_ts = writers[cameras[0]].frames / fps
                for cam in cameras:
                    frames = ep.read(f"frames/{cam}")
                    for t in range(T):
                        writers[cam].write(frames[held[t]])
                    img_stats[cam].add(frames[held])
                columns["observation.state"] += list(proprio.astype(np.float32))
                columns["action"] += list(actions.astype(np.float32))
                columns["image_is_fresh"] += fresh.tolist()
                columns["success"] += [bool(ep.success)] * T
                columns["timestamp"] += (np.arange(T) / fps).astype(np.float32).tolist()
                columns["frame_index"] += list(range(T))
                columns["episode_index"] += [index] * T
                columns["index"] += list(range(total, total + T))
                columns["task_index"] += [task_index] * T
                row = {"episode_index": index, "tasks": [ep.instruction], "length": T,
                       "data/chunk_index": 0, "data/file_index": 0,
                       "dataset_from_index": total, "dataset_to_index": total + T}
                for cam in cameras:
                    key = image_key(cam)
                    row |= {f"videos/{key}/chunk_index": 0, f"videos/{key}/file_index": 0,
                            f"videos/{key}/from_timestamp": from_ts, f"videos/{key}/to_timestamp": from_ts + T / fps}
                row |= {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
                for name, values in (("observation.state", proprio), ("action", actions)):
                    for stat, value in _stats(values).items():
                        row[f"stats/{name}/{stat}"] = value
                episodes.append(row)
                offsets[source_index] = (index, total, T)
                total += T
        for w in writers.values():
            w.close()
        if not episodes:
            raise DatasetError(f"{data_dir}: no successful episode to export (pass --include-failed to export "
                               "the failed ones)")

        state = np.stack(columns["observation.state"])
        action = np.stack(columns["action"])
        table = pa.table({
            "observation.state": pa.FixedSizeListArray.from_arrays(pa.array(state.ravel(), pa.float32()), P),
            "action": pa.FixedSizeListArray.from_arrays(pa.array(action.ravel(), pa.float32()), A),
            "image_is_fresh": pa.array(columns["image_is_fresh"], pa.bool_()),
            "success": pa.array(columns["success"], pa.bool_()),
            "timestamp": pa.array(columns["timestamp"], pa.float32()),
            "frame_index": pa.array(columns["frame_index"], pa.int64()),
            "episode_index": pa.array(columns["episode_index"], pa.int64()),
            "index": pa.array(columns["index"], pa.int64()),
            "task_index": pa.array(columns["task_index"], pa.int64()),
        })
        (tmp / "data" / "chunk-000").mkdir(parents=True)
        pq.write_table(table, tmp / DATA_PATH.format(chunk_index=0, file_index=0), compression="snappy")
        (tmp / "meta" / "episodes" / "chunk-000").mkdir(parents=True)
        pq.write_table(pa.Table.from_pylist(episodes), tmp / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
        pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks)).to_parquet(tmp / "meta" / "tasks.parquet")

        video_info = {cam: {"video.height": sizes[cam][0], "video.width": sizes[cam][1],
                            "video.codec": "h264" if codec in ("libx264", "h264") else codec,
                            "video.pix_fmt": writers[cam].stream.pix_fmt, "video.is_depth_map": False,
                            "video.fps": fps, "video.channels": 3, "has_audio": False} for cam in cameras}
        scalar = lambda dtype: {"dtype": dtype, "shape": [1], "names": None}  # noqa: E731
        features = {image_key(cam): {"dtype": "video", "shape": [*sizes[cam], 3],
                                     "names": ["height", "width", "channels"], "info": video_info[cam]}
                    for cam in cameras}
        # recorded in our simulator (an import names its source), with its proprio and action layout
        ours = "source" not in manifest and (P, A) == (len(SIM_STATE_NAMES), len(SIM_ACTION_NAMES))
        features |= {"observation.state": {"dtype": "float32", "shape": [P],
                                           "names": SIM_STATE_NAMES if ours else [f"state_{i}" for i in range(P)]},
                     "action": {"dtype": "float32", "shape": [A],
                                "names": SIM_ACTION_NAMES if ours else [f"action_{i}" for i in range(A)]},
                     "image_is_fresh": scalar("bool"), "success": scalar("bool"),
                     "timestamp": scalar("float32"), "frame_index": scalar("int64"),
                     "episode_index": scalar("int64"), "index": scalar("int64"), "task_index": scalar("int64")}
        stats = {"observation.state": _stats(state), "action": _stats(action)}
        for name in ("timestamp", "frame_index", "episode_index", "index", "task_index"):
            stats[name] = _stats(np.asarray(columns[name], np.float64)[:, None])
        stats |= {image_key(cam): img_stats[cam].result(total) for cam in cameras}

        vqa_rows = []
        if vqa is not None:
            vqa_rows = _vqa_rows(Path(vqa), data_dir, offsets, fps, kept_only=not vqa_all)
            (tmp / VQA_PATH).parent.mkdir(parents=True)
            schema = pa.schema([("index", pa.int64()), ("episode_index", pa.int64()), ("frame_index", pa.int64()),
                                ("timestamp", pa.float32()), ("query_step", pa.int64()), ("camera", pa.string()),
                                ("family", pa.string()), ("question", pa.string()), ("answer", pa.string()),
                                ("answer_type", pa.string()), ("score", pa.int64()), ("kept", pa.bool_())])
            pq.write_table(pa.Table.from_pylist(vqa_rows, schema=schema), tmp / VQA_PATH)

        source_robot = (manifest.get("source") or {}).get("robot_type")  # an imported dataset's own
        info = {"codebase_version": CODEBASE_VERSION,
                "robot_type": robot_type or source_robot or (SIM_ROBOT_TYPE if ours else "unknown"),
                "total_episodes": len(episodes), "total_frames": total, "total_tasks": len(tasks),
                "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": fps,
                "splits": {"train": f"0:{len(episodes)}"}, "data_path": DATA_PATH, "video_path": VIDEO_PATH,
                "features": features,
                "halo": {"source": str(data_dir.resolve()), "task": manifest.get("task"),
                         "preset": manifest.get("preset"),
                         "vqa": None if vqa is None else {"path": VQA_PATH, "pairs": len(vqa_rows),
                                                          "from": str(Path(vqa).resolve()),
                                                          "kept_only": not vqa_all}}}
        (tmp / "meta" / "info.json").write_text(json.dumps(info, indent=4) + "\n")
        (tmp / "meta" / "stats.json").write_text(json.dumps(stats, indent=4) + "\n")
        if out.exists():
            out.rmdir()  # empty (checked above)
        out.parent.mkdir(parents=True, exist_ok=True)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    seconds = time.perf_counter() - t0
    return {"out": str(out), "episodes": len(episodes), "frames": total, "cameras": [image_key(c) for c in cameras],
            "fps": fps, "tasks": len(tasks), "vqa_pairs": len(vqa_rows), "seconds": round(seconds, 2),
            "bytes": sum(p.stat().st_size for p in out.rglob("*") if p.is_file())}
