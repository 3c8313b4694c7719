"""`halo vqa`: offline pairs checked against the raw HDF5 annotations by an independent checker,
determinism, bad input, and the openai backend against a real LLM server (llama.cpp) on loopback."""

from __future__ import annotations

from collections import Counter

import dataclasses
import http.server
import json
import re
import socket
import threading
from pathlib import Path

import h5py
import numpy as np
import pytest

from halo_policy.cli import main
from halo_policy.data import DatasetStore
from halo_policy.data.collect import CollectionSpec, collect
from halo_policy.envs import task_ids
from halo_policy.vqa import FAMILIES, LLMConfig, VQAError, VQASpec, generate_vqa, load_vqa
from halo_policy.vqa.io import VQARecord, read_header

SPARSE = 8  # frames once a stride: these tests do not test the recipe's every-step frames, and run 8x less

QUESTIONS = 150  # per episode: every family shows up, a run takes well under a second


@pytest.fixture(scope="module")
def datasets(tmp_path_factory):
    root = tmp_path_factory.mktemp("vqa_data")
    for task in task_ids():
        collect(CollectionSpec(task, "quick", episodes=2, out=root / task, seed=11, frame_every=SPARSE), progress=False)
    return root


@pytest.fixture(scope="module")
def offline_runs(datasets, tmp_path_factory):
    out = tmp_path_factory.mktemp("vqa_out")
    runs = {}
    for task in task_ids():
        path = out / f"{task}.jsonl.gz"
        summary = generate_vqa(VQASpec(data=datasets / task, out=path, questions_per_episode=QUESTIONS))
        runs[task] = (path, summary)
    return runs


# ----------------------------------------------------------------------------- independent checker
# Recomputes every kept answer from the raw HDF5 arrays with h5py, written apart from halo_policy.vqa.


def _raw(path: Path, numbered_by_place=(), min_pixels: int = 4) -> dict:
    with h5py.File(path, "r") as f:
        ep = {"boxes": f["object_boxes"][()].astype(int), "pixels": f["object_pixels"][()],
              "steps": f["frame_steps"][()].astype(int), "events": json.loads(f.attrs["events"]),
              "objects": [str(n) for n in f.attrs["object_names"]], "cameras": [str(c) for c in f.attrs["cameras"]]}
    for stem in numbered_by_place:  # the files number look-alikes left to right, as the agent view first sees them
        cam = ep["cameras"].index("agentview")
        members = [(int(m.group(1)), o) for o, n in enumerate(ep["objects"]) if (m := re.fullmatch(rf"{stem}(\d+)", n))]

        def place(member):
            i, o = member
            seen = np.flatnonzero((ep["pixels"][:, cam, o] >= min_pixels) & (ep["boxes"][:, cam, o, 0] >= 0))
            b = ep["boxes"][seen[0], cam, o] if len(seen) else None
            return (0, (b[0] + b[2]) / 2, (b[1] + b[3]) / 2, i) if b is not None else (1, 0, 0, i)

        new = {i: j for (i, _), j in zip(sorted(members, key=place), sorted(i for i, _ in members))}
        for i, o in members:
            ep["objects"][o] = f"{stem}{new[i]}"
        for e in ep["events"]:
            if m := re.fullmatch(rf"(.*{stem})(\d+)", e["name"]):
                e["name"] = f"{m.group(1)}{new[int(m.group(2))]}"
    return ep


def _ints(text: str) -> list[int]:
    return [int(v) for v in re.findall(r"\d+", text)]


def _words(name: str) -> str:
    return re.sub(r"(\D)(\d+)$", r"\1 \2", name).strip("_").replace("_", " ")


