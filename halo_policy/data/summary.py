"""Dataset statistics and integrity checks, from attributes and shapes (pixels are not read)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from halo_policy.data.store import (
    DatasetError,
    DatasetStore,
    EpisodeReader,
    open_episode,
)


def _rate(flags: list[bool]) -> float | None:
    return float(np.mean(flags)) if flags else None


def dataset_summary(directory: str | os.PathLike[str]) -> dict[str, Any]:
    """Counts, lengths, success rates and sizes of a dataset directory.

    Unreadable episode files are skipped and listed under ``bad_files``
    (run :func:`validate_dataset` for the reasons).
    """
    store = DatasetStore(directory)
    try:
        manifest = store.read_manifest()
    except DatasetError:
        manifest = {}
    lengths: list[int] = []
    frames = 0
    expert: list[bool] = []
    reactive: list[bool] = []
    tasks: set[str] = set()
    presets: set[str] = set()
    image_shapes: dict[str, list[int]] = {}
    bad_files: list[str] = []
    nbytes = 0
    for path in store.episode_paths():
        nbytes += path.stat().st_size
        try:
            with open_episode(path) as ep:
                lengths.append(ep.num_steps)
                frames += ep.num_frames
                (reactive if ep.reactive else expert).append(ep.success)
                tasks.add(ep.task)
                presets.add(ep.preset)
                for cam in ep.cameras:
                    image_shapes.setdefault(cam, list(ep.image_shape(cam)))
        except (DatasetError, OSError, KeyError, ValueError):
            bad_files.append(str(path))
    if store.manifest_path.exists():
        nbytes += store.manifest_path.stat().st_size

    reactive_rate = _rate(reactive)
    reactive_source = "episodes" if reactive else None
    if reactive_rate is None and manifest.get("reactive_success_rate") is not None:
        reactive_rate = float(manifest["reactive_success_rate"])
        reactive_source = "manifest"
    return {
        "directory": str(store.directory),
        "task": manifest.get("task") or ", ".join(sorted(tasks)) or None,
        "preset": manifest.get("preset") or ", ".join(sorted(presets)) or None,
        "episodes": len(lengths),
        "total_steps": int(sum(lengths)),
        "total_frames": int(frames),
        "mean_episode_length": float(np.mean(lengths)) if lengths else None,
        "min_episode_length": min(lengths) if lengths else None,
        "max_episode_length": max(lengths) if lengths else None,
        "expert_episodes": len(expert),
        "expert_success_rate": _rate(expert),
        "reactive_episodes": len(reactive),
        "reactive_success_rate": reactive_rate,
        "reactive_success_source": reactive_source,
        "image_shapes": image_shapes,
        "bytes_on_disk": int(nbytes),
        "bad_files": bad_files,
        "partial_files": len(store.partial_paths()),
    }


def _human_bytes(n: int) -> str:
    size = float(n)
    for unit in ("B", "KiB", "MiB", "GiB"):
        if size < 1024 or unit == "GiB":
            return f"{size:.0f} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1024
    raise AssertionError("unreachable")


def _pct(rate: float | None) -> str:
    return "-" if rate is None else f"{100 * rate:.1f}%"


def format_summary(summary: dict[str, Any]) -> str:
    """A two-column, aligned table of :func:`dataset_summary`'s result."""
    def num(v: Any, fmt: str = "{}") -> str:
        return "-" if v is None else fmt.format(v)

    reactive = _pct(summary["reactive_success_rate"])
    if summary.get("reactive_success_source") == "manifest":
        reactive += " (from dataset.json)"
    elif summary["reactive_episodes"]:
        reactive += f" ({summary['reactive_episodes']} episodes)"
    rows = [
        ("directory", summary["directory"]),
        ("task", num(summary["task"])),
        ("preset", num(summary["preset"])),
        ("episodes", str(summary["episodes"])),
        ("total steps", str(summary["total_steps"])),
        ("total frames", str(summary["total_frames"])),
        ("episode length", "mean {} / min {} / max {}".format(
            num(summary["mean_episode_length"], "{:.1f}"),
            num(summary["min_episode_length"]),
            num(summary["max_episode_length"]),
        )),
        ("expert success", f"{_pct(summary['expert_success_rate'])} ({summary['expert_episodes']} episodes)"),
        ("reactive success", reactive),
    ]
    for cam, shape in summary["image_shapes"].items():
        rows.append((f"camera {cam}", "x".join(str(s) for s in shape)))
    rows.append(("size on disk", _human_bytes(summary["bytes_on_disk"])))
    if summary["bad_files"]:
        rows.append(("unreadable files", f"{len(summary['bad_files'])} (run validation for details)"))
    if summary["partial_files"]:
        rows.append(("partial writes", f"{summary['partial_files']} leftover .tmp file(s)"))
    width = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{width}}  {v}" for k, v in rows)


# ----------------------------------------------------------------------------- validation


