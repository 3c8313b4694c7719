"""Stages (ii) and (iii) through an OpenAI-compatible chat-completions server (gpt-4o-mini, gpt-4o, local).

Every request is cached on disk under the SHA-256 of its body (server address, model, messages,
sampling settings, response format; never the API key), so a rerun replays the cache and sends
nothing. A reply that does not parse is retried a bounded number of times with a note on what was
wrong (a new request, cached in turn); after that it is recorded in the run summary and skipped.
Server errors (unreachable, refused key, unknown model) stop the run with one clear message; what
was cached until then is kept.

Two pipelines (``LLMConfig.pipeline``): ``stagewise``, the paper's (the describer's text, a few query
frames per request, then the judge), and ``single_prompt``, the paper's baseline: one request per
episode hands the model the whole raw trajectory (per-frame proprioception, actions, object positions
and boxes as compact text; optionally the frames as images) with every query frame, and its pairs are
not judged.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from concurrent.futures import FIRST_EXCEPTION, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from halo_policy.vqa.describe import EpisodeDescription
from halo_policy.vqa.families import NA
from halo_policy.data.store import DatasetStore, write_json
from halo_policy.vqa.io import VQAError, VQARecord
from halo_policy.vqa.judge import KEEP_SCORE
from halo_policy.vqa.prompts import (
    generation_messages, generation_schema, judge_messages, judge_schema, raw_trajectory, single_prompt_messages,
)
from halo_policy.vqa.tasks import TaskProfile

RESPONSE_FORMATS = ("json_object", "json_schema", "none")
PIPELINES = ("stagewise", "single_prompt")
FAMILY_WORDS = {"count": "counting", "how many": "counting", "locat": "location", "box": "location",
                "time": "time_frame", "when": "time_frame", "event": "events", "relation": "relation",
                "left": "relation", "right": "relation", "nearest": "relation"}


@dataclass
class LLMConfig:
    model: str = "gpt-4o-mini"
    judge_model: str | None = None  # defaults to ``model``; the paper judged with gpt-4o
    base_url: str | None = None  # None: the OpenAI service; e.g. http://127.0.0.1:8080/v1 for a local server
    api_key_env: str = "OPENAI_API_KEY"
    max_tokens: int = 1024
    temperature: float = 0.0
    frames_per_request: int = 8
    context_frames: int | None = None  # per-frame lines shown: None = all up to the last query frame
    concurrency: int = 4
    max_attempts: int = 2  # per request: the first try plus bounded retries on a malformed reply
    timeout_s: float = 120.0
    client_retries: int = 1  # the client's own retries on connection errors and 5xx
    response_format: str = "json_object"
    cache_dir: Path | None = None
    pipeline: str = "stagewise"  # or "single_prompt": the whole raw trajectory in one request per episode
    images: bool = False  # single_prompt: attach every frame of every camera as an image (vision endpoints)

    def __post_init__(self):
        for name in ("max_tokens", "frames_per_request", "concurrency", "max_attempts"):
            if getattr(self, name) < 1:
                raise ValueError(f"LLMConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.context_frames is not None and self.context_frames < 1:
            raise ValueError(f"LLMConfig.context_frames must be >= 1 or None, got {self.context_frames}")
        if self.response_format not in RESPONSE_FORMATS:
            raise ValueError(f"LLMConfig.response_format must be one of {', '.join(RESPONSE_FORMATS)}, "
                             f"got {self.response_format!r}")
        if self.pipeline not in PIPELINES:
            raise ValueError(f"LLMConfig.pipeline must be one of {', '.join(PIPELINES)}, got {self.pipeline!r}")
        if self.images and self.pipeline != "single_prompt":
            raise ValueError("LLMConfig.images needs pipeline='single_prompt' (the stage-wise pipeline sends text)")

    def header(self) -> dict[str, Any]:
        return {"model": self.model, "judge_model": self.judge_model or self.model, "base_url": self.base_url,
                "max_tokens": self.max_tokens, "temperature": self.temperature,
                "frames_per_request": self.frames_per_request, "context_frames": self.context_frames,
                "response_format": self.response_format, "pipeline": self.pipeline, "images": self.images}


class MalformedReply(ValueError):
    pass


@dataclass
class Stats:
    requests: int = 0  # sent to the server
    cache_hits: int = 0
    prompt_tokens: int = 0  # of the requests sent
    completion_tokens: int = 0
    cached_prompt_tokens: int = 0  # what the cache hits had cost when they were sent
    cached_completion_tokens: int = 0
    malformed: list[dict] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def as_dict(self) -> dict[str, Any]:
        return {"requests": self.requests, "cache_hits": self.cache_hits, "prompt_tokens": self.prompt_tokens,
                "completion_tokens": self.completion_tokens, "cached_prompt_tokens": self.cached_prompt_tokens,
                "cached_completion_tokens": self.cached_completion_tokens, "malformed_replies": len(self.malformed)}


class CachedChat:
    """Chat completions with an on-disk cache keyed by the request's hash; maps server errors to VQAError."""

    def __init__(self, cfg: LLMConfig, cache_dir: Path) -> None:
        try:
            import openai
        except ImportError as exc:
            raise VQAError("the openai backend needs the `openai` package: pip install openai") from exc
        self.openai, self.cfg, self.stats = openai, cfg, Stats()
        key = os.environ.get(cfg.api_key_env)
        if not key and cfg.base_url is None:
            raise VQAError(f"no API key: set {cfg.api_key_env}, or pass --base-url for a local server")
        self.where = cfg.base_url or "the OpenAI API"
        self.client = openai.OpenAI(base_url=cfg.base_url, api_key=key or "none", timeout=cfg.timeout_s,
                                    max_retries=cfg.client_retries)
        self.cache_dir = cache_dir
        cache_dir.mkdir(parents=True, exist_ok=True)

    def request_body(self, model: str, messages: list[dict], schema: dict) -> dict[str, Any]:
        body: dict[str, Any] = {"model": model, "messages": messages, "max_tokens": self.cfg.max_tokens,
                                "temperature": self.cfg.temperature, "seed": 0}
        if self.cfg.response_format == "json_object":
            body["response_format"] = {"type": "json_object"}
        elif self.cfg.response_format == "json_schema":
            body["response_format"] = {"type": "json_schema",
                                       "json_schema": {"name": "results", "schema": schema, "strict": True}}
        return body

    def complete(self, body: dict[str, Any]) -> str:
        key = hashlib.sha256(json.dumps({"base_url": self.cfg.base_url, **body}, sort_keys=True).encode()).hexdigest()
        path = self.cache_dir / key[:2] / f"{key}.json"
        if path.is_file():
            try:
                entry = json.loads(path.read_text(encoding="utf-8"))
                with self.stats.lock:
                    self.stats.cache_hits += 1
                    self.stats.cached_prompt_tokens += entry["usage"]["prompt_tokens"]
                    self.stats.cached_completion_tokens += entry["usage"]["completion_tokens"]
                return entry["reply"]
            except (OSError, ValueError, KeyError, TypeError):
                pass  # a damaged entry is asked again and rewritten
        reply, usage = self._send(body)
        write_json(path, {"request": body, "reply": reply, "usage": usage})
        with self.stats.lock:
            self.stats.requests += 1
            self.stats.prompt_tokens += usage["prompt_tokens"]
            self.stats.completion_tokens += usage["completion_tokens"]
        return reply

    def _send(self, body: dict[str, Any]) -> tuple[str, dict[str, int]]:
        oa = self.openai
        try:
            resp = self.client.chat.completions.create(**body)
        except (oa.AuthenticationError, oa.PermissionDeniedError) as exc:
            raise VQAError(f"{self.where} refused the API key from ${self.cfg.api_key_env} "
                           f"(HTTP {exc.status_code}): {exc.message}") from exc
        except oa.NotFoundError as exc:
            raise VQAError(f"{self.where} does not serve model {body['model']!r} (HTTP 404): {exc.message}") from exc
        except oa.APIStatusError as exc:
            raise VQAError(f"{self.where} answered HTTP {exc.status_code}: {exc.message}") from exc
        except oa.APIConnectionError as exc:  # includes timeouts
            raise VQAError(f"cannot reach the LLM server at {self.where}: {exc}") from exc
        except ValueError as exc:  # a body that is no JSON at all (json.JSONDecodeError)
            raise VQAError(f"{self.where} answered with a body that is not JSON ({exc}); is --base-url "
                           "an OpenAI-compatible /v1 endpoint?") from exc
        if not hasattr(resp, "choices"):  # the client hands back a non-JSON 200 body (an HTML page) as text
            raise VQAError(f"{self.where} answered with a body that is not a chat completion: "
                           f"{str(resp)[:80]!r}; is --base-url an OpenAI-compatible /v1 endpoint?")
        content = resp.choices[0].message.content if resp.choices else None
        usage = resp.usage
        return content or "", {"prompt_tokens": int(getattr(usage, "prompt_tokens", 0) or 0),
                               "completion_tokens": int(getattr(usage, "completion_tokens", 0) or 0)}


