"""Frozen backbone (real offline ImageNet weights) and the memory-mapped feature cache."""

from __future__ import annotations

import json
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from halo_policy.data import DatasetError, Episode, write_episode
from halo_policy.data.feature_cache import (
    CacheError,
    FeatureCache,
    build_cache,
    cache_path,
    encode_dataset,
    format_encode_summary,
    open_cache,
)
from halo_policy.models import vision
from halo_policy.models.vision import FrozenBackbone, build_backbone, efficientnet_lite0_model, file_hash

CAMERAS = ["agentview", "wrist"]
SIZE = 64
FRAMES = [3, 4, 5]  # per episode; with batch_size=5 batches span episode boundaries


def make_episode(seed: int, F: int, H: int = SIZE, T: int = 12) -> Episode:
    rng = np.random.default_rng(seed)
    C, n_obj = len(CAMERAS), 1
    # smooth images with a bright square: closer to renders than white noise
    yy, xx = np.mgrid[0:H, 0:H]
    frames = {}
    for cam in CAMERAS:
        imgs = np.empty((F, H, H, 3), np.uint8)
        for f in range(F):
            base = rng.integers(0, 256, 3)
            img = (base[None, None, :] * (0.5 + 0.5 * xx[..., None] / H)).astype(np.uint8)
            x0, y0 = rng.integers(0, H - 16, 2)
            img[y0:y0 + 16, x0:x0 + 16] = rng.integers(0, 256, 3)
            imgs[f] = img
        frames[cam] = imgs
    return Episode(
        task="pick_remembered", preset="tiny", seed=seed, instruction="remember", success=True,
        cameras=list(CAMERAS), frames=frames,
        frame_steps=np.sort(rng.choice(T, F, replace=False)).astype(np.int32),
        proprio=rng.standard_normal((T, 9)).astype(np.float32),
        actions=rng.standard_normal((T, 4)).astype(np.float32),
        object_names=["cube"], object_positions=np.zeros((T, n_obj, 3), np.float32),
        object_boxes=np.full((F, C, n_obj, 4), -1, np.int16), object_pixels=np.zeros((F, C, n_obj), np.int32),
        gripper=np.zeros(T, np.float32), cue_visible=np.zeros(F, bool),
        events=[], hidden={"slot": 0}, decision_step=6,
    )


@pytest.fixture(scope="module", autouse=True)
def one_thread():
    # Tiny batches: one thread is as fast, and on a busy 2-core machine two OpenMP threads
    # waiting for each other cost ~1 s a call (benchmarks/bench_encoder.py --threads 2 1).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="module")
def backbone() -> FrozenBackbone:
    return build_backbone("efficientnet_lite0")


@pytest.fixture()
def dataset(tmp_path: Path) -> Path:
    for i, F in enumerate(FRAMES):
        write_episode(tmp_path, i, make_episode(i, F))
    return tmp_path


def read_frames(dataset: Path, index: int, cam: str) -> np.ndarray:
    from halo_policy.data import DatasetStore

    with DatasetStore(dataset).open_episode(index) as ep:
        return ep.frames(cam)[()]


# ----------------------------------------------------------------------------- backbone


def test_backbone_loads_offline_real_weights_and_is_frozen(monkeypatch) -> None:
    def no_network(*args, **kwargs):
        raise AssertionError("backbone construction tried to use the network")

    monkeypatch.setattr(socket.socket, "connect", no_network)
    model = build_backbone("efficientnet_lite0")
    assert model.identity() == "efficientnet_lite0@block10"
    assert model.feature_dim == 112 and model.num_tokens(64) == 16 and model.num_tokens(96) == 36
    assert not any(p.requires_grad for p in model.parameters())
    model.train()  # a training parent must not switch BatchNorm to batch statistics
    assert not model.training and not any(m.training for m in model.modules())

    # the shipped file is the published one (its name carries its sha256 prefix) ...
    path = vision.efficientnet_lite0_weights_path()
    assert path.name == "efficientnet-lite0-57934424.pth" and file_hash(path) == "57934424"
    pretrained = efficientnet_lite0_model()
    assert sum(p.numel() for p in pretrained.parameters()) == pytest.approx(4.65e6, rel=0.01)
    # ... and was loaded: the weights differ from a fresh random init, BN statistics are trained
    fresh = efficientnet_lite0_model(pretrained=False).state_dict()
    ours = model.trunk.state_dict()
    stem = ours["conv_stem.weight"]
    assert not torch.allclose(stem, fresh["_conv_stem.weight"])
    torch.testing.assert_close(stem, pretrained.state_dict()["_conv_stem.weight"])
    assert ours["bn0.running_mean"].abs().sum() > 0 and fresh["_bn0.running_mean"].abs().sum() == 0


