"""The main job end to end on one task at toy size: every stage runs, the report is written, a rerun resumes."""

from __future__ import annotations

import json

from halo_policy.pipeline import JobSpec, format_report, run_job

TINY = {"d_model": 32, "n_local_layers": 1, "n_retrieval_layers": 1, "text_buckets": 256, "horizon": 8}
FAST = {"epochs": 1, "batch_size": 2, "queries_per_episode": 4, "warmup_epochs": 1, "val_fraction": 0.34,
        "augment_copies": 0, "vqa_questions": 2}


def test_job_runs_every_stage_and_resumes(tmp_path):
    spec = JobSpec(out=tmp_path, tasks=["RetrieveObject-v1"], episodes=3, eval_episodes=2, workers=1,
                   progress=False, train_overrides=FAST, policy_overrides=TINY)
    said = []
    report = run_job(spec, say=said.append)
    task = report["tasks"]["RetrieveObject-v1"]
    assert task["demonstrations"]["episodes"] == 3 and task["vqa"]["kept"] > 0
    for policy in ("halo", "no_memory"):
        evaluated = json.loads((tmp_path / "runs" / "RetrieveObject-v1" / policy / "eval.json").read_text())
        outcomes = [e["success"] for e in evaluated["episodes"]]
        assert len(outcomes) == 2  # the report's rate is the evaluation's, episode by episode
        assert task["policies"][policy]["success_rate"] == sum(outcomes) / len(outcomes)
    assert json.loads((tmp_path / "report.json").read_text()) == json.loads(json.dumps(report, default=str))
    assert (tmp_path / "report.png").stat().st_size > 1000
    assert "RetrieveObject-v1" in format_report(report)
    assert any("train halo" in s for s in said)

    said.clear()
    again = run_job(spec, say=said.append)  # everything is there: nothing is trained or evaluated again
    assert not any("train" in s or "evaluate" in s for s in said)
    before = json.loads(json.dumps(report["tasks"], default=str))["RetrieveObject-v1"]
    after = again["tasks"]["RetrieveObject-v1"]
    assert after["policies"] == before["policies"] and after["vqa"] == before["vqa"]
    assert after["demonstrations"]["collected_now"] == 0
