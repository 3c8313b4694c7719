"""The question file: JSON lines (gzip when the name ends in ``.gz``), a header line, then one pair a line.

The header names the dataset it was made from (its path and a fingerprint), so :func:`load_vqa` refuses
a question file made from another dataset. Files are written atomically (tmp + fsync + os.replace).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from halo_policy.data.store import DatasetError, DatasetStore, atomic_writer, open_episode, parse_episode_index

FILE_KIND = "halo-vqa"
FILE_VERSION = 1
GZIP_LEVEL = 4  # 9 (gzip's default) takes longer to write than the pairs take to generate
FINGERPRINT_FIELDS = ("task", "preset", "seed", "frame_every", "cameras", "image_size")


class VQAError(ValueError):
    """Unusable VQA input or backend (a message naming the file, server or field)."""


@dataclass
class VQARecord:
    """One question-answer pair.

    ``query_frame`` (index into the episode's frames) and ``query_step`` (its control step) say where the
    question is asked: the policy answers from its memory up to that frame. ``spec`` is the structured
    question (offline backend; None for LLM pairs), ``value`` the answer's structured value.
    """

    episode: int
    query_frame: int
    query_step: int
    camera: str | None
    family: str
    question: str
    answer: str
    answer_type: str
    value: Any
    score: int | None
    kept: bool
    reason: str = ""
    spec: dict[str, Any] | None = None

    def to_json(self) -> str:
        return json.dumps(vars(self), separators=(",", ":"))  # fields are plain JSON values

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VQARecord:
        """A record from its JSON object; a TypeError names the first field of the wrong type."""
        if not isinstance(d, dict):
            raise TypeError(f"a record must be a JSON object, got {type(d).__name__}")
        for name, kinds, what in RECORD_TYPES:
            if name in d and (not isinstance(d[name], kinds) or (kinds is int and isinstance(d[name], bool))):
                raise TypeError(f"field {name!r} must be {what}, got {d[name]!r}")
        return cls(**d)


# the fields whose type the loader checks: training tokenises the text and indexes episodes by them
RECORD_TYPES = (("episode", int, "a whole number"), ("query_frame", int, "a whole number"),
                ("query_step", int, "a whole number"), ("family", str, "text"), ("question", str, "text"),
                ("answer", str, "text"), ("kept", bool, "true or false"))


@dataclass
class VQAData:
    """A loaded question file: its header and its records (kept ones only, by default)."""

    header: dict[str, Any]
    records: list[VQARecord]
    path: Path = field(default_factory=Path)

    def by_episode(self) -> dict[int, list[VQARecord]]:
        out: dict[int, list[VQARecord]] = {}
        for r in self.records:
            out.setdefault(r.episode, []).append(r)
        return out

    def __len__(self) -> int:
        return len(self.records)


def dataset_fingerprint(data_dir: str | os.PathLike[str]) -> dict[str, Any]:
    """What identifies a dataset: its manifest's task/preset/seed/... plus a digest of its episodes."""
    store = DatasetStore(data_dir)
    if not store.directory.is_dir():
        raise DatasetError(f"dataset directory {str(data_dir)!r} does not exist")
    paths = store.episode_paths()
    if not paths:
        raise DatasetError(f"{data_dir}: no episode files under {store.episodes_dir}")
    manifest = store.read_manifest()
    digest = hashlib.sha256()
    for path in paths:
        with open_episode(path) as ep:
            digest.update(f"{path.name}:{ep.task}:{ep.seed}:{ep.num_steps}:{ep.num_frames};".encode())
    fp = {k: manifest.get(k) for k in FINGERPRINT_FIELDS}
    return fp | {"episodes": len(paths), "episode_digest": digest.hexdigest()[:16]}



def write_vqa(path: str | os.PathLike[str], header: dict[str, Any], records: list[VQARecord]) -> Path:
    path = Path(path)
    with atomic_writer(path, GZIP_LEVEL if path.suffix == ".gz" else None) as fh:
        fh.write(json.dumps({"kind": FILE_KIND, "format_version": FILE_VERSION, **header}, sort_keys=True) + "\n")
        for r in records:
            fh.write(r.to_json() + "\n")
    return path


def _open_text(path: Path) -> IO[str]:
    with open(path, "rb") as fh:
        magic = fh.read(2)
    return gzip.open(path, "rt", encoding="utf-8") if magic == b"\x1f\x8b" else open(path, encoding="utf-8")


def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    path = Path(path)
    if not path.is_file():
        raise VQAError(f"question file {str(path)!r} does not exist")
    try:
        with _open_text(path) as fh:
            header = json.loads(fh.readline())
    except (OSError, EOFError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise VQAError(f"{path}: not a question file (unreadable header: {exc})") from exc
    if not isinstance(header, dict) or header.get("kind") != FILE_KIND:
        raise VQAError(f"{path}: not a question file (its first line is not a {FILE_KIND} header)")
    if int(header.get("format_version", 0)) > FILE_VERSION:
        raise VQAError(f"{path}: format_version {header['format_version']} is newer than this library ({FILE_VERSION})")
    return header


def dataset_mismatch(header: dict[str, Any], data_dir: str | os.PathLike[str],
                     fingerprint: dict[str, Any] | None = None) -> str | None:
    """Why a question file's header does not belong to ``data_dir``'s current contents; None if it does."""
    want = fingerprint or dataset_fingerprint(data_dir)
    made_from = header.get("dataset", {})
    have = made_from.get("fingerprint", {})
    diff = [k for k in [*want, *have] if want.get(k) != have.get(k)]  # task first, the digest last
    if not diff:
        return None
    k = diff[0]
    return (f"it holds pairs for another dataset ({made_from.get('path')}): {k} is {have.get(k)!r} there "
            f"but {want.get(k)!r} in {data_dir}")


def load_vqa(file: str | os.PathLike[str], data_dir: str | os.PathLike[str], kept_only: bool = True) -> VQAData:
    """Load a question file made from ``data_dir``; refuses one made from another dataset.

    Returns the kept pairs (all of them with ``kept_only=False``), in file order.
    """
    path = Path(file)
    header = read_header(path)
    why = dataset_mismatch(header, data_dir)
    if why:
        raise VQAError(f"{path}: {why}; regenerate it with `halo vqa --data {data_dir} --out {path}`")
    episodes = {parse_episode_index(p) for p in DatasetStore(data_dir).episode_paths()}
    records, n = [], 1
    try:
        with _open_text(path) as fh:
            next(fh)
            for n, line in enumerate(fh, start=2):
                rec = VQARecord.from_dict(json.loads(line))
                if rec.episode not in episodes:  # would be dropped unseen by training
                    raise TypeError(f"episode {rec.episode} is not in {data_dir}")
                if rec.kept or not kept_only:
                    records.append(rec)
    except (OSError, EOFError, json.JSONDecodeError, TypeError) as exc:
        raise VQAError(f"{path}: bad record at line {n}: {exc}") from exc
    return VQAData(header=header, records=records, path=path)
