"""Analysis tools on tiny data: the JS divergence, drift from the demonstrations' initial states,
the toy k-versus-N study, retrieval views and Grad-CAM attribution."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from halo_policy import cli
from halo_policy.analysis.drift import joint_histogram, js_divergence, marginal_histograms
from halo_policy.analysis.toy import ToyConfig, curriculum_context, make_toy_batch, run_toy
from halo_policy.data.collect import CollectionSpec, collect
from halo_policy.eval import runner
from tests.test_eval import StandInBackbone, make_run

SPARSE = 8  # frames once a stride: these tests do not test the recipe's every-step frames, and run 8x less

TASK = "RetrieveObject-v1"


# --- the statistic -------------------------------------------------------------------------------
def test_js_divergence_bounds_and_symmetry():
    p, q = np.array([1.0, 3.0, 0.0, 0.0]), np.array([0.0, 1.0, 1.0, 2.0])
    assert js_divergence(p, p) == 0.0
    assert js_divergence([1, 0], [0, 1]) == pytest.approx(1.0)  # disjoint: the bound, in base 2
    assert js_divergence(p, q) == pytest.approx(js_divergence(q, p))
    m = 0.5 * (p / p.sum() + q / q.sum())
    naive = 0.5 * sum(a * np.log2(a / b) for a, b in zip(p / p.sum(), m) if a > 0) + \
        0.5 * sum(a * np.log2(a / b) for a, b in zip(q / q.sum(), m) if a > 0)
    assert js_divergence(p, q) == pytest.approx(naive)
    with pytest.raises(ValueError):
        js_divergence([0, 0], [1, 0])


def test_joint_histogram_cells():
    actions = np.array([[-1.0, -1.0], [1.0, 1.0], [0.1, -0.1], [5.0, -5.0]])
    h = joint_histogram(actions, bins=4)
    assert h.shape == (16,) and h.sum() == 4
    assert h[0] == 1 and h[15] == 1 and h[2 * 4 + 1] == 1 and h[3 * 4 + 0] == 1  # out of range: edge bins
    marg = marginal_histograms(actions, bins=4)
    assert marg.shape == (2, 4) and marg.sum(1).tolist() == [4, 4]


# --- toy study -------------------------------------------------------------------------------------
def test_toy_batch_hides_the_answer_among_distractors():
    g = torch.Generator().manual_seed(0)
    entries, answer, keys = make_toy_batch(5, 32, 3, 4, 2, g)
    assert entries.shape == (5, 32, 1 + 4 + 2) and answer.shape == (5, 3)
    for b in range(5):
        assert sorted(torch.nonzero(entries[b, :, 0]).flatten().tolist()) == sorted(keys[b].tolist())
        for bit, pos in enumerate(keys[b].tolist()):  # the key's signed one-hot spells its bit
            assert entries[b, pos, 1 + bit] == 2 * answer[b, bit] - 1
    cfg = ToyConfig(ks=(1,), contexts=(16, 256), bits=(1,), steps=10, curriculum_start=16)
    assert [curriculum_context(cfg, 256, 1, s) for s in (0, 5, 9)] == [16, 256, 256]


def test_toy_cli_trains_the_top_k_backbone(tmp_path, capsys):
    out = tmp_path / "toy.json"
    assert cli.main(["toy", "--k", "1,4", "--context", "16,32", "--bits", "1,2", "--steps", "150",
                     "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "bits 1 (chance 0.500)" in printed and "8 cells in" in printed
    result = json.loads(out.read_text())
    assert result["kind"] == "halo.toy" and len(result["cells"]) == 8
    assert {(c["k"], c["context"], c["bits"]) for c in result["cells"]} == \
        {(k, n, b) for k in (1, 4) for n in (16, 32) for b in (1, 2)}
    easy = [c for c in result["cells"] if c["bits"] == 1 and c["context"] == 16]
    assert max(c["accuracy"] for c in easy) >= 0.9  # one bit among 16 entries is learned
    assert all(0.0 <= c["accuracy"] <= 1.0 and c["steps"] <= 150 for c in result["cells"])
    assert out.with_suffix(".png").stat().st_size > 1000


def test_toy_config_refuses_bad_grids():
    with pytest.raises(ValueError, match="ks"):
        ToyConfig(ks=())
    with pytest.raises(ValueError, match="bits"):
        ToyConfig(bits=(8,), contexts=(4,))
    assert run_toy.__doc__


# --- drift, explain, attribution on a stand-in run --------------------------------------------------
@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("demos")
    collect(CollectionSpec(TASK, "quick", episodes=2, out=out, seed=300, frame_every=SPARSE), progress=False)
    return out


@pytest.fixture()
def stand_in_run(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "load_backbone", lambda name, weights: StandInBackbone(16))
    return make_run(tmp_path / "run", 16, 4, backbone="stand-in", train_seeds=(300, 302))


def test_drift_from_the_demonstrations_initial_states(stand_in_run, demos, tmp_path, capsys):
    out = tmp_path / "drift.json"
    assert cli.main(["drift", "--run", str(stand_in_run), "--task", TASK, "--data", str(demos), "--episodes", "2",
                     "--max-steps", "24", "--out", str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.read_text())
    assert r["kind"] == "halo.drift" and r["num_episodes"] == 2 and f"{r['js_divergence']:.4f}" in printed
    assert [e["seed"] for e in r["episodes"]] == [300, 301]
    assert r["all_same_initial_state"] and all(e["same_initial_state"] for e in r["episodes"])
    assert 0.0 < r["js_divergence"] <= 1.0 and len(r["js_per_dim"]) == 4
    assert r["policy_actions"] == 48 and r["expert_actions"] == sum(e["expert_steps"] for e in r["episodes"])
    assert (np.asarray(r["expert_histograms"]).sum(axis=1) == r["expert_actions"]).all()
    assert r["expert_split_js"] is not None and 0.0 <= r["expert_split_js"] <= 1.0
    lo, hi = r["js_ci95"]
    assert 0.0 <= lo <= hi <= 1.0
    assert out.with_suffix(".png").stat().st_size > 1000
    with pytest.raises(ValueError, match="HeatStove"):
        from halo_policy.analysis.drift import drift

        drift(stand_in_run, task="HeatStove-v1", data=demos, progress=False)


def _reach(selected: set[int], window: int, n_local: int) -> set[int]:
    """Entries whose value can reach the selected ones through the local layers."""
    out = set()
    for i in selected:
        out |= set(range(max(0, i - n_local * (window - 1)), i + 1))
    return out


def test_explain_views_and_hard_gradient_attribution(stand_in_run, tmp_path, capsys):
    out = tmp_path / "explain"
    steps = 128  # 16 queries
    assert cli.main(["explain", "--run", str(stand_in_run), "--task", TASK, "--seed", "5000", "--max-steps",
                     str(steps), "--out", str(out), "--views", "3", "--attribution", "120"]) == 0
    printed = capsys.readouterr().out
    r = json.loads((out / "explain.json").read_text())
    assert r["kind"] == "halo.explain" and len(r["queries"]) == 16 and "Grad-CAM at step 120" in printed
    E = r["entries_per_stride"]
    for q in r["queries"]:
        assert q["memory_entries"] == q["query"] * E
        for layer in q["layers"]:
            for head in layer["heads"]:
                assert len(head) == min(2, q["memory_entries"])  # k = 2 of the visible entries
                assert all(0 <= e["index"] < q["memory_entries"] for e in head)
                assert all(0 < e["weight"] <= 1 for e in head)
                assert all(e["step"] == (e["index"] // E) * 8 for e in head)
    assert 1 <= len(r["views"]) <= 3 and all((out / v["png"]).is_file() for v in r["views"])
    assert (out / r["timeline_png"]).is_file() and "<img" in (out / "explain.html").read_text()

    a = r["attributions"][0]
    assert a["step"] == 120 and a["matches_closed_loop"]  # the replay is the closed loop's computation
    cams = np.asarray(a["cams"])
    assert cams.shape == (16, 2, 2, 2) and (cams >= 0).all()  # frames x cameras x 2x2 token map
    assert sum(a["frame_share"]) == pytest.approx(1.0, abs=1e-4)
    # hard gradient: a past frame reaches the action only through a selected entry (or the query's
    # local window), so frames outside that reach get exactly zero
    q = r["queries"][15]
    selected = {e["index"] for layer in q["layers"] for head in layer["heads"] for e in head}
    window, n_local = 6, 1
    reach = _reach(selected, window, n_local) | set(range(q["memory_entries"] - window, q["memory_entries"]))
    unreachable = [f for f in range(15) if not {f * E, f * E + 1} & reach]
    assert unreachable  # with k = 2 of 45 entries some frames are out of reach: the check is not vacuous
    for f in unreachable:
        assert a["frame_share"][f] == 0.0, f
    assert any(a["frame_share"][f] > 0 for f in range(15) if f not in unreachable)
    assert a["frame_share"][15] > 0  # the current view always counts
    # the training backward (straight-through) reaches entries the forward left out
    from halo_policy.analysis.explain import explain

    st = explain(stand_in_run, seed=5000, out=tmp_path / "st", max_steps=steps, views=1, attribution_steps=[120],
                 gradient="straight-through")["attributions"][0]
    assert st["matches_closed_loop"] and any(st["frame_share"][f] > 0 for f in unreachable)


def test_explain_refuses_a_policy_without_memory(tmp_path, monkeypatch):
    from halo_policy.analysis.explain import explain
    from halo_policy.models.policy import HaloPolicy
    from halo_policy.train.checkpoint import LAST, read_config, save_weights, write_config

    monkeypatch.setattr(runner, "load_backbone", lambda name, weights: StandInBackbone(16))
    run = make_run(tmp_path / "run", 16, 4, backbone="stand-in")
    config = read_config(run)
    config["policy"] |= {"use_memory": False, "attention": "none", "policy": "no_memory"}
    write_config(run, {k: v for k, v in config.items() if k != "format_version"})
    from halo_policy.models.policy import PolicyConfig

    save_weights(run / LAST, HaloPolicy(PolicyConfig(**config["policy"])))
    with pytest.raises(ValueError, match="no memory"):
        explain(run, seed=1)



# --- the feature probe ---------------------------------------------------------------------------
def test_probe_reads_separable_labels_and_not_random_ones():
    from halo_policy.analysis.probe import cv_accuracy

    rng = np.random.default_rng(0)
    y = rng.integers(0, 3, 60)
    x = rng.normal(size=(60, 200)) + np.eye(3)[y] @ rng.normal(size=(3, 200)) * 3
    assert cv_accuracy(x, y) == 1.0
    noise = rng.normal(size=(60, 200))
    assert cv_accuracy(noise, y) < 0.6  # chance is about 1/3: nothing of a test fold's labels leaks in
    with pytest.raises(ValueError, match="too few"):
        cv_accuracy(x[:3], y[:3])


def test_event_onsets_find_the_frame_a_cue_first_shows():
    """Each frame's features show the events so far, or (late) the count of the frame before: the
    probe places every event at its frame in the first case and one frame late in the second."""
    from halo_policy.analysis.probe import event_onsets

    rng = np.random.default_rng(0)
    directions = rng.normal(size=(3, 64)) * 3

    def episodes(lag: int) -> list[dict]:
        eps = []
        for i in range(20):
            steps = np.arange(12) * 8
            events = sorted(int(s) for s in rng.choice(np.arange(4, 88), size=2, replace=False))
            counts = np.array([sum(e < s for e in events) for s in steps])
            shown = np.concatenate([counts[:lag], counts[:len(counts) - lag]]) if lag else counts
            eps.append({"features": directions[shown] + rng.normal(size=(12, 64)) * 0.3, "steps": steps,
                        "event_steps": events, "hidden": {}})
        return eps

    on_time, late = event_onsets(episodes(0), folds=4), event_onsets(episodes(1), folds=4)
    assert on_time["events"] == 40 and on_time["exact"] == 1.0 and on_time["mean_abs_frames"] == 0.0
    assert [b["events"] for b in on_time["by_order"]] == [20, 20]
    assert late["exact"] < 0.2 and late["late"] > 0.8 and late["within_one"] == 1.0
    assert event_onsets([{**e, "event_steps": []} for e in episodes(0)]) is None


def test_box_probe_places_boxes_the_features_encode_and_not_others():
    """Features that carry an object's position (linearly, with noise) give boxes within IoU 0.5;
    features of random noise do no better than the training folds' mean box."""
    from halo_policy.analysis.probe import ridge_boxes

    rng = np.random.default_rng(0)
    mix = rng.normal(size=(2, 300))
    x, noise, y = [], [], []
    for _ in range(15):
        centre = rng.uniform(10, 54, size=(12, 2))
        y.append(np.concatenate([centre - 3, centre + 3], 1).round())
        x.append(centre @ mix + rng.normal(size=(12, 300)) * 0.5)
        noise.append(rng.normal(size=(12, 300)))
    told, blind = ridge_boxes(x, y), ridge_boxes(noise, y)
    assert told["frames"] == 180 and told["episodes"] == 15 and told["box_wh_px"] == [6.0, 6.0]
    assert told["iou50"] > 0.9 and told["mae_px"] < 1.5
    few = ridge_boxes([f[:, :40] for f in x], y)  # more frames than features: the other solver
    assert few["iou50"] > 0.9 and few["mae_px"] < 1.5
    assert blind["iou50"] < 0.1 and blind["mae_px"] > 5 and blind["mean_box_iou50"] == told["mean_box_iou50"]


