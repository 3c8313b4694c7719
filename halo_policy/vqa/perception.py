"""Stage (i) on real data: a perception plug-in stands in for the simulator's privileged annotations.

A :class:`Perception` is what a detector or a VLM implements:

- ``detect(frames, camera)``: for a batch of one camera's frames (N, H, W, 3) uint8, the objects seen
  in each, as :class:`Detection` (a name that stays the same across frames, a pixel box);
- ``events(frames, frame_steps, instruction)``: the episode's task events as
  :class:`~halo_policy.vqa.describe.EventMark` (a name and the control step it happened at);
- ``config()``: what shaped the output (recorded in the question file's header).

:class:`PerceptionDescriber` turns a plug-in into the :class:`~halo_policy.vqa.describe.Describer` that
``halo vqa`` runs; everything after stage (i) is unchanged. Implementations here:

- :class:`OpenAIVisionPerception` (``--perception openai``): a vision model behind any
  OpenAI-compatible chat endpoint; each frame is sent as a PNG image, replies are strict JSON,
  requests are cached on disk like the question writer's;
- the simulator's :class:`~halo_policy.vqa.describe.AnnotationDescriber` (the default on recorded data).

``--perception module.path:Class`` or ``--perception path/to/file.py:Class`` loads your own (options
from ``--perception-option KEY=VALUE`` are passed to its constructor); docs/import_export.md shows one
around an installed detector.
"""

from __future__ import annotations

import base64
import importlib
import importlib.util
import io
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from halo_policy.data.store import DatasetStore, EpisodeReader
from halo_policy.vqa.describe import AnnotationDescriber, Describer, EpisodeDescription, EventMark
from halo_policy.vqa.io import VQAError


@dataclass(frozen=True)
class Detection:
    name: str  # stable across frames: "cup", "cup1", "red block"
    box: tuple[int, int, int, int]  # (x0, y0, x1, y1) pixels, x0 < x1, y0 < y1
    score: float = 1.0


@runtime_checkable
class Perception(Protocol):
    name: str

    def detect(self, frames: np.ndarray, camera: str) -> list[list[Detection]]:
        """One list of detections per frame of ``frames`` (N, H, W, 3) uint8 from ``camera``."""
        ...

    def events(self, frames: dict[str, np.ndarray], frame_steps: np.ndarray, instruction: str) -> list[EventMark]:
        """The episode's task events (name, control step), from its frames per camera and their steps."""
        ...

    def config(self) -> dict: ...


