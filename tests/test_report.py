"""`halo report`: a directory of our commands' outputs becomes one page that renders in headless
Chromium with every image loaded and no console errors."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest

from halo_policy import cli
from halo_policy.analysis.browser import find_chromium, render_page
from halo_policy.analysis.drift import plot_drift
from halo_policy.analysis.probe import plot_probe
from halo_policy.analysis.report import build_report
from halo_policy.analysis.toy import plot_toy
from halo_policy.data.store import write_json
from halo_policy.eval.metrics import summarize
from halo_policy.pipeline import plot_report


def _episodes(n):
    return [{"seed": 1_000_000 + i, "success": i % 2 == 0, "decision_correct": i % 3 != 0, "steps": 100 + i,
             "wall_s": 1.0, "latencies_ms": [10.0, 12.0],
             "failure": None if i % 2 == 0 else {"kind": "memory", "detail": "wrong cover"}} for i in range(n)]


@pytest.fixture(scope="module")
def results_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("results")
    eps = _episodes(6)
    write_json(d / "runs" / "halo" / "eval.json", {"task": "RetrieveObject-v1", "policy": "halo", "attention": "topk",
                                                   **summarize(eps), "episodes": eps})
    write_json(d / "runs" / "halo" / "train_summary.json", {"epochs": 3, "steps": 6, "best_val_l1": 0.5,
                                                            "best_epoch": 2, "train_seconds": 4.0, "stop": "epochs"})
    job = {"preset": "quick", "episodes": 2, "eval_episodes": 6, "tasks": {"RetrieveObject-v1": {
        "demonstrations": {"expert_success_rate": 1.0}, "vqa": {"kept": 10},
        "policies": {p: {"best_val_l1": 0.4, "train_minutes": 1.0, "success_rate": 0.5, "ci95": [0.2, 0.8],
                         "decision_accuracy": 0.7, "mean_latency_ms": 11.0} for p in ("halo", "no_memory")}}}}
    write_json(d / "report.json", job)
    plot_report(job, d / "report.png")
    write_json(d / "bench" / "results.json", {"records": [
        {"task": "RetrieveObject-v1", "policy": p, "seed": s, "success_rate": 0.5, "ci95": [0.2, 0.8],
         "memory_failure_rate": 0.2, "manipulation_failure_rate": 0.3} for p in ("halo", "standard_transformer")
        for s in (0, 1)] + [{"task": "RetrieveObject-v1", "policy": "lstm", "seed": 0, "error": "RuntimeError: boom"}]})
    (d / "bench" / "results.md").write_text("| task | policy | success |\n|---|---|---|\n| Retrieve | halo | 0.50 |\n")
    drift = {"kind": "halo.drift", "task": "RetrieveObject-v1", "policy": "halo", "attention": "topk", "k": 8,
             "num_episodes": 2, "js_divergence": 0.11, "js_per_dim": [0.01, 0.02, 0.03, 0.0], "expert_split_js": 0.04,
             "policy_success_rate": 0.5, "bin_edges": np.linspace(-1, 1, 6).tolist(),
             "policy_histograms": np.ones((4, 5)).tolist(), "expert_histograms": (np.arange(20).reshape(4, 5) + 1).tolist()}
    write_json(d / "drift.json", drift)
    plot_drift(drift, d / "drift.png")
    probe = {"kind": "halo.probe", "task": "RetrieveObject-v1", "episodes": 50, "folds": 5,
             "backbone": "efficientnet_lite0@block10", "variables": {"target_slot": {
                 "first": {"accuracy": 1.0, "chance": 0.62}, "decision": {"accuracy": 0.48, "chance": 0.62},
                 "curve": {"t": [0.0, 0.5, 1.0], "accuracy": [1.0, 0.48, 1.0], "chance": [0.62] * 3}}}}
    write_json(d / "probe.json", probe)
    plot_probe(probe, d / "probe.png")
    toy = {"kind": "halo.toy", "config": {"ks": [1, 2], "contexts": [16], "bits": [1], "steps": 10}, "wall_s": 1.0,
           "cells": [{"k": k, "context": 16, "bits": 1, "accuracy": 0.5 + 0.2 * k, "bit_accuracy": 0.9, "chance": 0.5,
                      "steps": 10} for k in (1, 2)]}
    write_json(d / "toy" / "toy.json", toy)
    plot_toy(toy, d / "toy" / "toy.png")
    write_json(d / "vqa" / "retrieve.audit.json", {"pairs": 10, "agreement": 0.9, "families": {"counting": 3}})
    plot_report(job, d / "vqa" / "retrieve.audit.png")  # any picture stands in for the audit plot
    from types import SimpleNamespace

    from halo_policy.data.video import write_episode_video

    frames = {"agentview": np.random.default_rng(0).integers(0, 255, (6, 64, 64, 3), dtype=np.uint8)}
    write_episode_video(SimpleNamespace(num_frames=6, cameras=["agentview"], frames=frames),
                        d / "runs" / "halo" / "videos" / "seed_1000000.mp4", fps=2)
    write_json(d / "notes.json", {"anything": 1})
    return d


def test_report_collects_every_kind(results_dir, capsys):
    assert cli.main(["report", str(results_dir)]) == 0
    printed = capsys.readouterr().out
    assert "report written to" in printed
    index = json.loads((results_dir / "report_index.json").read_text())
    assert index["kind"] == "halo.report"
    for kind in ("job", "bench", "eval", "drift", "probe", "toy", "audit", "train", "other"):
        assert index["files"].get(kind), kind
    assert index["videos"] == 1
    page = (results_dir / "report.html").read_text()
    for text in ("Main job", "Benchmark", "Closed-loop evaluations", "Drift", "Probe", "0.48", "Toy study", "VQA audits",
                 "Training", "Rollout videos", "standard_transformer", "0.110", "SfSxSf"):
        assert text in page, text
    assert "<video" in page and "bench/results.md" in page and "memory: wrong cover" in page
    assert "RuntimeError: boom" in page  # a failed bench cell is shown, not a reason to skip the table
    assert str(results_dir) not in page.split("<h1>")[1].split("</h1>", 1)[1]  # links are relative


def test_report_renders_in_headless_chromium(results_dir, tmp_path):
    if find_chromium() is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium; scripts/setup.sh does it)")
    index = build_report(results_dir)
    shot = tmp_path / "shot.png"
    seen = render_page(index["html"], shot, width=1200, height=1400)
    assert seen["title"].startswith("HALO report")
    assert seen["images_total"] == 5 and seen["images_loaded"] == seen["images_total"], seen["images"]
    assert seen["console_errors"] == []
    data = shot.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])
    assert (width, height) == (1200, 1400) and len(data) > 20_000  # a page with pictures, not a blank one


def test_a_broken_image_is_caught(tmp_path):
    if find_chromium() is None:
        pytest.skip("Chromium is not installed (Debian: apt-get install chromium; scripts/setup.sh does it)")
    page = tmp_path / "p.html"
    page.write_text("<!doctype html><html><head><title>t</title><link rel='icon' href='data:,'></head>"
                    "<body><img src='missing.png'><script>console.error('boom')</script></body></html>")
    seen = render_page(page)
    assert seen["images_total"] == 1 and seen["images_loaded"] == 0
    assert any("boom" in e for e in seen["console_errors"])
    assert any("missing.png" in e or "ERR_FILE_NOT_FOUND" in e for e in seen["console_errors"])


def test_report_refuses_a_missing_directory(tmp_path):
    with pytest.raises(ValueError, match="not a directory"):
        build_report(tmp_path / "nope")