def test_pixel_reader_learns_a_square_that_moves_and_not_one_it_cannot_see():
    """A square drawn at a random place in every frame is placed on held-out episodes; boxes that have
    nothing to do with the (blank) frames are fitted on the training frames at most."""
    from halo_policy.analysis.probe import pixel_boxes

    rng = np.random.default_rng(0)
    frames, boxes, blank = [], [], []
    for _ in range(10):
        corner = rng.integers(2, 24, size=(16, 2))
        img = np.zeros((16, 32, 32, 3), np.uint8)
        for f, (x, y) in enumerate(corner):
            img[f, y:y + 6, x:x + 6] = 255
        frames.append(img)
        boxes.append(np.concatenate([corner, corner + 6], 1))
        blank.append(np.zeros_like(img))
    seen = pixel_boxes(frames, boxes, iters=400)
    assert seen["test_frames"] == 32 and seen["train_frames"] == 128 and seen["iters"] == 400
    assert seen["iou50"] > 0.6 and seen["mae_px"] < 2
    assert pixel_boxes(blank, boxes, iters=400)["iou50"] < 0.2


def test_shifted_images_keep_their_box_on_the_object():
    import torch

    from halo_policy.analysis.probe import shift_batch

    x = torch.zeros(32, 3, 24, 24)
    x[:, :, 8:12, 10:16] = 1.0  # the object: rows 8-11, columns 10-15
    y = torch.tensor([[10, 8, 16, 12]] * 32)
    moved, boxes = shift_batch(x, y, 5, torch.Generator().manual_seed(0))
    assert moved.shape == x.shape and len({tuple(b) for b in boxes.tolist()}) > 5  # each image its own shift
    for img, (x0, y0, x1, y1) in zip(moved, boxes.tolist()):
        rows, cols = torch.nonzero(img[0] > 0.5, as_tuple=True)
        assert (rows.min(), rows.max() + 1, cols.min(), cols.max() + 1) == (y0, y1, x0, x1)