class PerceptionDescriber:
    """A :class:`Perception` as stage (i): detections become the boxes/visibility arrays, events the event log."""

    def __init__(self, perception: Perception, min_score: float = 0.0, batch: int = 64) -> None:
        self.perception, self.min_score, self.batch = perception, float(min_score), int(batch)
        self.name = f"perception:{perception.name}"

    def config(self) -> dict:
        return {"describer": self.name, "min_score": self.min_score, "perception": self.perception.config()}

    def describe(self, reader: EpisodeReader, episode: int) -> EpisodeDescription:
        F, cams = reader.num_frames, list(reader.cameras)
        if hasattr(self.perception, "instruction"):  # prompts that quote the task (OpenAIVisionPerception)
            self.perception.instruction = reader.instruction
        found: list[dict[tuple[int, str], Detection]] = [dict() for _ in range(F)]  # (camera, name) per frame
        order: dict[str, None] = {}
        frames_by_cam = {}
        for c, cam in enumerate(cams):
            frames = reader.frames(cam)
            frames_by_cam[cam] = frames[()]
            H, W = frames.shape[1:3]
            for start in range(0, F, self.batch):
                chunk = frames_by_cam[cam][start:start + self.batch]
                per_frame = self.perception.detect(chunk, cam)
                if len(per_frame) != len(chunk):
                    raise VQAError(f"perception {self.perception.name!r} returned {len(per_frame)} detection lists "
                                   f"for {len(chunk)} frames ({reader.path}, camera {cam})")
                for i, dets in enumerate(per_frame):
                    for d in dets:
                        if d.score < self.min_score:
                            continue
                        x0, y0, x1, y1 = (int(round(v)) for v in d.box)
                        x0, x1 = max(0, min(x0, x1)), min(W - 1, max(x0, x1))
                        y0, y1 = max(0, min(y0, y1)), min(H - 1, max(y0, y1))
                        if x1 <= x0 or y1 <= y0:
                            continue
                        key = (c, str(d.name))
                        best = found[start + i].get(key)
                        if best is None or d.score > best.score:  # one box per name and camera
                            found[start + i][key] = Detection(str(d.name), (x0, y0, x1, y1), d.score)
                        order.setdefault(str(d.name))
        names = list(order)
        if not names:
            raise VQAError(f"{reader.path}: perception {self.perception.name!r} found no object in any frame; "
                           "nothing to ask about")
        index = {n: o for o, n in enumerate(names)}
        boxes = np.full((F, len(cams), len(names), 4), -1, np.int32)
        visible = np.zeros((F, len(cams), len(names)), bool)
        for f, dets in enumerate(found):
            for (c, name), d in dets.items():
                boxes[f, c, index[name]] = d.box
                visible[f, c, index[name]] = True
        steps = reader.read("frame_steps").astype(np.int64)
        events = sorted(self.perception.events(frames_by_cam, steps, reader.instruction), key=lambda e: e.step)
        return EpisodeDescription(episode=episode, task=reader.task, instruction=reader.instruction, cameras=cams,
                                  object_names=names, frame_steps=steps, boxes=boxes, visible=visible,
                                  events=[EventMark(str(e.name), int(e.step)) for e in events])


# ----------------------------------------------------------------------------- OpenAI-compatible vision


def png_data_url(image: np.ndarray) -> str:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(image)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


DETECT_PROMPT = (
    "You are an object detector for robot-manipulation video. The image is one frame ({w}x{h} pixels) from "
    "the {camera} camera. Task: \"{instruction}\". List every task-relevant object you see with a pixel box "
    "(x0, y0, x1, y1; origin top left). Give objects short lowercase names and keep the same name for the "
    "same object in every frame{known}. Reply with JSON only: "
    "{{\"objects\": [{{\"name\": \"red block\", \"box\": [x0, y0, x1, y1]}}]}} ({{\"objects\": []}} if none).")
EVENTS_PROMPT = (
    "These {n} images are frames of one robot episode in time order (camera {camera}); each is preceded by its "
    "label \"frame i (step s)\". Task: \"{instruction}\". List the task events that happen (an object picked up "
    "or put down, a button pressed, a container opened, ...) with the label of the first frame that shows each "
    "one. Reply with JSON only: {{\"events\": [{{\"name\": \"picked up red block\", \"frame\": i}}]}} "
    "({{\"events\": []}} if none).")


def parse_objects(text: str, width: int, height: int) -> list[Detection]:
    from halo_policy.vqa.openai_backend import MalformedReply

    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MalformedReply(f"not JSON ({exc.msg})") from exc
    if not isinstance(obj, dict) or not isinstance(obj.get("objects"), list):
        raise MalformedReply('no "objects" list in the JSON object')
    out = []
    for o in obj["objects"]:
        box = o.get("box") if isinstance(o, dict) else None
        if not isinstance(o, dict) or not isinstance(o.get("name"), str) or not o["name"].strip() \
                or not isinstance(box, list) or len(box) != 4 or not all(isinstance(v, (int, float)) for v in box):
            raise MalformedReply('every object needs a "name" string and a "box" of 4 numbers')
        x0, y0, x1, y1 = (float(v) for v in box)
        if max(x0, x1) <= 1.0 and max(y0, y1) <= 1.0 and (width > 2 or height > 2):  # normalised coordinates
            x0, x1, y0, y1 = x0 * width, x1 * width, y0 * height, y1 * height
        out.append(Detection(o["name"].strip().lower(), (int(x0), int(y0), int(x1), int(y1)),
                             float(o.get("score", 1.0)) if isinstance(o.get("score", 1.0), (int, float)) else 1.0))
    return out