def _expected_frames(ep, spec):
    steps, events = ep["steps"], ep["events"]
    asked = steps[spec["frame"]]  # event_time: the query frame; phase: the frame it runs up to
    if spec["kind"] == "event_time":
        step = [e["step"] for e in events if e["name"] == spec["events"][0]][spec["occurrence"]]
        assert step <= asked, "an event_time pair asks about the future"
        return [max(i for i in range(len(steps)) if steps[i] <= step), min(i for i in range(len(steps)) if steps[i] >= step)]
    start = next(e["step"] for e in events if e["name"] == spec["events"][0])
    ends = [e["step"] for e in events if len(spec["events"]) > 1 and e["name"] == spec["events"][1]]
    first = min(i for i in range(len(steps)) if steps[i] >= start)
    if ends and ends[0] <= asked:
        return [first, max(i for i in range(len(steps)) if steps[i] < ends[0])]
    return [first, spec["frame"]]


def check_pair(ep: dict, rec: VQARecord, min_pixels: int) -> None:
    spec, s = rec.spec, rec.spec["frame"]
    assert 0 <= s <= rec.query_frame < len(ep["steps"]) and rec.query_step == ep["steps"][rec.query_frame]
    cam = ep["cameras"].index(spec["camera"]) if spec["camera"] else None
    idx = [ep["objects"].index(o) for o in spec["objects"]]

    def seen(frame, o):
        return ep["pixels"][frame, cam, o] >= min_pixels and ep["boxes"][frame, cam, o, 0] >= 0

    def centre(frame, o):
        b = ep["boxes"][frame, cam, o]
        return (b[0] + b[2]) / 2, (b[1] + b[3]) / 2

    kind, answer = spec["kind"], rec.answer
    if kind == "visible_count":
        assert int(answer) == sum(seen(s, o) for o in idx)
    elif kind == "event_count":
        assert int(answer) == sum(e["name"] in spec["events"] and e["step"] <= ep["steps"][s] for e in ep["events"])
    elif kind == "box":
        assert seen(s, idx[0]) and _ints(answer) == list(ep["boxes"][s, cam, idx[0]])
        now = ep["boxes"][rec.query_frame, cam, idx[0]]
        if seen(rec.query_frame, idx[0]):  # kept, so the query frame must not show the same box
            b = ep["boxes"][s, cam, idx[0]]
            inter = max(0, min(b[2], now[2]) - max(b[0], now[0])) * max(0, min(b[3], now[3]) - max(b[1], now[1]))
            union = (b[2] - b[0]) * (b[3] - b[1]) + (now[2] - now[0]) * (now[3] - now[1]) - inter
            assert inter / union < 0.5
    elif kind == "boxes":
        shown = sorted((ep["boxes"][s, cam, o].tolist() for o in idx if seen(s, o)),
                       key=lambda b: (b[0] + b[2], b[1] + b[3]))  # left to right, then top to bottom
        assert _ints(answer) == [v for b in shown for v in b]
    elif kind == "events_so_far":
        names = [e["name"] for e in ep["events"] if e["step"] <= ep["steps"][s]]
        stated = []
        for part in answer.split(", "):
            m = re.fullmatch(r"(.*?)(?: x(\d+))?", part)
            stated += [m.group(1)] * int(m.group(2) or 1)
        assert stated == [_words(n) for n in names]
    elif kind == "event_by":
        steps = [e["step"] for e in ep["events"] if e["name"] == spec["events"][0]]
        assert answer == ("yes" if steps and steps[0] <= ep["steps"][s] else "no")
        assert steps and steps[0] < rec.query_step, "kept, so the event must come before the query frame"
    elif kind in ("event_time", "phase"):
        a, b = (_ints(answer) * 2)[:2]
        assert [a, b] == _expected_frames(ep, spec)
    elif kind == "phase_length":
        first, last = _expected_frames(ep, spec)
        assert int(answer) == last - first + 1
    elif kind == "elapsed":
        start = next(e["step"] for e in ep["events"] if e["name"] == spec["events"][0])
        assert start <= ep["steps"][s]
        assert int(answer) == s - min(i for i in range(len(ep["steps"])) if ep["steps"][i] >= start)
    elif kind in ("left_right", "above_below"):
        axis = 0 if kind == "left_right" else 1
        d = centre(s, idx[0])[axis] - centre(s, idx[1])[axis]
        assert seen(s, idx[0]) and seen(s, idx[1]) and abs(d) >= 3
        assert answer == {(0, True): "right", (0, False): "left", (1, True): "below", (1, False): "above"}[axis, d > 0]
    elif kind == "nearest":
        ax, ay = centre(s, idx[0])
        dist = sorted((np.hypot(centre(s, m)[0] - ax, centre(s, m)[1] - ay), m) for m in idx[1:] if seen(s, m))
        assert rec.value == ep["objects"][dist[0][1]] and answer.endswith(str(_ints(rec.value)[-1]))
    else:
        raise AssertionError(f"unchecked kind {kind}")