# ----------------------------------------------------------------------------- strict parsing


def _results(text: str, n: int) -> list[dict]:
    try:
        obj = json.loads(text)
    except json.JSONDecodeError as exc:
        raise MalformedReply(f"not JSON ({exc.msg} at character {exc.pos})") from exc
    if not isinstance(obj, dict) or not isinstance(obj.get("results"), list):
        raise MalformedReply('no "results" list in the JSON object')
    results = obj["results"]
    if len(results) != n or not all(isinstance(r, dict) for r in results):
        raise MalformedReply(f'"results" must hold exactly {n} objects, got {len(results)} entries')
    return results


def parse_generation(text: str, n: int) -> list[dict]:
    """``n`` dicts with string "query" and "answer" (and "description-of-query" if given), in order."""
    results = _results(text, n)
    for r in results:
        if not isinstance(r.get("query"), str) or not isinstance(r.get("answer"), str):
            raise MalformedReply('every result needs string "query" and "answer" fields')
        if not r["query"].strip() or not r["answer"].strip():
            raise MalformedReply('"query" and "answer" must not be empty')
    return results


def parse_judgement(text: str, ids: list[int]) -> dict[int, int]:
    """id -> score (1-5) for exactly the given ids."""
    results = _results(text, len(ids))
    scores: dict[int, int] = {}
    for r in results:
        i, s = r.get("id"), r.get("score")
        if type(i) is not int or i not in ids or i in scores:
            raise MalformedReply(f"unknown or repeated id {i!r} (expected each of {ids} once)")
        if type(s) is not int or not 1 <= s <= 5:
            raise MalformedReply(f"score of id {i} must be an integer 1-5, got {s!r}")
        scores[i] = s
    return scores


