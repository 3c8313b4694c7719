"""`halo vqa --audit`: the ground-truth auditor catches corrupted answers, passes every offline pair, and
the single-prompt baseline of the openai backend runs end to end against a real LLM server on loopback."""

from __future__ import annotations

import dataclasses
import json
import re

import pytest

from halo_policy.cli import main
from halo_policy.data import DatasetStore
from halo_policy.data.collect import CollectionSpec, collect
from halo_policy.envs import task_ids
from halo_policy.vqa import LLMConfig, VQASpec, generate_vqa, load_vqa
from halo_policy.vqa.audit import Auditor, GroundTruth, audit_file, audit_paths
from halo_policy.vqa.io import VQARecord, read_header
from halo_policy.vqa.prompts import single_prompt_messages
from halo_policy.vqa.tasks import profile_for

SPARSE = 8  # frames once a stride: these tests do not test the recipe's every-step frames, and run 8x less

QUESTIONS = 150


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("audit_data")
    for task in task_ids():
        collect(CollectionSpec(task, "quick", episodes=1, out=root / task, seed=3, frame_every=SPARSE), progress=False)
    # a short-framed HeatStove dataset keeps the single prompt (the whole trajectory) small for SmolLM2
    collect(CollectionSpec("HeatStove-v1", "quick", episodes=1, out=root / "heat_sparse", seed=3, frame_every=48),
            progress=False)
    return root


