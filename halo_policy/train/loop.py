"""One training entry point for every policy: `train(TrainSpec)`; the update step is `train_step`.

Reads the dataset's feature cache (never runs the backbone over the memory), splits by episode,
fits normalisation, then AdamW with linear warm-up and cosine decay, validation every epoch, early
stopping, TensorBoard, atomic checkpoints every epoch, and `resume=True` to continue a killed run
exactly (weights, optimiser, scheduler, RNG streams, early-stopping record).

Under `torchrun --nproc_per_node=N` the same entry point trains with DDP (gloo on CPU, nccl on GPU):
each rank draws its own batches; rank 0 validates, logs and writes checkpoints.
"""

from __future__ import annotations

import dataclasses
import math
import os
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from halo_policy import presets
from halo_policy.data.lock import holds
from halo_policy.models.config import check_field_types, drop_removed
from halo_policy.train import checkpoint as ckpt
from halo_policy.train.dataset import (binary_action_dims, load_episodes, make_batch, normalization_stats,
                                       split_episodes)


VQA_SCHEDULES = ("cotrain", "pretrain")


@dataclass
class TrainConfig:
    lr: float = 5e-4
    batch_size: int = 32
    weight_decay: float = 0.01
    warmup_epochs: int = 2
    epochs: int = 200
    early_stop_epochs: int = 50  # 0: never stop early
    queries_per_episode: int = 64  # query strides sampled per episode in a batch
    proprio_noise: float = 0.005
    augment_copies: int = 2  # photometrically augmented feature caches (halo_policy/data/augment.py)
    val_fraction: float = 0.1
    grad_clip: float = 1.0
    max_minutes: float = 0.0  # > 0: stop after this much training time (checkpointed like the end)
    seed: int = 0
    # VQA co-training (with TrainSpec.vqa): L = L_IL + vqa_weight * L_VQA; 0 is "HALO w/o VQA"
    vqa_weight: float = 0.1
    vqa_questions: int = 8  # questions per episode in a batch, alongside its action queries
    vqa_schedule: str = "cotrain"  # or "pretrain": VQA alone for vqa_pretrain_epochs, then IL alone
    vqa_pretrain_epochs: int = 50

    def __post_init__(self):
        check_field_types(self)
        for name in ("lr", "batch_size", "epochs", "queries_per_episode", "vqa_questions"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name} must be positive, got {getattr(self, name)}")
        if self.vqa_schedule not in VQA_SCHEDULES:
            raise ValueError(f"TrainConfig.vqa_schedule must be one of {VQA_SCHEDULES}, got {self.vqa_schedule!r}")
        for name in ("vqa_weight", "max_minutes"):
            if getattr(self, name) < 0:
                raise ValueError(f"TrainConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.early_stop_epochs < 0:
            raise ValueError(f"TrainConfig.early_stop_epochs must be >= 0 (0: never stop early), got "
                             f"{self.early_stop_epochs}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"TrainConfig.val_fraction must be in [0, 1), got {self.val_fraction}")

    @classmethod
    def from_saved(cls, saved: dict) -> "TrainConfig":
        """The training settings a run saved, for --resume: a removed setting is dropped where the run
        left it off; a ValueError names one the run was trained with (PolicyConfig.from_saved's rule)."""
        return cls(**drop_removed(saved, REMOVED_TRAIN_OPTIONS))


# training settings removed with the option they trained (models/config.py REMOVED_OPTIONS): name ->
# (the value that left it off, the study)
REMOVED_TRAIN_OPTIONS = {"object_weight": (0.0, "docs/experiments/2026-12-returntocontainer-corrections-v0.md")}


# quick: minutes on 2 CPU cores (many short epochs over 50 demonstrations); paper: the paper's table.
TRAIN_PRESETS = {name: TrainConfig(**fields) for name, fields in presets.TRAIN.items()}  # why: presets.py


@dataclass
class TrainSpec:
    data: Path
    out: Path
    policy: str = "halo"
    preset: str = "quick"
    backbone: str = "efficientnet_lite0"
    backbone_weights: str | None = None
    resume: bool = False
    progress: bool = True
    train_overrides: dict = field(default_factory=dict)
    policy_overrides: dict = field(default_factory=dict)
    vqa: Path | None = None  # question file from `halo vqa` (co-training)
    device: str = "auto"  # auto (CUDA when present), cpu, cuda or cuda:N; under torchrun, cuda:LOCAL_RANK


def resolve_device(name: str) -> torch.device:
    """`auto`, `cpu`, `cuda` or `cuda:N` -> the device, or a ValueError naming what is missing. Under
    torchrun each rank takes the GPU of its LOCAL_RANK."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cpu":
        return torch.device("cpu")
    if not (name == "cuda" or (name.startswith("cuda:") and name[5:].isdigit())):
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {name!r}")
    if not torch.cuda.is_available():
        raise ValueError(f"--device {name}: no CUDA device here (torch {torch.__version__}); use --device cpu")
    if "LOCAL_RANK" in os.environ:  # torchrun: one GPU per rank
        index = int(os.environ["LOCAL_RANK"])
    else:
        index = int(name[5:]) if name.startswith("cuda:") else 0
    if index >= torch.cuda.device_count():
        raise ValueError(f"--device {name}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    torch.cuda.set_device(index)
    return torch.device("cuda", index)


def dist_info() -> tuple[int, int]:
    """(rank, world size); (0, 1) outside a process group."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def setup_distributed(device: torch.device | None = None) -> tuple[int, int]:
    """Join the process group when started by torchrun (RANK/WORLD_SIZE set); else single process.
    nccl where the model is on a GPU, gloo on the CPU (a CUDA machine training on its CPU too)."""
    if "RANK" in os.environ and "WORLD_SIZE" in os.environ and not dist.is_initialized():
        dist.init_process_group("nccl" if device is not None and device.type == "cuda" else "gloo")
    return dist_info()


def to_device(batch: dict, device: torch.device) -> dict:
    return batch if device.type == "cpu" else {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def _lr_factor(step: int, warmup: int, total: int) -> float:
    if step < warmup:
        return (step + 1) / warmup
    progress = (step - warmup) / max(1, total - warmup)
    return 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))


def loss_weights(cfg: TrainConfig, epoch: int) -> tuple[float, float]:
    """(il_weight, vqa_weight) at `epoch`: co-training mixes both; pretrain-then-finetune answers
    questions alone first, then imitates alone."""
    if cfg.vqa_schedule == "pretrain":
        return (0.0, 1.0) if epoch < cfg.vqa_pretrain_epochs else (1.0, 0.0)
    return 1.0, cfg.vqa_weight


def train_step(model, batch, optimizer, scheduler, grad_clip: float, il_weight: float = 1.0,
               vqa_weight: float = 0.0, device: torch.device = torch.device("cpu")) -> dict:
    model.train()
    # bf16 autocast on a GPU (the weights and the optimiser stay float32); the CPU runs float32
    with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
        loss, metrics = model(to_device(batch, device), vqa_weight=vqa_weight, il_weight=il_weight)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    metrics["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip))
    optimizer.step()
    scheduler.step()
    return metrics


@torch.no_grad()
def validate(model, episodes, cfg: TrainConfig, policy_cfg, seed: int, device: torch.device = torch.device("cpu")
             ) -> float:
    """Mean validation loss at fixed query strides (the same every epoch: comparable numbers), at
    the stride only, as the closed loop queries."""
    model.eval()
    rng = np.random.default_rng(seed)
    losses = []
    for i in range(0, len(episodes), cfg.batch_size):
        batch = make_batch(episodes[i:i + cfg.batch_size], rng, policy_cfg.stride, policy_cfg.horizon,
                           cfg.queries_per_episode, strided_queries=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            losses.append(float(model(to_device(batch, device))[0]))
    return float(np.mean(losses)) if losses else float("nan")


RESUME_OVERRIDES = ("max_minutes",)  # training settings a resumed run takes from the command line


def resume_ignores(saved: dict, spec: TrainSpec) -> list[str]:
    """The settings on the command line that differ from a saved run's and that --resume will not take."""
    train = [f"{k}={v}" for k, v in spec.train_overrides.items()
             if k not in RESUME_OVERRIDES and saved["train"].get(k) != v]
    policy = [f"policy option {k}={v}" for k, v in spec.policy_overrides.items() if saved["policy"].get(k) != v]
    return train + policy


@holds(lambda spec: spec.out, "halo train")
def train(spec: TrainSpec) -> dict:
    from halo_policy.data.feature_cache import build_cache
    from halo_policy.models.policy import HaloPolicy
    from halo_policy.models.registry import policy_config
    from halo_policy.models.vision import build_backbone

    device = resolve_device(spec.device)
    rank, world = setup_distributed(device)
    presets.check(spec.preset)
    out = Path(spec.out)
    if spec.resume:
        saved = ckpt.read_config(out)
        # the run goes on as it was configured; only its time budget may be raised (a run stopped by
        # `max_minutes` then continues toward its epochs, on the same schedule)
        try:
            cfg = TrainConfig.from_saved(saved["train"] | {k: v for k, v in spec.train_overrides.items()
                                                           if k in RESUME_OVERRIDES})
        except ValueError as e:
            raise ckpt.CheckpointError(f"{out / ckpt.CONFIG}: {e}") from None
        if rank == 0 and asdict(cfg) != saved["train"]:
            ckpt.write_config(out, saved | {"train": asdict(cfg)})
        ignored = resume_ignores(saved, spec)
        if ignored and rank == 0:
            warnings.warn(f"--resume continues {out} with its saved settings and ignores {', '.join(ignored)}; only "
                          + ", ".join("--" + k.replace("_", "-") for k in RESUME_OVERRIDES) + " may change",
                          stacklevel=2)
        policy_cfg_dict = saved["policy"]
        if saved.get("vqa") and spec.vqa is None:
            spec = dataclasses.replace(spec, vqa=Path(saved["vqa"]))
        if saved["data"]["dir"] != str(Path(spec.data).resolve()):
            raise ValueError(f"--resume: {out} was trained on {saved['data']['dir']}, not {spec.data}")
    else:
        if ckpt.trainer_state_path(out) is not None:
            raise ValueError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        base = TRAIN_PRESETS[spec.preset]
        cfg = TrainConfig(**(asdict(base) | spec.train_overrides))

    # data: the frozen backbone runs once over the stored frames (or not at all when cached)
    backbone = build_backbone(spec.backbone, spec.backbone_weights)
    if device.type != "cpu":  # frames not yet in the cache are encoded on the GPU too
        backbone.to(device)
    from halo_policy.data.store import DatasetStore

    manifest = DatasetStore(spec.data).read_manifest()
    if not manifest.get("task"):  # the run would record no task: it could not be evaluated
        raise ValueError(f"{spec.data} has no dataset.json naming its task (one `halo collect` or `halo data "
                         "import` writes); a run trained on it could not be evaluated")
    image_size = int(manifest.get("image_size", 64))
    cache = build_cache(spec.data, backbone, progress=spec.progress and rank == 0)
    if spec.resume:
        from halo_policy.models.config import PolicyConfig

        policy_cfg = PolicyConfig.from_saved(policy_cfg_dict)
    else:
        policy_cfg = policy_config(spec.policy, spec.preset, feature_dim=cache.feature_dim,
                                   n_tokens=cache.n_tokens, **spec.policy_overrides)
    from halo_policy.data.augment import AugmentedBackbone

    augmented = [build_cache(spec.data, AugmentedBackbone(backbone, k), progress=spec.progress and rank == 0)
                 for k in range(cfg.augment_copies)]
    episodes = load_episodes(spec.data, cache, policy_cfg.stride, policy_cfg.max_text_tokens,
                             augmented_caches=augmented, oracle=policy_cfg.oracle_dim > 0,
                             keyframes=policy_cfg.keyframes_only, memory_input=policy_cfg.memory_input)
    train_eps, val_eps = split_episodes(episodes, cfg.val_fraction, cfg.seed)
    if spec.resume:  # the run goes on with the episodes it trained and validated on, or not at all
        _check_split(out, saved["data"], train_eps, val_eps)
    if not spec.resume:  # sizes and gripper-like dims from the data, unless set explicitly
        found = {"proprio_dim": int(episodes[0].proprio.shape[1]), "action_dim": int(episodes[0].actions.shape[1]),
                 "num_cameras": len(episodes[0].cameras), "binary_actions": binary_action_dims(episodes)}
        if policy_cfg.memory_input != "images":
            found["memory_input_dim"] = int(episodes[0].memory_input.shape[2])
        policy_cfg = dataclasses.replace(policy_cfg, **{k: v for k, v in found.items()
                                                         if k not in spec.policy_overrides})
    vocab = None
    if spec.vqa is not None:
        from halo_policy.train.vqa_data import attach_vqa

        vocab, answer_tokens = attach_vqa(spec.vqa, spec.data, episodes, train_eps, policy_cfg.max_text_tokens)
        if not spec.resume:
            policy_cfg = dataclasses.replace(policy_cfg, answer_vocab=len(vocab), max_answer_tokens=answer_tokens)

    torch.manual_seed(cfg.seed)
    model = HaloPolicy(policy_cfg)
    model.set_normalization(**normalization_stats(train_eps))
    if vocab is not None:
        model.answer_ids.copy_(torch.tensor(vocab.ids))
    model.to(device)
    steps_per_epoch = max(1, math.ceil(len(train_eps) / (cfg.batch_size * world)))
    total_steps = steps_per_epoch * cfg.epochs
    # fused: one kernel over all parameters; on one CPU thread the per-tensor loop took ~13% of a step
    optimizer = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, fused=True)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: _lr_factor(s, cfg.warmup_epochs * steps_per_epoch, total_steps))
    state = {"epoch": 0, "step": 0, "best_val": float("inf"), "best_epoch": -1, "train_seconds": 0.0,
             "rng": np.random.default_rng([cfg.seed, rank]).bit_generator.state}
    if spec.resume:
        state_path = ckpt.trainer_state_path(out)
        if state_path is None:
            raise ckpt.CheckpointError(f"cannot resume: {out / ckpt.STATE} is missing")
        saved_state = ckpt.load_trainer_state(state_path)
        ckpt.load_resume_weights(out, saved_state, model)
        optimizer.load_state_dict(saved_state["optimizer"])
        scheduler.load_state_dict(saved_state["scheduler"])
        torch.set_rng_state(saved_state["torch_rng"])
        state = saved_state["loop"]
        if world > 1:
            state["rng"] = saved_state["rank_rngs"][rank]
    train_model = model
    if world > 1:
        train_model = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    if rank == 0 and not spec.resume:
        ckpt.write_config(out, {
            "policy": policy_cfg.to_dict(), "train": asdict(cfg),
            "vqa": None if spec.vqa is None else str(Path(spec.vqa).resolve()),
            "data": {"dir": str(Path(spec.data).resolve()), "task": manifest.get("task"),
                     "preset": manifest.get("preset"), "image_size": image_size,
                     "cameras": list(episodes[0].cameras),  # the policy's inputs, in order (eval, deploy)
                     # the query offsets the policy saw in training: `halo eval --replan` checks it
                     "frame_every": manifest.get("frame_every"),
                     # what a deployment needs without the dataset beside the run (deploy.py)
                     "fps": float(manifest.get("fps", 10.0)), "instruction": _first_instruction(spec.data),
                     "backbone": {"name": spec.backbone, "weights": spec.backbone_weights,
                                  "identity": cache.identity},
                     "train_seeds": [int(manifest.get("seed", 0)),
                                     int(manifest.get("seed", 0)) + int(manifest.get("episodes", len(episodes)))],
                     "train_episodes": [e.index for e in train_eps], "val_episodes": [e.index for e in val_eps]},
        })
    writer = _tensorboard(out) if rank == 0 else None
    rng = np.random.default_rng()
    rng.bit_generator.state = state["rng"]
    started = time.perf_counter() - state["train_seconds"]
    bar = tqdm(total=cfg.epochs, initial=state["epoch"], desc=f"train {policy_cfg.policy}", unit="epoch",
               disable=not (spec.progress and rank == 0))
    stop_reason = "epochs"
    while state["epoch"] < cfg.epochs:
        for _ in range(steps_per_epoch):
            idx = rng.choice(len(train_eps), size=min(cfg.batch_size, len(train_eps)), replace=False)
            batch = make_batch([train_eps[i] for i in idx], rng, policy_cfg.stride, policy_cfg.horizon,
                               cfg.queries_per_episode, cfg.proprio_noise, augment=True,
                               questions=cfg.vqa_questions if vocab is not None else 0)
            il_w, vqa_w = loss_weights(cfg, state["epoch"]) if vocab is not None else (1.0, 0.0)
            metrics = train_step(train_model, batch, optimizer, scheduler, cfg.grad_clip, il_w, vqa_w, device)
            state["step"] += 1
            if writer:
                for name, value in metrics.items():
                    writer.add_scalar(f"train/{name}", value, state["step"])
                writer.add_scalar("train/lr", scheduler.get_last_lr()[0], state["step"])
        state["epoch"] += 1
        state["train_seconds"] = time.perf_counter() - started
        state["rng"] = rng.bit_generator.state
        if rank == 0:
            val = validate(model, val_eps, cfg, policy_cfg, cfg.seed, device) if val_eps else metrics["l1"]
            writer.add_scalar("val/l1", val, state["step"])
            if val < state["best_val"]:
                state["best_val"], state["best_epoch"] = val, state["epoch"]
                ckpt.save_weights(out / ckpt.BEST, model)
            bar.set_postfix(train=f"{metrics['l1']:.4f}", val=f"{val:.4f}", best=state["best_epoch"])
        _checkpoint(out, model, optimizer, scheduler, state, rank, world)
        bar.update()
        stop = None
        pretraining = vocab is not None and loss_weights(cfg, state["epoch"] - 1)[0] == 0.0
        if pretraining:  # imitation has not started: nothing to stop early on
            state["best_val"], state["best_epoch"] = float("inf"), state["epoch"]
        elif cfg.early_stop_epochs and state["epoch"] - state["best_epoch"] >= cfg.early_stop_epochs:
            stop = "early_stop"
        elif cfg.max_minutes and state["train_seconds"] > cfg.max_minutes * 60:
            stop = "time_budget"
        if world > 1:  # rank 0 validates and decides; every rank must leave the loop together
            decision = [stop, state["best_val"], state["best_epoch"]]
            dist.broadcast_object_list(decision, src=0)
            stop, state["best_val"], state["best_epoch"] = decision
        if stop:
            stop_reason = stop
            break
    bar.close()
    if writer:
        writer.close()
    checksum = float(sum(p.detach().double().sum() for p in model.parameters()))
    ranks_equal = True
    if world > 1:  # DDP keeps replicas equal; check it rather than trust it
        sums = [None] * world
        dist.all_gather_object(sums, checksum)
        ranks_equal = all(abs(s - sums[0]) <= 1e-9 * max(1.0, abs(sums[0])) for s in sums)
    return {"param_checksum": checksum, "ranks_equal": ranks_equal, "epochs": state["epoch"], "steps": state["step"], "best_val_l1": state["best_val"],
            "best_epoch": state["best_epoch"], "train_seconds": state["train_seconds"], "stop": stop_reason,
            "train_episodes": len(train_eps), "val_episodes": len(val_eps), "world_size": world,
            "params": sum(p.numel() for p in model.parameters())}


def _checkpoint(out, model, optimizer, scheduler, state, rank, world) -> None:
    rank_rngs = None
    if world > 1:  # each rank's batch stream, so a resumed DDP run draws the same batches
        rank_rngs = [None] * world
        dist.all_gather_object(rank_rngs, state["rng"])
    if rank != 0:
        return
    ckpt.save_weights(out / ckpt.LAST, model)
    # the weights travel inside the trainer state too: one file, written atomically, holds everything
    # --resume reads, so a kill between the two writes cannot pair one epoch's weights with another's
    # optimiser (last.safetensors is the copy `halo eval --weights last` reads)
    ckpt.save_trainer_state(out / ckpt.STATE, {
        "model": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
        "torch_rng": torch.get_rng_state(), "loop": dict(state), "rank_rngs": rank_rngs})
    (out / ckpt.LEGACY_STATE).unlink(missing_ok=True)  # a run resumed from an older version's state


def _first_instruction(data) -> str | None:
    """The instruction of the dataset's first episode (what a deployment says to the policy)."""
    from halo_policy.data.store import DatasetStore, open_episode

    paths = DatasetStore(data).episode_paths()
    if not paths:
        return None
    with open_episode(paths[0]) as ep:
        return ep.instruction


def _check_split(out: Path, saved_data: dict, train_eps, val_eps) -> None:
    """Refuse to resume where the dataset's episodes, or their split, differ from the run's start (a
    changed dataset would silently train on what was validated on)."""
    now = {"train_episodes": [e.index for e in train_eps], "val_episodes": [e.index for e in val_eps]}
    for key, episodes in now.items():
        before = saved_data.get(key)
        if before is not None and list(before) != episodes:
            gone, new = sorted(set(before) - set(episodes)), sorted(set(episodes) - set(before))
            change = "; ".join([f"lost {gone}"] * bool(gone) + [f"gained {new}"] * bool(new)) or "reordered"
            raise ckpt.CheckpointError(f"cannot resume {out}: the dataset changed since the run started (its "
                                       f"{key.replace('_', ' ')}: {change}); train a new run, or restore the dataset")


def _tensorboard(out: Path):
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(out / "tb"))
