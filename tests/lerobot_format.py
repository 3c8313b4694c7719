"""A LeRobotDataset v3 writer and reader for the tests, written from the format's layout, independent of
halo_policy's importer and exporter (pyarrow, pandas and PyAV only).

Layout: meta/info.json, meta/stats.json, meta/tasks.parquet (task strings as the pandas index, column
task_index), meta/episodes/chunk-000/file-000.parquet (per episode: length, dataset_from/to_index,
data/*, videos/<key>/* with from/to timestamps, tasks), data/chunk-000/file-000.parquet (one row per
frame), videos/<key>/chunk-000/file-000.mp4 (episodes back to back).
"""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import numpy as np


def write_lerobot(root: Path, episodes: list[dict], fps: int = 30, truncate_video: str | None = None) -> Path:
    """episodes: [{"task": str, "state": (T, P), "action": (T, A), "images": {key: (T, H, W, 3) uint8}}]."""
    import av
    import pandas as pd
    import pyarrow as pa
    import pyarrow.parquet as pq

    root = Path(root)
    keys = list(episodes[0]["images"])
    tasks = {t: i for i, t in enumerate(dict.fromkeys(e["task"] for e in episodes))}
    rows, meta, total = [], [], 0
    containers = {}
    for k in keys:
        path = root / f"videos/{k}/chunk-000/file-000.mp4"
        path.parent.mkdir(parents=True, exist_ok=True)
        c = av.open(str(path), "w")
        s = c.add_stream("libx264", rate=fps)
        h, w = episodes[0]["images"][k].shape[1:3]
        s.height, s.width, s.pix_fmt = h, w, "yuv420p"
        s.options = {"crf": "10", "g": "2"}
        containers[k] = [c, s, 0, path]
    for e_idx, e in enumerate(episodes):
        T = len(e["action"])
        m = {"episode_index": e_idx, "tasks": [e["task"]], "length": T, "data/chunk_index": 0, "data/file_index": 0,
             "dataset_from_index": total, "dataset_to_index": total + T}
        for k in keys:
            c, s, n, _ = containers[k]
            m |= {f"videos/{k}/chunk_index": 0, f"videos/{k}/file_index": 0,
                  f"videos/{k}/from_timestamp": n / fps, f"videos/{k}/to_timestamp": (n + T) / fps}
            for img in e["images"][k]:
                f = av.VideoFrame.from_ndarray(img, format="rgb24")
                f.pts, f.time_base = containers[k][2], Fraction(1, fps)
                for p in s.encode(f):
                    c.mux(p)
                containers[k][2] += 1
        meta.append(m | {"meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0})
        for t in range(T):
            rows.append({"observation.state": e["state"][t].astype(np.float32).tolist(),
                         "action": e["action"][t].astype(np.float32).tolist(), "timestamp": t / fps,
                         "frame_index": t, "episode_index": e_idx, "index": total + t, "task_index": tasks[e["task"]]})
        total += T
    for c, s, _, path in containers.values():
        for p in s.encode():
            c.mux(p)
        c.close()
    if truncate_video:
        path = containers[truncate_video][3]
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    (root / "data/chunk-000").mkdir(parents=True, exist_ok=True)
    P, A = episodes[0]["state"].shape[1], episodes[0]["action"].shape[1]
    table = pa.Table.from_pylist(rows, schema=pa.schema([
        ("observation.state", pa.list_(pa.float32(), P)), ("action", pa.list_(pa.float32(), A)),
        ("timestamp", pa.float32()), ("frame_index", pa.int64()), ("episode_index", pa.int64()),
        ("index", pa.int64()), ("task_index", pa.int64())]))
    pq.write_table(table, root / "data/chunk-000/file-000.parquet")
    (root / "meta/episodes/chunk-000").mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.Table.from_pylist(meta), root / "meta/episodes/chunk-000/file-000.parquet")
    pd.DataFrame({"task_index": list(tasks.values())}, index=list(tasks)).to_parquet(root / "meta/tasks.parquet")
    h, w = episodes[0]["images"][keys[0]].shape[1:3]
    features = {k: {"dtype": "video", "shape": [h, w, 3], "names": ["height", "width", "channels"]} for k in keys}
    features |= {"observation.state": {"dtype": "float32", "shape": [P], "names": None},
                 "action": {"dtype": "float32", "shape": [A], "names": None},
                 **{n: {"dtype": d, "shape": [1], "names": None} for n, d in (
                     ("timestamp", "float32"), ("frame_index", "int64"), ("episode_index", "int64"),
                     ("index", "int64"), ("task_index", "int64"))}}
    info = {"codebase_version": "v3.0", "robot_type": "so100", "total_episodes": len(episodes), "total_frames": total,
            "total_tasks": len(tasks), "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{len(episodes)}"},
            "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
            "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
            "features": features}
    (root / "meta/info.json").write_text(json.dumps(info, indent=2))
    (root / "meta/stats.json").write_text("{}")
    return root


class LeRobotReader:
    """Frames by (episode, frame index) the way LeRobotDataset resolves them: the row's timestamp plus the
    episode's videos/<key>/from_timestamp, the nearest decoded frame (within tolerance)."""

    def __init__(self, root: Path) -> None:
        import pandas as pd
        import pyarrow.parquet as pq

        self.root = Path(root)
        self.info = json.loads((self.root / "meta/info.json").read_text())
        self.stats = json.loads((self.root / "meta/stats.json").read_text())
        tasks = pd.read_parquet(self.root / "meta/tasks.parquet")
        self.tasks = {int(i): str(t) for t, i in zip(tasks.index, tasks["task_index"])}
        eps = pq.read_table(self.root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
        self.episodes = {int(e["episode_index"]): e for e in eps}
        self.data = pq.read_table(self.root / self.info["data_path"].format(chunk_index=0, file_index=0)).to_pylist()
        self.fps = float(self.info["fps"])
        self.video_keys = [k for k, f in self.info["features"].items() if f["dtype"] == "video"]

    def __len__(self) -> int:
        return len(self.data)

    def frames(self, key: str, episode: int, frame_indices: list[int]) -> np.ndarray:
        import av

        ep = self.episodes[episode]
        path = self.root / self.info["video_path"].format(video_key=key, chunk_index=ep[f"videos/{key}/chunk_index"],
                                                          file_index=ep[f"videos/{key}/file_index"])
        wanted = [ep[f"videos/{key}/from_timestamp"] + i / self.fps for i in frame_indices]
        decoded = {}
        with av.open(str(path)) as c:
            s = c.streams.video[0]
            for f in c.decode(s):
                decoded[round(float(f.pts * s.time_base), 4)] = f.to_ndarray(format="rgb24")
        times = np.array(sorted(decoded))
        out = []
        for w in wanted:
            j = int(np.argmin(np.abs(times - w)))
            assert abs(times[j] - w) < 0.5 / self.fps, f"no frame at {w:.3f} s in {path}"
            out.append(decoded[times[j]])
        return np.stack(out)