def test_probe_cli_writes_the_table_json_and_plot(tmp_path, capsys):
    data = tmp_path / "data"
    collect(CollectionSpec(TASK, "quick", episodes=6, out=data, seed=310, frame_every=SPARSE), progress=False)
    out = tmp_path / "probe.json"
    assert cli.main(["probe", "--data", str(data), "--folds", "3", "--pixel-reader", "agentview/cup",
                     "--no-progress"]) == 2
    error = capsys.readouterr().err
    assert "agentview/cup" in error and "agentview/cover0" in error  # the key asked for and those the data has
    assert cli.main(["probe", "--data", str(data), "--folds", "3", "--bins", "2", "--out", str(out),
                     "--pixel-reader", "wrist/cover0", "--pixel-iters", "20", "--pixel-shift", "2", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    result = json.loads(out.read_text())
    assert result["kind"] == "halo.probe" and result["episodes"] == 6 and result["task"] == TASK
    assert set(result["variables"]) == {"target_slot", "events_so_far"}  # num_slots is the same everywhere
    for v in result["variables"].values():
        assert len(v["curve"]["t"]) == len(v["curve"]["accuracy"]) == 3
        assert 0 <= v["decision"]["accuracy"] <= 1 and v["decision"]["chance"] >= 1 / 3
    assert "target_slot" in printed and out.with_suffix(".png").stat().st_size > 0
    onsets = result["event_onsets"]
    assert onsets["events"] >= 6 and 0 <= onsets["exact"] <= onsets["within_one"] <= 1 and "event onsets" in printed
    boxes = result["locations"]  # the slot covers stay in view of the agent camera in every frame
    assert "agentview/cover0" in boxes and "object boxes" in printed
    for r in boxes.values():
        assert r["frames"] >= 20 and 0 <= r["iou50"] <= 1 and 0 <= r["mean_box_iou50"] <= 1 and r["mae_px"] >= 0
    assert set(boxes["wrist/cover0"]["pixel_cnn"]) >= {"iou50", "train_iou50", "mae_px"} and "conv net" in printed
    assert boxes["wrist/cover0"]["pixel_cnn"]["shift"] == 2 and "moved by up to 2 px" in printed
    assert not any("pixel_cnn" in r for k, r in boxes.items() if k != "wrist/cover0")