def parse_events(text: str, n_frames: int) -> list[tuple[str, int]]:
    from halo_policy.vqa.openai_backend import MalformedReply

    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MalformedReply(f"not JSON ({exc.msg})") from exc
    if not isinstance(obj, dict) or not isinstance(obj.get("events"), list):
        raise MalformedReply('no "events" list in the JSON object')
    out = []
    for e in obj["events"]:
        if not isinstance(e, dict) or not isinstance(e.get("name"), str) or type(e.get("frame")) is not int \
                or not 0 <= e["frame"] < n_frames:
            raise MalformedReply(f'every event needs a "name" string and a "frame" integer in [0, {n_frames})')
        out.append((e["name"].strip().lower(), e["frame"]))
    return out


class OpenAIVisionPerception:
    """A VLM over an OpenAI-compatible chat endpoint: one request per frame and camera for the boxes, one per
    episode (``event_frames`` keyframes of the first camera) for the events. Cached on disk by request."""

    name = "openai"

    def __init__(self, model: str = "gpt-4o", base_url: str | None = None, api_key_env: str = "OPENAI_API_KEY",
                 cache_dir: str | Path = ".perception_cache", max_tokens: int = 512, event_frames: int = 8,
                 objects: str | list[str] | None = None, max_attempts: int = 2, timeout_s: float = 120.0) -> None:
        from halo_policy.vqa.openai_backend import CachedChat, LLMConfig

        self.cfg = LLMConfig(model=model, base_url=base_url, api_key_env=api_key_env, max_tokens=int(max_tokens),
                             max_attempts=int(max_attempts), timeout_s=float(timeout_s), response_format="json_object")
        self.chat = CachedChat(self.cfg, Path(cache_dir))
        self.event_frames = int(event_frames)
        self.objects = [s.strip() for s in objects.split(",")] if isinstance(objects, str) else list(objects or [])
        self.instruction = ""
        self.malformed = 0

    def config(self) -> dict:
        return {"perception": self.name, "model": self.cfg.model, "base_url": self.cfg.base_url,
                "event_frames": self.event_frames, "objects": self.objects}

    def _ask(self, content: list[dict], parse):
        from halo_policy.vqa.openai_backend import MalformedReply

        messages: list[dict] = [{"role": "user", "content": content}]
        error = ""
        for _ in range(self.cfg.max_attempts):
            reply = self.chat.complete(self.chat.request_body(self.cfg.model, messages, {}))
            try:
                return parse(reply)
            except MalformedReply as exc:
                error = str(exc)
                messages = messages + [{"role": "assistant", "content": reply},
                                       {"role": "user", "content": f"That reply was not usable: {error}. Reply "
                                                                   "again with the JSON object only."}]
        self.malformed += 1
        return None

    def detect(self, frames: np.ndarray, camera: str) -> list[list[Detection]]:
        out = []
        known: dict[str, None] = dict.fromkeys(self.objects)
        for image in frames:
            h, w = image.shape[:2]
            names = f" (names used so far: {', '.join(known)})" if known else ""
            prompt = DETECT_PROMPT.format(w=w, h=h, camera=camera, instruction=self.instruction, known=names)
            content = [{"type": "text", "text": prompt},
                       {"type": "image_url", "image_url": {"url": png_data_url(image)}}]
            dets = self._ask(content, lambda text: parse_objects(text, w, h)) or []
            known.update(dict.fromkeys(d.name for d in dets))
            out.append(dets)
        return out

    def events(self, frames: dict[str, np.ndarray], frame_steps: np.ndarray, instruction: str) -> list[EventMark]:
        camera = next(iter(frames))
        F = len(frame_steps)
        picks = sorted(set(np.linspace(0, F - 1, min(self.event_frames, F)).round().astype(int).tolist()))
        content: list[dict] = [{"type": "text", "text": EVENTS_PROMPT.format(n=len(picks), camera=camera,
                                                                             instruction=instruction)}]
        for f in picks:
            content += [{"type": "text", "text": f"frame {f} (step {int(frame_steps[f])})"},
                        {"type": "image_url", "image_url": {"url": png_data_url(frames[camera][f])}}]
        found = self._ask(content, lambda text: parse_events(text, F)) or []
        return [EventMark(name.replace(" ", "_"), int(frame_steps[f])) for name, f in found]