@pytest.fixture(scope="module")
def offline(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("audit_out")
    files = {}
    for task in task_ids():
        files[task] = out / f"{task}.jsonl.gz"
        generate_vqa(VQASpec(data=data / task, out=files[task], questions_per_episode=QUESTIONS))
    return files


@pytest.mark.parametrize("task", task_ids())
def test_offline_pairs_audit_as_correct(task, data, offline):
    report = audit_file(offline[task], data / task)
    kept = report["kept"]["overall"]
    assert kept["pairs"] > 30 and kept["correct"] == kept["pairs"]  # every kept pair, every family
    answered = [p for p in report["pairs"] if p["answer"] != "N/A"]
    assert answered and all(p["verdict"] == "correct" for p in answered), [
        p for p in answered if p["verdict"] != "correct"][:3]
    assert all(p["verdict"] == "na" for p in report["pairs"] if p["answer"] == "N/A")
    assert set(report["kept"]["per_family"]) >= {"location", "events", "relation"}


def _auditor(data, task):
    with DatasetStore(data / task).open_episode(0) as ep:
        profile = profile_for(task)
        return Auditor(GroundTruth.read(ep, 4, profile.numbered_by_place), profile, ep.instruction)


def _kept(data, offline, task, kind):
    recs = [r for r in load_vqa(offline[task], data / task).records if r.spec["kind"] == kind]
    assert recs, f"no kept {kind} pair"
    return recs[0]


def _with(rec: VQARecord, **changes) -> VQARecord:
    return dataclasses.replace(rec, spec=None, value=None, answer_type="text", **changes)


def test_corrupted_answers_are_caught(data, offline):
    task = "RetrieveObject-v1"
    auditor = _auditor(data, task)

    count = _kept(data, offline, task, "visible_count")
    assert auditor.audit(_with(count)).verdict == "correct"
    assert auditor.audit(_with(count, answer=str(int(count.answer) + 1))).verdict == "wrong"

    box = _kept(data, offline, task, "box")
    x0, y0, x1, y1 = (int(v) for v in re.findall(r"\d+", box.answer))
    assert auditor.audit(_with(box, answer=f"[{x0 + 1}, {y0}, {x1 + 1}, {y1}]")).verdict == "correct"  # IoU > 0.5
    shifted = _with(box, answer=f"[{x0 + 12}, {y0 + 12}, {x1 + 12}, {y1 + 12}]")
    v = auditor.audit(shifted)
    assert v.verdict == "wrong" and "IoU" in v.reason

    invented = _with(box, question=re.sub(r"the (red block|cover \d|distractor block \d)", "the blue sponge",
                                          box.question, count=1))
    v = auditor.audit(invented)
    assert v.verdict == "hallucinated" and "blue" in v.reason and "sponge" in v.reason
    v = auditor.audit(_with(box, question=re.sub(r"frame \d+", "frame 9999", box.question)))
    assert v.verdict == "hallucinated" and "frame 9999" in v.reason
    assert auditor.audit(_with(box, question="Where was cover 7 in frame 2 in the wrist camera?")).verdict == "hallucinated"

    assert auditor.audit(_with(box, answer="N/A")).verdict == "na"
    v = auditor.audit(_with(box, question="Was the robot proud of itself?"))
    assert v.verdict == "na" and "unanswerable" in v.reason

    events = _kept(data, offline, task, "events_so_far")
    assert auditor.audit(_with(events)).verdict == "correct"
    lifted = next(e for e, _ in auditor.gt.events if e.startswith("lifted_cover"))
    other = "lifted cover " + ("0" if lifted.endswith("1") else "1")
    v = auditor.audit(_with(events, answer=f"covers lowered, {other}"))
    assert v.verdict == "hallucinated" and "never happened" in v.reason
    v = auditor.audit(_with(events, question=f"When did the robot lift cover {other[-1]}?", answer="frames 3-4"))
    assert v.verdict == "hallucinated"

    # an event asked about before it happened: the only right answer is N/A, frames leak the future
    step = dict(auditor.gt.events)[lifted]
    early = next(f for f, s in enumerate(auditor.gt.steps) if s < step)
    q = f"When did the robot lift cover {lifted[-1]}?"
    rec = _with(events, question=q, query_frame=early, query_step=auditor.gt.steps[early])
    truth = auditor.gt.frame_span(step)
    assert auditor.audit(_with(rec, answer=f"frames {truth[0]}-{truth[1]}")).verdict == "wrong"
    later = _with(rec, query_frame=auditor.gt.num_frames - 1)
    assert auditor.audit(_with(later, answer=f"frames {truth[0]}-{truth[1]}")).verdict == "correct"
    assert auditor.audit(_with(later, answer=f"frames {truth[0] + 3}-{truth[1] + 3}")).verdict == "wrong"

    rel = _kept(data, offline, task, "left_right")
    flipped = {"left": "right", "right": "left"}[rel.answer]
    assert auditor.audit(_with(rel, answer=flipped)).verdict == "wrong"


def test_event_count_corruption(data, offline):
    task = "StoreNObjects-v1"
    auditor = _auditor(data, task)
    rec = _kept(data, offline, task, "event_count")
    assert auditor.audit(_with(rec)).verdict == "correct"
    assert auditor.audit(_with(rec, answer=f"{int(rec.answer) + 1} blocks")).verdict == "wrong"
    assert auditor.audit(_with(rec, answer="a purple drawer")).verdict == "hallucinated"


def test_elapsed_time_corruption(data, offline):
    task = "HeatStove-v1"
    auditor = _auditor(data, task)
    rec = _kept(data, offline, task, "elapsed")
    assert "since the stove was turned on" in rec.question and auditor.audit(_with(rec)).verdict == "correct"
    assert auditor.audit(_with(rec, answer=str(int(rec.answer) + 1))).verdict == "wrong"
    on = dict(auditor.gt.events)["stove_on"]
    early = next(f for f, s in enumerate(auditor.gt.steps) if s < on)  # before the stove was on: no answer
    asked = _with(rec, question=re.sub(r"frame \d+", f"frame {early}", rec.question), answer="0")
    assert auditor.audit(asked).verdict == "wrong" and auditor.audit(_with(asked, answer="N/A")).verdict == "na"


def test_audit_cli_writes_json_and_png(data, offline, capsys):
    task = "HeatStove-v1"
    assert main(["vqa", "--data", str(data / task), "--audit-only", str(offline[task])]) == 0
    out = capsys.readouterr().out
    assert "hallucinated" in out and "audit written to" in out
    json_path, png_path = audit_paths(offline[task])
    report = json.loads(json_path.read_text())
    assert report["kind"] == "halo-vqa-audit" and report["backend"] == "offline"
    assert report["all"]["overall"]["pairs"] == len(report["pairs"]) and "shares" in report["all"]["overall"]
    assert png_path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert main(["vqa", "--data", str(data / task)]) == 2  # neither --out nor --audit-only


def test_single_prompt_message_with_images():
    from halo_policy.vqa.openai_backend import _png_url

    import numpy as np

    from halo_policy.vqa.describe import EpisodeDescription

    desc = EpisodeDescription(0, "HeatStove-v1", "turn it on", ["agentview"], ["button"], np.array([0, 8]),
                              np.zeros((2, 1, 1, 4), int), np.zeros((2, 1, 1), bool), [])
    url = _png_url(np.zeros((4, 4, 3), np.uint8))
    msgs = single_prompt_messages(desc, profile_for("HeatStove-v1"), "frame 0 ...", [1], [(0, "agentview", url)])
    parts = msgs[1]["content"]
    assert url.startswith("data:image/png;base64,") and parts[-1] == {"type": "image_url", "image_url": {"url": url}}
    assert "camera images" in msgs[0]["content"]
    with pytest.raises(ValueError, match="single_prompt"):
        LLMConfig(images=True)


def test_single_prompt_against_a_real_server(llm_server, llm_api_key, data, tmp_path, monkeypatch):
    monkeypatch.setenv("HALO_TEST_LLM_KEY", llm_api_key)

    def spec(out, max_tokens):
        cfg = LLMConfig(model="smollm2", base_url=llm_server, api_key_env="HALO_TEST_LLM_KEY", concurrency=1,
                        response_format="json_schema", timeout_s=120, max_tokens=max_tokens, pipeline="single_prompt")
        return VQASpec(data=data / "heat_sparse", out=out, backend="openai", questions_per_episode=1, llm=cfg)

    out = tmp_path / "single.jsonl"
    summary = generate_vqa(spec(out, 160))
    assert summary["requests"] + summary["cache_hits"] >= 1 and summary["prompt_tokens"] > 300
    header = read_header(out)
    assert header["llm"]["pipeline"] == "single_prompt"
    first = json.loads(next(iter((tmp_path / ".vqa_cache").rglob("*.json"))).read_text())
    user = first["request"]["messages"][1]["content"]
    assert "RAW TRAJECTORY" in user and "SUMMARY OF TASK EVENTS" not in user and "hand (" in user
    records = load_vqa(out, data / "heat_sparse", kept_only=False).records
    assert summary["generated"] == len(records) == (0 if summary["malformed_replies"] else 1)
    for r in records:
        assert r.score in (None, 2) and r.kept == (r.answer.upper() != "N/A")
    report = audit_file(out, data / "heat_sparse")
    assert report["pipeline"] == "single_prompt" and report["all"]["overall"]["pairs"] == len(records)

    cut = generate_vqa(spec(tmp_path / "cut.jsonl", 8))  # no JSON in 8 tokens: retried, recorded, skipped
    assert cut["generated"] == 0 and cut["malformed_replies"] == 1
    assert cut["malformed"][0]["stage"] == "single_prompt"


def test_free_text_answers_in_the_papers_formats(data, offline):
    task = "RetrieveObject-v1"
    auditor = _auditor(data, task)
    box = _kept(data, offline, task, "box")
    x0, y0, x1, y1 = (int(v) for v in re.findall(r"\d+", box.answer))
    assert auditor.audit(_with(box, answer=f"Bbox: ({x0}, {y0}, {x1}, {y1})")).verdict == "correct"
    count = _kept(data, offline, task, "visible_count")
    assert auditor.audit(_with(count, answer=f"{count.answer} covers")).verdict == "correct"
    when = _kept(data, offline, task, "event_time")
    a, b = (re.findall(r"\d+", when.answer) * 2)[:2]
    assert auditor.audit(_with(when, answer=f"Frame: {a} to frame {b}")).verdict == "correct"
    lifted = next(e for e, _ in auditor.gt.events if e.startswith("lifted_cover"))
    first, _ = auditor.gt.frame_span(dict(auditor.gt.events)[lifted])
    free = _with(when, question=f"At what frame was cover {lifted[-1]} raised?", query_frame=auditor.gt.num_frames - 1)
    assert auditor.audit(_with(free, answer=f"frame {first}")).verdict == "correct"