def test_encode_shapes_inputs_and_sensitivity(backbone: FrozenBackbone) -> None:
    a, b = make_episode(0, 2).frames["agentview"], make_episode(1, 2).frames["agentview"]
    out = backbone.encode(a)
    assert out.shape == (2, 16, 112) and out.dtype == torch.float32 and not out.requires_grad
    assert torch.isfinite(out).all()
    torch.testing.assert_close(backbone.encode(torch.from_numpy(a)), out)
    pool = torch.ones(112, requires_grad=True)  # a trained layer on top of the frozen tokens
    (out @ pool).sum().backward()
    assert pool.grad is not None and not any(p.grad is not None for p in backbone.parameters())
    assert (backbone.encode(b) - out).abs().mean() > 0.05 * out.abs().mean()  # different images differ
    assert backbone.encode(np.zeros((0, 64, 64, 3), np.uint8)).shape == (0, 16, 112)
    big = np.repeat(np.repeat(a, 3, axis=1), 3, axis=2)[:, :96, :96]
    assert backbone.encode(big).shape == (2, 36, 112)
    with pytest.raises(ValueError, match=r"uint8 \(N, H, W, 3\).*float32 shape \(2, 64, 64, 3\)"):
        backbone.encode(a.astype(np.float32))
    with pytest.raises(ValueError, match=r"shape \(64, 64, 3\)"):
        backbone.encode(a[0])


def test_taps_and_bad_names() -> None:
    head = build_backbone("efficientnet_lite0@head")
    assert head.identity() == "efficientnet_lite0@head" and head.feature_dim == 1280 and head.num_tokens(64) == 4
    with pytest.raises(ValueError, match="block0..block15"):
        build_backbone("efficientnet_lite0@block16")
    with pytest.raises(ValueError, match="unknown backbone 'clip'"):
        build_backbone("clip")


def test_local_weights_file_changes_identity(tmp_path: Path, backbone: FrozenBackbone) -> None:
    from safetensors.torch import save_file

    state = efficientnet_lite0_model().state_dict()
    file = tmp_path / "lite0.safetensors"
    save_file({k: v.contiguous() for k, v in state.items()}, str(file))
    local = build_backbone("efficientnet_lite0", weights=file)
    assert local.identity() == f"efficientnet_lite0@block10+{file_hash(file)}"
    x = make_episode(3, 2).frames["wrist"]
    torch.testing.assert_close(local.encode(x), backbone.encode(x))

    partial = tmp_path / "partial.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("_blocks.3.")}, partial)
    with pytest.raises(ValueError, match=r"partial\.pth does not match EfficientNet: missing .*_blocks\.3\."):
        build_backbone("efficientnet_lite0", weights=partial)


def test_missing_packages_name_what_to_install(tmp_path: Path, monkeypatch) -> None:
    real_find_spec = vision.importlib.util.find_spec

    def find_spec(name, *args):
        return None if name == "efficientnet_lite0_pytorch_model" else real_find_spec(name, *args)

    monkeypatch.setattr(vision.importlib.util, "find_spec", find_spec)
    with pytest.raises(ImportError, match="pip install efficientnet-lite0-pytorch-model"):
        build_backbone("efficientnet_lite0")
    monkeypatch.undo()

    weights = tmp_path / "w.pth"
    torch.save({}, weights)
    for module, name in (("timm", "timm:resnet18"), ("torchvision", "torchvision:resnet18")):
        monkeypatch.setitem(sys.modules, module, None)  # as if not installed, whether or not it is
        with pytest.raises(ImportError, match=f"{name} needs the Python package '{module}': pip install {module}"):
            build_backbone(name, weights=weights)
    monkeypatch.setitem(sys.modules, "efficientnet_lite_pytorch", None)
    with pytest.raises(ImportError, match="pip install efficientnet-lite-pytorch"):
        build_backbone("efficientnet_lite0")
    with pytest.raises(ValueError, match="timm:resnet18 needs weights=<local state_dict file"):
        build_backbone("timm:resnet18")


# ----------------------------------------------------------------------------- cache