def _family(description: Any) -> str:
    words = str(description).lower()
    return next((fam for key, fam in FAMILY_WORDS.items() if key in words), "other")


def _camera(description: Any, cameras: list[str]) -> str | None:
    words = str(description).lower()
    aliases = {"agent-view": "agentview", "agent view": "agentview", "eye-in-hand": "wrist"}
    found = [c for c in cameras if c in words] + [c for a, c in aliases.items() if a in words and c in cameras]
    return found[0] if found else None


def _png_url(image: np.ndarray) -> str:
    """An (H, W, 3) uint8 frame as a PNG data URL (the chat protocol's image part)."""
    import base64
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


# ----------------------------------------------------------------------------- the run


class OpenAIBackend:
    name = "openai"

    def __init__(self, cfg: LLMConfig, cache_dir: Path, data: Path | None = None) -> None:
        self.cfg = cfg
        self.chat = CachedChat(cfg, cache_dir)
        self.data = data  # the dataset directory: the single prompt reads the raw trajectory from it
        if cfg.pipeline == "single_prompt" and data is None:
            raise ValueError("the single_prompt pipeline needs the dataset directory (data=...)")

    def _ask(self, model: str, messages: list[dict], schema: dict, parse, where: dict):
        """Send, parse strictly, retry with a correction; None (recorded in stats) once attempts are spent."""
        for attempt in range(self.cfg.max_attempts):
            try:
                reply = self.chat.complete(self.chat.request_body(model, messages, schema))
            except VQAError as exc:  # name the stage and episode the request was for
                raise VQAError(f"{exc} (stage {where['stage']}, episode {where['episode']})") from exc
            try:
                return parse(reply)
            except MalformedReply as exc:
                error = str(exc)
                messages = messages + [
                    {"role": "assistant", "content": reply},
                    {"role": "user", "content": f"That reply was not usable: {error}. Reply again with the "
                                                "JSON object only, exactly as specified."}]
        with self.chat.stats.lock:
            self.chat.stats.malformed.append({**where, "attempts": self.cfg.max_attempts, "error": error,
                                              "reply": reply[:500]})
        return None

    def _chunk(self, desc: EpisodeDescription, profile: TaskProfile, frames: list[int]) -> list[VQARecord]:
        cfg, where = self.cfg, {"episode": desc.episode, "query_frames": frames}
        gen = self._ask(cfg.model, generation_messages(desc, profile, frames, cfg.context_frames),
                        generation_schema(len(frames)), lambda text: parse_generation(text, len(frames)),
                        {**where, "stage": "generation"})
        if gen is None:
            return []
        records = [VQARecord(episode=desc.episode, query_frame=f, query_step=int(desc.frame_steps[f]),
                             camera=_camera(r.get("description-of-query"), desc.cameras),
                             family=_family(r.get("description-of-query")), question=r["query"].strip(),
                             answer=r["answer"].strip(), answer_type="text", value=None, score=None, kept=False)
                   for f, r in zip(frames, gen)]
        todo = [i for i, r in enumerate(records) if r.answer.upper() != NA]
        for i, r in enumerate(records):
            if i not in todo:
                r.score, r.reason = 2, "N/A: nothing to remember at this frame"
        if not todo:
            return records
        items = [{"id": i, "query_frame": records[i].query_frame, "query": records[i].question,
                  "answer": records[i].answer} for i in todo]
        scores = self._ask(cfg.judge_model or cfg.model, judge_messages(desc, profile, items, cfg.context_frames),
                           judge_schema(len(todo)), lambda text: parse_judgement(text, todo),
                           {**where, "stage": "judging"})
        for i in todo:
            if scores is None:
                records[i].reason = "judge reply malformed: not scored"
            else:
                records[i].score = scores[i]
                records[i].kept = scores[i] >= KEEP_SCORE
                records[i].reason = "kept by the judge" if records[i].kept else "skipped by the judge"
        return records

    def _single(self, desc: EpisodeDescription, profile: TaskProfile, frames: list[int]) -> list[VQARecord]:
        """The baseline: the whole raw trajectory and every query frame in one request, not judged."""
        with DatasetStore(self.data).open_episode(desc.episode) as ep:
            trajectory = raw_trajectory(desc, profile, ep.read("proprio"), ep.read("actions"),
                                        ep.read("object_positions"))
            images = [(f, cam, _png_url(ep.frames(cam)[f])) for f in range(desc.num_frames)
                      for cam in desc.cameras] if self.cfg.images else None
        messages = single_prompt_messages(desc, profile, trajectory, frames, images)
        gen = self._ask(self.cfg.model, messages, generation_schema(len(frames)),
                        lambda text: parse_generation(text, len(frames)),
                        {"episode": desc.episode, "query_frames": frames, "stage": "single_prompt"})
        if gen is None:
            return []
        records = []
        for f, r in zip(frames, gen):
            answer = r["answer"].strip()
            na = answer.upper() == NA
            records.append(VQARecord(
                episode=desc.episode, query_frame=f, query_step=int(desc.frame_steps[f]),
                camera=_camera(r.get("description-of-query"), desc.cameras),
                family=_family(r.get("description-of-query")), question=r["query"].strip(), answer=answer,
                answer_type="text", value=None, score=2 if na else None, kept=not na,
                reason="N/A: nothing to remember at this frame" if na else "single prompt: not judged"))
        return records

    def run(self, descs: list[EpisodeDescription], profile: TaskProfile, questions_per_episode: int,
            seed: int, progress: bool = False) -> list[VQARecord]:
        jobs = []
        single = self.cfg.pipeline == "single_prompt"
        for desc in descs:
            rng = np.random.default_rng([seed, desc.episode])
            frames = [int(f) for f in rng.integers(desc.num_frames, size=questions_per_episode)]
            k = len(frames) if single else self.cfg.frames_per_request
            jobs += [(desc, sorted(frames[i:i + k])) for i in range(0, len(frames), k)]
        work = self._single if single else self._chunk
        bar = tqdm(total=len(jobs), desc="vqa requests", unit="req", disable=not progress, leave=False)
        with bar, ThreadPoolExecutor(max_workers=self.cfg.concurrency) as pool:
            futures = [pool.submit(work, desc, profile, frames) for desc, frames in jobs]
            for f in futures:
                f.add_done_callback(lambda _: bar.update())
            done, _ = wait(futures, return_when=FIRST_EXCEPTION)
            failed = [f for f in done if f.exception() is not None]
            if failed:
                for f in futures:
                    f.cancel()
                raise failed[0].exception()
        return [r for f in futures for r in f.result()]

    def summary(self) -> dict[str, Any]:
        return {**self.chat.stats.as_dict(), "malformed": list(self.chat.stats.malformed)}

