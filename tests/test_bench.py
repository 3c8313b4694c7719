"""`halo bench` at toy size: every cell trained and evaluated, tables written, a failing cell
recorded while the others go on, and a rerun resumes from what is on disk."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest

from halo_policy.bench import BenchSpec, estimate_minutes, format_tables, run_bench, run_label
from halo_policy.stages import parse_policy

TINY = {"d_model": 32, "n_local_layers": 1, "n_retrieval_layers": 1, "text_buckets": 256, "horizon": 8}
FAST = {"epochs": 1, "batch_size": 2, "queries_per_episode": 4, "warmup_epochs": 1, "val_fraction": 0.34,
        "augment_copies": 0, "vqa_questions": 2}
TASK = "RetrieveObject-v1"


def test_bench_cells_tables_failure_and_resume(tmp_path):
    spec = BenchSpec(out=tmp_path, tasks=[TASK], policies=["halo", "no_memory", "window", "halo:k=2", "halo:proprio_dim=5"],
                     seeds=[1], episodes=3, eval_episodes=1, jobs=2, workers=1, progress=False,
                     train_minutes=0, train_overrides=FAST, policy_overrides=TINY)
    said = []
    results = run_bench(spec, say=said.append)
    records = {r["policy"]: r for r in results["records"]}
    assert set(records) == set(spec.policies)
    # a cell that fails in training (a proprioception size the data does not have): recorded, the others ran
    assert "error" in records["halo:proprio_dim=5"]
    for p in ("halo", "no_memory", "window", "halo:k=2"):
        r = records[p]
        assert 0 <= r["success_rate"] <= 1 and r["episodes"] == 1 and r["seed"] == 1
        assert {"memory_failure_rate", "manipulation_failure_rate", "train_minutes", "eval_seconds"} <= set(r)
        assert (tmp_path / "runs" / TASK / run_label(p) / "seed1" / "eval.json").is_file()
    config = json.loads((tmp_path / "runs" / TASK / "halo__k2" / "seed1" / "config.json").read_text())
    assert config["policy"]["k"] == 2 and config["train"]["seed"] == 1
    assert config["train"]["max_minutes"] == 0.0  # --train-minutes 0: the epochs decide, not the preset's 20
    assert config["vqa"] is not None  # halo co-trains on the question file; the others do not
    assert json.loads((tmp_path / "runs" / TASK / "window" / "seed1" / "config.json").read_text())["vqa"] is None
    md = (tmp_path / "results.md").read_text()
    assert "Table I" in md and "Table III" in md and "RetrieveObject (spatial)" in md and "Failed cells" in md
    assert md == format_tables(json.loads((tmp_path / "results.json").read_text()))
    assert f"| halo:k=2 | {records['halo:k=2']['epochs']} |" in md.split("## Epochs trained per cell")[1]
    assert "| halo:proprio_dim=5 | n/a |" in md  # the failed cell trained nothing
    assert (tmp_path / "results.png").stat().st_size > 1000
    assert any("to run, 2 at a time" in s for s in said)
    assert sorted(s.split("]")[0] for s in said if "min left" in s) == [f"[{i}/5" for i in range(1, 6)]  # a line a cell

    said.clear()  # the tables of what is done, with a cell never run, without running anything
    partial = run_bench(replace(spec, policies=["halo", "strided"], tables_only=True), say=said.append)
    assert said[0] == "2 cells, 1 done; tables of those, nothing run"
    assert (partial["cells"], partial["cells_done"], partial["wall_minutes"]) == (2, 1, None)
    assert [r["policy"] for r in partial["records"]] == ["halo"]
    assert not (tmp_path / "runs" / TASK / "strided").exists()
    md = (tmp_path / "results.md").read_text()
    assert "**1 of 2 cells done**" in md and "| strided | not run | n/a* |" not in md
    assert "| strided | not run | n/a | n/a | n/a | n/a |" in md

    said.clear()
    again = run_bench(spec, say=said.append)  # four cells are done: only the failing one is tried again
    assert any("4 already done; 1 to run" in s for s in said)
    assert [r.get("success_rate") for r in again["records"]] == [r.get("success_rate") for r in results["records"]]


def test_conditions_axis_spurious_split_and_stressed_evaluation(tmp_path):
    spec = BenchSpec(out=tmp_path, tasks=[TASK], policies=["no_memory"], seeds=[1], conditions=["clean", "spurious", "stressed"],
                     episodes=3, eval_episodes=1, jobs=1, workers=1, progress=False,
                     train_overrides=FAST, policy_overrides=TINY)
    results = run_bench(spec)
    assert sorted(r["condition"] for r in results["records"]) == ["clean", "spurious", "stressed"]
    assert all("error" not in r for r in results["records"])
    runs = tmp_path / "runs" / TASK / "no_memory"
    assert (runs / "seed1" / "eval.json").is_file() and (runs / "seed1" / "eval_stressed.json").is_file()
    assert json.loads((runs / "seed1" / "eval_stressed.json").read_text())["stress"]["action_noise"] > 0
    spurious_config = json.loads((runs / "seed1-spurious" / "config.json").read_text())
    assert spurious_config["data"]["dir"].endswith(f"{TASK}-spurious")
    md = (tmp_path / "results.md").read_text()
    assert "Table I (clean)" in md and "Table I (spurious)" in md and "Table I (stressed)" in md


def test_bad_bench_arguments_are_named():
    with pytest.raises(ValueError, match="NoSuchTask"):
        BenchSpec(out="x", tasks=["NoSuchTask-v0"])
    with pytest.raises(ValueError, match="nope"):
        BenchSpec(out="x", policies=["nope"])
    with pytest.raises(ValueError, match="windy"):
        BenchSpec(out="x", conditions=["windy"])
    with pytest.raises(ValueError, match="key=value|KEY=VALUE"):
        parse_policy("halo:k")
    # options and seeds are checked before any demonstration is collected
    with pytest.raises(ValueError, match=r"policy 'halo:k=abc': PolicyConfig\.k must be a whole number"):
        BenchSpec(out="x", policies=["halo:k=abc"])
    with pytest.raises(ValueError, match=r"policy 'halo:kk=4'.*kk"):
        BenchSpec(out="x", policies=["halo:kk=4"])
    with pytest.raises(ValueError, match=r"training option: .*epochs"):
        BenchSpec(out="x", train_overrides={"epochs": "many"})
    with pytest.raises(ValueError, match=r"seeds must be whole numbers >= 0, got \[-1\]"):
        BenchSpec(out="x", seeds=[-1])
    assert parse_policy("halo:k=4,window=12") == ("halo", {"k": 4, "window": 12})
    quick = BenchSpec(out="x")
    assert quick.jobs == 2 and quick.train_minutes == 0.0 and len(quick.tasks) == 5  # the 300 epochs decide
    assert estimate_minutes(quick, 25) == pytest.approx(13 * (10 + 50 * 2 / 60))  # measured training minutes


def test_shards_run_disjoint_cells_and_tables_only_joins_them(tmp_path):
    spec = BenchSpec(out=tmp_path, tasks=[TASK], policies=["no_memory", "window", "strided"], seeds=[1], episodes=3,
                     eval_episodes=1, jobs=1, workers=1, progress=False, train_minutes=0, train_overrides=FAST,
                     policy_overrides=TINY)
    ran = [[r["policy"] for r in run_bench(replace(spec, shard=f"{i}/2"), say=lambda s: None)["records"]]
           for i in (1, 2)]
    assert ran == [["no_memory"], ["window", "strided"]]  # disjoint, together every cell
    assert (tmp_path / "results.shard-1-of-2.json").is_file() and not (tmp_path / "results.json").exists()
    joined = run_bench(replace(spec, tables_only=True), say=lambda s: None)
    assert joined["cells_done"] == 3 and [r["policy"] for r in joined["records"]] == spec.policies
    with pytest.raises(ValueError, match="shard must be I/N"):
        replace(spec, shard="3/2")