# ----------------------------------------------------------------------------- choosing stage (i)


def load_perception(spec: str, options: dict[str, Any] | None = None, defaults: dict[str, Any] | None = None
                    ) -> Perception:
    """``openai`` or ``module.path:Class`` or ``file.py:Class``, built with ``options`` (``defaults`` fill in
    what the openai plug-in shares with the question writer: model, base_url, api_key_env, cache_dir)."""
    options = dict(options or {})
    if spec == "openai":
        return OpenAIVisionPerception(**({k: v for k, v in (defaults or {}).items() if v is not None} | options))
    target, sep, cls_name = spec.rpartition(":")
    if not sep or not target or not cls_name:
        raise VQAError(f"--perception must be 'openai', 'module.path:Class' or 'file.py:Class', got {spec!r}")
    try:
        if target.endswith(".py"):
            path = Path(target)
            if not path.is_file():
                raise VQAError(f"--perception: no file {path}")
            mod_spec = importlib.util.spec_from_file_location(f"halo_perception_{path.stem}", path)
            module = importlib.util.module_from_spec(mod_spec)
            mod_spec.loader.exec_module(module)  # type: ignore[union-attr]
        else:
            module = importlib.import_module(target)
    except ImportError as exc:
        raise VQAError(f"--perception {spec}: cannot import {target!r}: {exc}") from exc
    cls = getattr(module, cls_name, None)
    if cls is None:
        raise VQAError(f"--perception {spec}: {target!r} has no {cls_name!r}")
    try:
        plugin = cls(**options)
    except TypeError as exc:
        raise VQAError(f"--perception {spec}: cannot build it with options {options}: {exc}") from exc
    missing = [m for m in ("detect", "events", "config") if not callable(getattr(plugin, m, None))]
    if missing or not isinstance(getattr(plugin, "name", None), str):
        raise VQAError(f"--perception {spec}: {cls_name} does not implement the Perception interface "
                       f"(missing {', '.join(missing) or 'a name attribute'}; see halo_policy/vqa/perception.py)")
    return plugin


def has_annotations(data_dir: str | Path) -> bool:
    """False for imported datasets (``dataset.json`` says ``annotations: false``), True for recorded ones."""
    return bool(DatasetStore(data_dir).read_manifest().get("annotations", True))


def resolve_describer(data_dir: str | Path, perception: str | None = None,
                      options: dict[str, Any] | None = None, defaults: dict[str, Any] | None = None) -> Describer:
    """Stage (i) for ``halo vqa``: the configured plug-in, else the simulator's annotations where the data has
    them; imported data without a plug-in is refused with what to configure."""
    if perception:
        return PerceptionDescriber(load_perception(perception, options, defaults))
    if not has_annotations(data_dir):
        manifest = DatasetStore(data_dir).read_manifest()
        origin = manifest.get("source_format") or (manifest.get("source") or {}).get("format") or "another format"
        raise VQAError(
            f"{data_dir} was imported from {origin} and has no privileged annotations (object boxes, events), so "
            "stage 1 of `halo vqa` needs a perception plug-in and none is configured: pass --perception openai "
            "(a vision model over an OpenAI-compatible endpoint; --model, --base-url) or --perception "
            "module.path:Class for your own detector (docs/import_export.md, 'Perception plug-ins')")
    return AnnotationDescriber()