@pytest.mark.parametrize("task", task_ids())
def test_every_kept_answer_matches_the_raw_annotations(task, datasets, offline_runs):
    path, summary = offline_runs[task]
    data = load_vqa(path, datasets / task, kept_only=False)
    min_pixels = data.header["describer"]["min_pixels"]
    numbered = data.header["numbered_by_place"]
    episodes = {i: _raw(p, numbered, min_pixels) for i, p in enumerate(DatasetStore(datasets / task).episode_paths())}
    kept = [r for r in data.records if r.kept]
    assert len(data.records) == summary["generated"] and len(kept) == summary["kept"] > 0.3 * len(data.records)
    for rec in kept:
        assert rec.answer != "N/A" and rec.score >= 3 and rec.family in FAMILIES
        check_pair(episodes[rec.episode], rec, min_pixels)
    assert all(not r.kept for r in data.records if r.answer == "N/A")
    families = {r.family for r in kept}
    assert len(families) >= 4 and set(summary["per_family"]) <= set(FAMILIES)
    assert load_vqa(path, datasets / task).records == kept  # the default: kept pairs only


def test_query_frames_cover_the_whole_episode(datasets, offline_runs):
    data = load_vqa(offline_runs["StoreNObjects-v1"][0], datasets / "StoreNObjects-v1", kept_only=False)
    frames = {i: DatasetStore(datasets / "StoreNObjects-v1").open_episode(i).num_frames for i in (0, 1)}
    rel = np.array([r.query_frame / (frames[r.episode] - 1) for r in data.records])
    assert 0.4 < rel.mean() < 0.6 and (rel > 0.9).mean() > 0.05  # uniform, not biased to the start


def test_summary_file_and_determinism(datasets, offline_runs, tmp_path):
    path, summary = offline_runs["RetrieveObject-v1"]
    written = json.loads(path.with_name("RetrieveObject-v1.summary.json").read_text())
    assert written["kept"] == summary["kept"] and written["per_family"] == summary["per_family"]
    again = tmp_path / "again.jsonl.gz"
    generate_vqa(VQASpec(data=datasets / "RetrieveObject-v1", out=again, questions_per_episode=QUESTIONS))
    assert again.read_bytes() == path.read_bytes()
    other = tmp_path / "other.jsonl.gz"
    generate_vqa(VQASpec(data=datasets / "RetrieveObject-v1", out=other, questions_per_episode=QUESTIONS, seed=1))
    assert other.read_bytes() != path.read_bytes()