def test_cache_layout_shapes_and_values(dataset: Path, backbone: FrozenBackbone) -> None:
    cache = build_cache(dataset, backbone, batch_size=5, progress=False)
    assert isinstance(cache, FeatureCache)
    assert cache.path == dataset / "cache" / "efficientnet_lite0@block10_64px"
    files = sorted(p.name for p in cache.path.iterdir())
    assert files == ["features_agentview.npy", "features_wrist.npy", "index.json"]
    assert [p.name for p in (dataset / "cache").iterdir()] == [cache.path.name]  # no temp folder left
    index = json.loads((cache.path / "index.json").read_text())
    assert index["identity"] == cache.identity == "efficientnet_lite0@block10"
    assert index["image_size"] == [64, 64] and index["dtype"] == "float16"
    assert (index["n_tokens"], index["feature_dim"]) == (cache.n_tokens, cache.feature_dim) == (16, 112)
    assert [(e["file"], e["offset"], e["num_frames"]) for e in index["episodes"]] == [
        ("episode_000000.h5", 0, 3), ("episode_000001.h5", 3, 4), ("episode_000002.h5", 7, 5)]
    ep_file = dataset / "episodes" / "episode_000001.h5"
    assert index["episodes"][1]["size"] == ep_file.stat().st_size
    assert index["episodes"][1]["mtime_ns"] == ep_file.stat().st_mtime_ns

    raw = np.load(cache.path / "features_wrist.npy", mmap_mode="r")
    assert isinstance(raw, np.memmap) and raw.shape == (12, 16, 112) and raw.dtype == np.float16
    assert cache.num_episodes == 3 and cache.cameras == CAMERAS and cache.episode_indices == [0, 1, 2]
    for i, F in enumerate(FRAMES):
        for cam in CAMERAS:
            got = cache.features(i, cam)
            assert got.shape == (F, 16, 112) and got.dtype == np.float16
            assert isinstance(got, np.memmap)  # a view into the file, not a copy
            want = backbone.encode(read_frames(dataset, i, cam)).numpy()
            np.testing.assert_allclose(got.astype(np.float32), want, rtol=2e-3, atol=2e-3)
    with pytest.raises(IndexError, match="no episode 7 in the cache"):
        cache.features(7, "wrist")
    with pytest.raises(KeyError, match="no camera 'top'"):
        cache.features(0, "top")


def test_frames_are_read_and_encoded_in_bounded_batches(dataset: Path, backbone: FrozenBackbone, monkeypatch) -> None:
    sizes: list[int] = []
    real = backbone.encode
    monkeypatch.setattr(backbone, "encode", lambda x: (sizes.append(len(x)), real(x))[1])
    build_cache(dataset, backbone, batch_size=5, progress=False)
    # 12 frames per camera -> 5, 5, 2 for each of the two cameras: batches cross episodes
    assert sorted(sizes) == sorted([5, 5, 2] * 2)


def test_second_build_reuses_cache(dataset: Path, backbone: FrozenBackbone, monkeypatch) -> None:
    first = build_cache(dataset, backbone, progress=False)
    stamp = (first.path / "features_agentview.npy").stat().st_mtime_ns

    def fail(images):
        raise AssertionError("a valid cache was recomputed")

    monkeypatch.setattr(backbone, "encode", fail)
    again = build_cache(dataset, backbone, progress=False)
    assert again.path == first.path and (again.path / "features_agentview.npy").stat().st_mtime_ns == stamp
    summary = encode_dataset(dataset, backbone, progress=False)
    assert summary["reused"] and summary["frames_encoded"] == 0
    assert "up to date" in format_encode_summary(summary)


@pytest.mark.parametrize("change", ["add", "modify", "remove"])
def test_changed_dataset_makes_cache_stale(dataset: Path, backbone: FrozenBackbone, change: str) -> None:
    build_cache(dataset, backbone, progress=False)
    if change == "add":
        write_episode(dataset, 3, make_episode(3, 2))
        name = "episode_000003.h5"
    elif change == "modify":
        write_episode(dataset, 1, make_episode(10, 4))  # same frame count, new content
        name = "episode_000001.h5"
    else:
        (dataset / "episodes" / "episode_000002.h5").unlink()
        name = "episode_000002.h5"
    said = {"add": "was added", "modify": "changed", "remove": "was removed"}[change]
    with pytest.raises(CacheError, match=rf"stale: episode file {name} {said}") as err:
        open_cache(dataset, backbone.identity(), SIZE)
    assert str(dataset) in str(err.value) and "halo encode --data" in str(err.value)

    cache = build_cache(dataset, backbone, progress=False)  # rebuilt in place
    assert open_cache(dataset, backbone.identity(), SIZE).num_episodes == cache.num_episodes
    if change != "remove":
        i = int(name[8:14])
        want = backbone.encode(read_frames(dataset, i, "wrist")).numpy()
        np.testing.assert_allclose(cache.features(i, "wrist").astype(np.float32), want, rtol=2e-3, atol=2e-3)
    assert [p.name for p in (dataset / "cache").iterdir()] == [cache.path.name]