@dataclass(frozen=True)
class Problem:
    path: Path
    issue: str
    severity: str = "error"  # "error": data unusable or inconsistent; "warning": harmless but odd

    def __str__(self) -> str:
        return f"{self.severity}: {self.path}: {self.issue}"


def _check_reader(ep: EpisodeReader, manifest: dict[str, Any], check_data: bool) -> list[Problem]:
    path = ep.path
    out: list[Problem] = []
    try:
        ep.shape_view().validate()
    except (ValueError, KeyError) as exc:
        out.append(Problem(path, str(exc)))
    for name, ndim in (("actions", 2), ("frame_steps", 1)):
        shape = ep.array(name).shape
        if len(shape) != ndim:
            out.append(Problem(path, f"dataset {name!r} has shape {shape}, expected {ndim} dimensions"))
    for key, value in (("task", ep.task), ("preset", ep.preset)):
        if key in manifest and manifest[key] != value:
            out.append(Problem(path, f"{key} is {value!r} but dataset.json says {manifest[key]!r}"))
    if out:
        return out  # value checks below assume consistent shapes

    T = ep.num_steps
    steps = ep.read("frame_steps")
    if steps.size and (steps.min() < 0 or steps.max() > T or np.any(np.diff(steps) < 0)):
        out.append(Problem(path, f"frame_steps must be non-decreasing within [0, {T}], got {steps.tolist()}"))
    try:
        events = ep.events
        ep.hidden, ep.meta
    except DatasetError as exc:
        return out + [Problem(path, str(exc).removeprefix(f"{path}: "))]
    ok = isinstance(events, list) and all(isinstance(e, dict) for e in events)
    event_steps = [e.get("step") for e in events] if ok else []
    if not ok or any(not isinstance(s, int) for s in event_steps):
        out.append(Problem(path, "events must be a list of {'name': str, 'step': int}"))
    elif event_steps != sorted(event_steps):
        out.append(Problem(path, f"events are not in step order: {event_steps}"))
    if not 0 <= ep.decision_step <= T:
        out.append(Problem(path, f"decision_step {ep.decision_step} is outside [0, {T}]", "warning"))
    if check_data:
        names = [f"frames/{cam}" for cam in ep.cameras] + ["proprio", "actions", "gripper",
                                                            "object_positions", "object_boxes",
                                                            "object_pixels", "cue_visible"]
        for name in names:
            try:
                values = ep.read(name)
            except DatasetError as exc:
                out.append(Problem(path, str(exc).removeprefix(f"{path}: ")))
                continue
            # training refuses these (imported data may leave the gripper or object positions NaN: unknown)
            if name in ("proprio", "actions") and not np.all(np.isfinite(values)):
                out.append(Problem(path, f"{name} holds NaN or infinite values"))
    return out


def validate_dataset(directory: str | os.PathLike[str], check_data: bool = False) -> list[Problem]:
    """Every problem found in a dataset directory, one per file and issue; never raises on bad data.

    ``check_data=True`` also decompresses every dataset, which finds corrupted chunks that
    opening a file does not (slower: reads all pixels).
    """
    store = DatasetStore(directory)
    if not store.directory.is_dir():
        return [Problem(store.directory, "dataset directory does not exist")]
    problems: list[Problem] = []
    try:
        manifest = store.read_manifest()
    except DatasetError as exc:
        problems.append(Problem(store.manifest_path, str(exc).removeprefix(f"{store.manifest_path}: ")))
        manifest = {}
    if not store.manifest_path.exists():
        problems.append(Problem(store.manifest_path, "no dataset.json manifest", "warning"))

    paths = store.episode_paths()
    if not paths:
        problems.append(Problem(store.episodes_dir, "no episode files"))
    for path in paths:
        try:
            with open_episode(path) as ep:
                problems.extend(_check_reader(ep, manifest, check_data))
        except DatasetError as exc:
            problems.append(Problem(path, str(exc).removeprefix(f"{path}: ")))
        except Exception as exc:  # noqa: BLE001 - a validator must report, not crash
            problems.append(Problem(path, f"unexpected error while checking: {type(exc).__name__}: {exc}"))

    indices = store.existing_indices()
    if indices:
        missing = sorted(set(range(indices[-1] + 1)) - set(indices))
        if missing:
            shown = ", ".join(str(i) for i in missing[:20]) + (" ..." if len(missing) > 20 else "")
            problems.append(Problem(store.episodes_dir, f"missing episode indices: {shown}"))
    for tmp in store.partial_paths():
        problems.append(Problem(tmp, "leftover partial write (interrupted run); DatasetStore.clean_partial() removes it",
                                "warning"))
    return problems


def format_problems(problems: list[Problem]) -> str:
    if not problems:
        return "no problems found"
    errors = sum(p.severity == "error" for p in problems)
    lines = [str(p) for p in problems]
    lines.append(f"{errors} error(s), {len(problems) - errors} warning(s)")
    return "\n".join(lines)