def test_question_file_from_another_dataset_is_refused(datasets, offline_runs, capsys):
    path, _ = offline_runs["HeatStove-v1"]
    with pytest.raises(VQAError, match="another dataset.*task is 'HeatStove-v1'"):
        load_vqa(path, datasets / "RetrieveObject-v1")
    before = path.read_bytes()
    rc = main(["vqa", "--data", str(datasets / "RetrieveObject-v1"), "--out", str(path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "refusing to overwrite" in err
    assert path.read_bytes() == before



@pytest.mark.parametrize("field, value, needle", [("answer", None, "field 'answer' must be text, got None"),
                                                  ("episode", 999, "episode 999 is not in"),
                                                  ("episode", "0", "field 'episode' must be a whole number")])
def test_a_record_with_a_wrong_field_or_an_unknown_episode_is_one_line_naming_its_line(datasets, offline_runs,
                                                                                      tmp_path, field, value, needle):
    import gzip

    path, _ = offline_runs["RetrieveObject-v1"]
    lines = gzip.open(path, "rt").read().splitlines()
    record = json.loads(lines[5])
    record[field] = value
    lines[5] = json.dumps(record)
    bad = tmp_path / "q.jsonl"
    bad.write_text("\n".join(lines) + "\n")
    with pytest.raises(VQAError, match=rf"q\.jsonl: bad record at line 6: {re.escape(needle)}"):
        load_vqa(bad, datasets / "RetrieveObject-v1", kept_only=False)

def test_zero_questions_per_episode_is_refused_not_taken_for_the_default(datasets, tmp_path, capsys):
    out = tmp_path / "q.jsonl.gz"
    rc = main(["vqa", "--data", str(datasets / "RetrieveObject-v1"), "--out", str(out), "--questions-per-episode", "0"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "--questions-per-episode must be >= 1, got 0" in err
    assert not out.exists()


def test_dataset_without_annotations_is_refused_and_nothing_written(datasets, tmp_path, capsys):
    src = DatasetStore(datasets / "HeatStove-v1")
    ep = src.read_episode(0)
    F, C, T = ep.num_frames, len(ep.cameras), ep.num_steps
    bare = dataclasses.replace(ep, object_names=[], object_boxes=np.zeros((F, C, 0, 4), np.int16),
                               object_pixels=np.zeros((F, C, 0), np.int32),
                               object_positions=np.zeros((T, 0, 3), np.float32))
    store = DatasetStore(tmp_path / "bare")
    store.write_manifest(src.read_manifest())
    store.write_episode(0, bare)
    out = tmp_path / "q.jsonl"
    rc = main(["vqa", "--data", str(store.directory), "--out", str(out)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "no object annotations" in err and "episode_000000.h5" in err
    assert not out.exists() and not list(tmp_path.glob("*.tmp"))
    assert main(["vqa", "--data", str(tmp_path / "missing"), "--out", str(out)]) == 2


def test_a_failing_write_leaves_nothing_behind(datasets, tmp_path, monkeypatch):
    calls = {"n": 0}
    real = VQARecord.to_json

    def flaky(self):
        calls["n"] += 1
        if calls["n"] > 50:
            raise OSError("disk full")
        return real(self)

    monkeypatch.setattr(VQARecord, "to_json", flaky)
    out = tmp_path / "q.jsonl.gz"
    with pytest.raises(OSError, match="disk full"):
        generate_vqa(VQASpec(data=datasets / "RetrieveObject-v1", out=out, questions_per_episode=QUESTIONS))
    assert list(tmp_path.iterdir()) == []


def test_unreachable_server_and_missing_key_are_clear(datasets, tmp_path, monkeypatch):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again: nothing listens there
    out = tmp_path / "q.jsonl"
    llm = LLMConfig(base_url=f"http://127.0.0.1:{port}/v1", timeout_s=5, client_retries=0)
    with pytest.raises(VQAError, match="cannot reach the LLM server"):
        generate_vqa(VQASpec(data=datasets / "HeatStove-v1", out=out, backend="openai", questions_per_episode=2,
                             episodes=1, llm=llm))
    assert not out.exists()
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with pytest.raises(VQAError, match="no API key"):
        generate_vqa(VQASpec(data=datasets / "HeatStove-v1", out=out, backend="openai", llm=LLMConfig()))


# ----------------------------------------------------------------------------- a real LLM on loopback

def _llm_spec(datasets, out, url, **llm):
    cfg = LLMConfig(model="smollm2", base_url=url, api_key_env="HALO_TEST_LLM_KEY", frames_per_request=2,
                    context_frames=3, concurrency=1, response_format="json_schema", timeout_s=120, **llm)
    return VQASpec(data=datasets / "RetrieveObject-v1", out=out, backend="openai", questions_per_episode=2,
                   episodes=1, llm=cfg)


def test_openai_backend_against_a_real_server(llm_server, llm_api_key, datasets, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("HALO_TEST_LLM_KEY", llm_api_key)
    out = tmp_path / "llm.jsonl"
    first = generate_vqa(_llm_spec(datasets, out, llm_server, max_tokens=160))
    assert first["requests"] >= 1 and first["prompt_tokens"] > 500 and first["completion_tokens"] > 0
    assert "vqa requests" in capsys.readouterr().err  # the progress bar over the requests
    header = read_header(out)
    assert header["backend"] == "openai" and header["llm"]["model"] == "smollm2"
    data = load_vqa(out, datasets / "RetrieveObject-v1", kept_only=False)
    assert first["generated"] == len(data.records) and first["malformed_replies"] == len(first["malformed"])
    for r in data.records:  # judged, or skipped with the reason recorded
        assert r.question and r.answer and r.query_frame in range(20) and (r.score is not None or r.reason)
        assert r.kept == (r.score is not None and r.score >= 3)

    before = out.read_bytes()
    again = generate_vqa(_llm_spec(datasets, out, llm_server, max_tokens=160))
    assert again["requests"] == 0 and again["cache_hits"] == first["requests"] + first["cache_hits"]
    assert out.read_bytes() == before

    # a reply cut at 8 tokens is no JSON: retried once, recorded and skipped, never a crash
    cut = generate_vqa(_llm_spec(datasets, tmp_path / "cut.jsonl", llm_server, max_tokens=8))
    assert cut["generated"] == 0 and cut["malformed_replies"] == 1 and cut["requests"] == 2
    assert cut["malformed"][0]["stage"] == "generation" and "not JSON" in cut["malformed"][0]["error"]

    monkeypatch.setenv("HALO_TEST_LLM_KEY", "wrong-key")
    with pytest.raises(VQAError, match="refused the API key"):
        generate_vqa(_llm_spec(datasets, tmp_path / "denied.jsonl", llm_server, max_tokens=9))
    assert not (tmp_path / "denied.jsonl").exists()


def test_questions_answerable_from_the_question_alone_are_dropped():
    from halo_policy.vqa.judge import judge_question_priors

    def rec(ep, q, a):
        return VQARecord(episode=ep, query_frame=3, query_step=24, camera=None, family="relation", question=q,
                         answer=a, answer_type="object", value=a, score=5, kept=True)

    same = [rec(e, "which cover was nearest the block in frame 0?", "cover 1") for e in range(6)]
    varied = [rec(e, "which cover hid the block?", f"cover {e % 2}") for e in range(6)]
    few = [rec(e, "how many covers were raised?", "2") for e in range(3)]  # too few episodes to tell
    records = same + varied + few
    assert judge_question_priors(records) == 6
    assert not any(r.kept for r in same) and all(r.score == 2 for r in same)
    assert all(r.kept for r in varied + few)


def test_question_priors_use_the_evaluation_matcher():
    """No exact answer dominates, but one guess is right for most pairs under `halo eval-vqa`'s rule
    (overlap for frames, IoU >= 0.5 for boxes): the question gives its answer away all the same."""
    from halo_policy.vqa.judge import best_guess_hits, judge_question_priors

    def rec(ep, q, a, kind):
        return VQARecord(episode=ep, query_frame=9, query_step=72, camera=None, family="time_frame", question=q,
                         answer=a, answer_type=kind, value=None, score=5, kept=True)

    near = [rec(e, "when was the block covered?", f"frames {3 + e % 3}-{4 + e % 3}", "frames") for e in range(6)]
    spread = [rec(e, "when was cover 1 lifted?", f"frames {4 * e}-{4 * e + 1}", "frames") for e in range(6)]
    boxes = [rec(e, "where was cover 0 in frame 1?", f"[{10 + e % 2}, 10, 30, 30]", "box") for e in range(6)]
    assert best_guess_hits("frames", Counter(r.answer for r in near)) == 6  # "frames 4-5" overlaps all three
    assert best_guess_hits("frames", Counter(r.answer for r in spread)) == 1
    assert best_guess_hits("box", Counter(["[0, 0, 10, 10]", "not a box", "not a box"])) == 2  # unparsable: itself
    assert judge_question_priors(near + spread + boxes) == 12
    assert all(r.kept for r in spread) and not any(r.kept for r in near + boxes)


def test_look_alike_objects_are_numbered_left_to_right():
    """An index drawn per episode names nothing in view: plates take their numbers from where the agent
    view first sees them, and the events that name a plate follow; a plate never seen comes last."""
    from halo_policy.vqa.describe import EpisodeDescription, EventMark, number_by_place

    names = ["block", "plate0", "plate1", "plate2", "plate3"]
    boxes = np.zeros((2, 2, 5, 4), int)
    visible = np.zeros((2, 2, 5), bool)
    for o, x in ((1, 40), (2, 4), (3, 20)):  # plate0 right, plate1 left, plate2 middle
        boxes[1, 0, o] = (x, 10, x + 6, 16)
        visible[1, 0, o] = True
    boxes[0, 1, 4], visible[0, 1, 4] = (0, 0, 5, 5), True  # plate3: only the wrist camera sees it
    events = [EventMark("picked_from_plate", 3), EventMark("placed_on_plate0", 9), EventMark("placed_on_plate1", 12)]
    desc = EpisodeDescription(0, "ReturnToContainer-v1", "put it back", ["agentview", "wrist"], names,
                              np.array([0, 8]), boxes, visible, events)
    out = number_by_place(desc, ("plate",))
    assert out.object_names == names
    assert [out.box(1, "agentview", f"plate{i}")[0] for i in range(3)] == [4, 20, 40]
    assert out.is_visible(0, "wrist", "plate3") and not out.is_visible(1, "agentview", "plate3")
    assert [e.name for e in out.events] == ["picked_from_plate", "placed_on_plate2", "placed_on_plate0"]
    assert number_by_place(desc, ()) is desc
    assert desc.box(1, "agentview", "plate0")[0] == 40  # the input is left as it was


class _FixedBody(http.server.BaseHTTPRequestHandler):
    """A loopback web server that answers every request with status 200 and the class's body: what
    a --base-url pointing at a web page or a broken proxy gets."""

    body, content_type = b"", "text/html"

    def do_POST(self):  # noqa: N802 (http.server's name)
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.send_response(200)
        self.send_header("Content-Type", self.content_type)
        self.send_header("Content-Length", str(len(self.body)))
        self.end_headers()
        self.wfile.write(self.body)

    def log_message(self, *args):
        pass


@pytest.mark.parametrize("body, content_type", [(b"<html><body>It works!</body></html>", "text/html"),
                                                (b"{not json", "application/json")])
def test_a_body_that_is_no_chat_completion_is_one_line_naming_server_and_stage(datasets, tmp_path, monkeypatch,
                                                                               body, content_type):
    handler = type("Handler", (_FixedBody,), {"body": body, "content_type": content_type})
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    monkeypatch.setenv("HALO_TEST_LLM_KEY", "key")
    out = tmp_path / "q.jsonl"
    url = f"http://127.0.0.1:{server.server_address[1]}/v1"
    try:
        with pytest.raises(VQAError, match=r"127\.0\.0\.1.*not (JSON|a chat completion).*stage generation, episode 0"):
            generate_vqa(_llm_spec(datasets, out, url, client_retries=0))
    finally:
        server.shutdown()
    assert not out.exists()