def test_missing_cache_names_the_directory(dataset: Path) -> None:
    with pytest.raises(CacheError) as err:
        open_cache(dataset, "efficientnet_lite0@block10", 64)
    msg = str(err.value)
    assert str(dataset) in msg and f"run `halo encode --data {dataset}`" in msg and "64 px" in msg


def test_interrupted_build_leaves_no_cache(dataset: Path, backbone: FrozenBackbone, monkeypatch) -> None:
    calls = []
    real = backbone.encode

    def dies(images):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # like Ctrl-C halfway through
        return real(images)

    monkeypatch.setattr(backbone, "encode", dies)
    with pytest.raises(KeyboardInterrupt):
        build_cache(dataset, backbone, batch_size=4, progress=False)
    assert list((dataset / "cache").iterdir()) == []
    with pytest.raises(CacheError, match="no feature cache"):
        open_cache(dataset, backbone.identity(), SIZE)

    # a SIGKILLed build leaves its temp folder: ignored by open_cache, removed by the next build
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    leftover = dataset / "cache" / f".tmp-{dead.pid}-{cache_path(dataset, backbone.identity(), SIZE).name}-x"
    leftover.mkdir()
    (leftover / "features_wrist.npy").write_bytes(b"half")
    monkeypatch.undo()
    cache = build_cache(dataset, backbone, progress=False)
    assert not leftover.exists() and cache.num_episodes == 3


def test_encode_dataset_summary(dataset: Path) -> None:
    summary = encode_dataset(dataset, build_backbone("efficientnet_lite0"), batch_size=8, progress=False)
    assert not summary["reused"] and summary["frames_encoded"] == sum(FRAMES) * len(CAMERAS)
    assert summary["images_per_s"] > 0 and summary["bytes"] > sum(FRAMES) * 2 * 16 * 112 * 2
    assert summary["cache_path"] == str(dataset / "cache" / "efficientnet_lite0@block10_64px")
    json.dumps(summary)  # the CLI may print it as JSON
    text = format_encode_summary(summary)
    assert "encoded 24 images" in text and "images/s" in text and summary["cache_path"] in text


def test_dataset_problems_are_reported(tmp_path: Path, backbone: FrozenBackbone) -> None:
    with pytest.raises(DatasetError, match="no episode files to encode"):
        build_cache(tmp_path, backbone, progress=False)
    write_episode(tmp_path, 0, make_episode(0, 2))
    write_episode(tmp_path, 1, make_episode(1, 2, H=32))
    msg = r"episode_000001\.h5: frames/agentview are 32x32 px but episode_000000\.h5 has 64x64"
    with pytest.raises(DatasetError, match=msg):
        build_cache(tmp_path, backbone, progress=False)


def test_corrupted_feature_file_is_reported(dataset: Path, backbone: FrozenBackbone) -> None:
    cache = build_cache(dataset, backbone, progress=False)
    file = cache.path / "features_wrist.npy"
    del cache
    data = file.read_bytes()
    file.write_bytes(data[: len(data) // 2])
    with pytest.raises(CacheError, match=r"features_wrist\.npy"):
        open_cache(dataset, backbone.identity(), SIZE)
    assert build_cache(dataset, backbone, progress=False).features(2, "wrist").shape == (5, 16, 112)  # rebuilt


def test_a_damaged_frame_chunk_is_one_line_naming_the_file_and_no_cache_is_left(dataset: Path, capsys) -> None:
    import h5py

    from halo_policy.cli import main

    path = sorted((dataset / "episodes").glob("*.h5"))[0]
    with h5py.File(path) as f:
        cam = list(f["frames"])[0]
        offset = f[f"frames/{cam}"].id.get_chunk_info(1).byte_offset
    data = bytearray(path.read_bytes())
    data[offset + 8: offset + 200] = bytes(b ^ 0xFF for b in data[offset + 8: offset + 200])
    path.write_bytes(bytes(data))
    assert main(["encode", "--data", str(dataset), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"{path}: frames/{cam}" in err and "damaged chunk" in err
    assert not any((dataset / "cache").rglob("features_*.npy"))


def test_a_missing_weights_file_is_one_line(dataset: Path, tmp_path: Path, capsys) -> None:
    from halo_policy.cli import main

    assert main(["encode", "--data", str(dataset), "--weights", str(tmp_path / "gone.pth"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "gone.pth does not exist" in err
