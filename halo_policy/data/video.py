"""MP4 previews of episodes: all cameras side by side, nearest-neighbour upscaled."""

from __future__ import annotations

import math
import os
from collections.abc import Iterator, Sequence
from pathlib import Path

import numpy as np

from halo_policy.data.episode import Episode
from halo_policy.data.store import EpisodeReader

MIN_VIDEO_WIDTH = 256


def video_scale(widths: Sequence[int], min_width: int = MIN_VIDEO_WIDTH) -> int:
    """Smallest integer factor making the side-by-side strip at least ``min_width`` wide."""
    total = sum(widths)
    if total <= 0:
        raise ValueError(f"image widths must be positive, got {list(widths)}")
    return max(1, math.ceil(min_width / total))


def _even(n: int) -> int:
    return n + (n % 2)


def _composite(images: Sequence[np.ndarray], scale: int, height: int, width: int) -> np.ndarray:
    """Upscale each camera image, place them left to right, pad to (height, width) with black."""
    out = np.zeros((height, width, 3), dtype=np.uint8)
    x = 0
    for img in images:
        big = np.repeat(np.repeat(img, scale, axis=0), scale, axis=1)
        out[: big.shape[0], x : x + big.shape[1]] = big
        x += big.shape[1]
    return out


def _frame_sources(source: Episode | EpisodeReader, cameras: Sequence[str]) -> tuple[int, list]:
    if isinstance(source, EpisodeReader):
        return source.num_frames, [source.frames(cam) for cam in cameras]
    return source.num_frames, [np.asarray(source.frames[cam]) for cam in cameras]


def iter_video_frames(
    source: Episode | EpisodeReader, cameras: Sequence[str] | None = None, min_width: int = MIN_VIDEO_WIDTH
) -> Iterator[np.ndarray]:
    """Composited (H, W, 3) uint8 frames, H and W even; a reader is read one frame at a time."""
    cameras = list(cameras if cameras is not None else source.cameras)
    missing = [c for c in cameras if c not in source.cameras]
    if missing or not cameras:
        raise ValueError(f"cameras {missing or cameras} not in episode cameras {source.cameras}")
    num_frames, arrays = _frame_sources(source, cameras)
    shapes = [a.shape[1:3] for a in arrays]
    scale = video_scale([w for _, w in shapes], min_width)
    height = _even(max(h for h, _ in shapes) * scale)
    width = _even(sum(w for _, w in shapes) * scale)
    for i in range(num_frames):
        yield _composite([a[i] for a in arrays], scale, height, width)


def write_episode_video(
    source: Episode | EpisodeReader,
    path: str | os.PathLike[str],
    fps: float = 10,
    cameras: Sequence[str] | None = None,
) -> Path:
    """Write an H.264 (yuv420p) MP4 of the episode's frames to ``path`` atomically; return the path."""
    import imageio.v2 as imageio  # only video needs ffmpeg; keep `import halo_policy.data` light

    path = Path(path)
    if source.num_frames == 0:
        raise ValueError(f"cannot write {path}: episode has no frames")
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temp name keeps the .mp4 suffix because ffmpeg picks the container from it.
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix or '.mp4'}")
    try:
        writer = imageio.get_writer(
            tmp, format="FFMPEG", mode="I", fps=fps, codec="libx264", pixelformat="yuv420p",
            macro_block_size=1,  # sizes are already even; stop imageio from resizing
        )
        try:
            for frame in iter_video_frames(source, cameras):
                writer.append_data(frame)
        finally:
            writer.close()
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return path
