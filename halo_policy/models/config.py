"""The policy's configuration: every field a run saves in its `config.json` (`PolicyConfig.to_dict`),
checked when it is built, and read back by `PolicyConfig.from_saved` from runs of earlier versions."""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass, fields

from halo_policy.models.attention import attention_names

def check_field_types(config) -> None:
    """Each field of a config dataclass of the type its default has, or one ValueError naming it: a
    `--policy-option k=abc` or `window=null` would otherwise fail deep inside, and a switch given as
    text ("False" is truthy) would silently stay on. Floats take ints; tuples take lists."""
    name = type(config).__name__
    for f in fields(config):
        value, default = getattr(config, f.name), f.default
        if isinstance(default, bool):
            ok, kind = isinstance(value, bool), "true or false"
        elif isinstance(default, int):
            ok, kind = isinstance(value, numbers.Integral) and not isinstance(value, bool), "a whole number"
        elif isinstance(default, float):
            ok, kind = isinstance(value, numbers.Real) and not isinstance(value, bool), "a number"
        elif isinstance(default, str):
            ok, kind = isinstance(value, str), "text"
        elif isinstance(default, tuple):
            ok, kind = isinstance(value, (tuple, list)), "a list"
        else:
            continue
        if not ok:
            raise ValueError(f"{name}.{f.name} must be {kind}, got {value!r}")


# where the hand velocity sits in our envs' proprioception (envs/base.py: xyz, velocity xyz, gap, grip)
PROPRIO_VELOCITY = (3, 4, 5)


@dataclass
class PolicyConfig:
    policy: str = "halo"
    attention: str = "topk"  # retrieval layers: topk (HALO), full (Standard Transformer), none
    use_memory: bool = True  # False: the same network with an empty memory (the reactive control)
    d_model: int = 128
    n_heads: int = 4
    n_local_layers: int = 4
    n_retrieval_layers: int = 2
    window: int = 24  # entries a local layer sees (8 strides of 3 entries)
    k: int = 8
    horizon: int = 32
    stride: int = 8
    action_dim: int = 4
    proprio_dim: int = 8
    num_cameras: int = 2
    feature_dim: int = 0  # of the frozen backbone's tokens; set from the cache
    n_tokens: int = 0
    text_buckets: int = 8192  # Qwen3 ids hashed into this many learned embeddings
    max_text_tokens: int = 48
    dropout: float = 0.1
    # inputs that can become shortcuts in imitation (a policy that copies its own recent motion or
    # keys its behaviour on the clock instead of on what it sees); each can be switched off
    use_velocity: bool = True  # hand velocity in the proprioception
    use_time: bool = True  # time-step embeddings on entries and query tokens
    # an experiment (docs/experiments/2026-12-24-time-codes.md): time enters only as rotary codes in
    # the attention (models/attention.py `rotate`), so a query knows how long ago an entry was written
    # but not how long the episode has run; the additive time-step embeddings are off
    rotary_time: bool = False
    action_entries: bool = True  # one memory entry per stride for the executed actions
    # action dims the data only ever sets to -1 or +1 (a gripper command): the closed loop executes
    # the sign of the prediction, since a regressed value between the two is a half-closed gripper
    binary_actions: tuple[int, ...] = ()
    # VQA text head (models/text_head.py): 0 = none; else the size of the answer vocabulary
    answer_vocab: int = 0
    max_answer_tokens: int = 24  # decoder length; training sets it from the question file
    # the `oracle` control: > 0 feeds the privileged hidden variable (Task.oracle_features, this many
    # numbers) into every query's readout token
    oracle_dim: int = 0
    # the `hand_designed` memory: retrieval sees only keyframe entries (envs/keyframes.py); the local
    # layers still see the recent window
    keyframes_only: bool = False
    # what the memory's camera entries hold: "images" (the backbone's features), or per-camera vectors
    # from the annotations (baselines/memory_inputs.py): "objects" (sam2act_pp), "text" (remember);
    # training sets memory_input_dim from the data
    memory_input: str = "images"
    memory_input_dim: int = 0
    # a learned embedding of each backbone token's place in the image, added before the pooling:
    # without it the pooled camera embedding is a weighted mean that cannot say *where* the block or
    # the lit slot is (runs saved before it existed load with False)
    token_positions: bool = True
    # spatial-softmax keypoints per camera (robomimic's visual core; 0: none): each a learned score
    # map over the token grid whose expected (x, y) joins the camera embedding. Frozen features place
    # the block only to within a token (16 px); these interpolate between tokens. ReturnToContainer,
    # 50 demonstrations: the first grasp succeeds 26 times in 50 instead of 7
    # (docs/experiments/2026-12-hand-localisation-v0.md)
    keypoints: int = 32
    # the hand's proprioception in the memory's camera entries (the query step always has it). A
    # history of hand positions lets a policy extrapolate the demonstrated path instead of looking
    # where the object is (the copycat problem of imitation from history)
    memory_proprio: bool = True
    # a VQA question's named frames ("by frame 13") enter its tokens at the time code of that frame's
    # step, through a learned projection (train/vqa_data.py frame_reference_steps): the question's
    # own digits, pooled, hardly tell 13 from 31, and the memory entries are told apart by time
    frame_refs: bool = True

    def __post_init__(self):
        check_field_types(self)
        if self.attention not in attention_names():
            raise ValueError(f"PolicyConfig.attention must be one of {attention_names()}, got {self.attention!r}")
        for name in ("d_model", "n_heads", "window", "k", "horizon", "stride", "feature_dim", "n_tokens"):
            if getattr(self, name) <= 0:
                raise ValueError(f"PolicyConfig.{name} must be positive, got {getattr(self, name)}")
        if self.horizon < self.stride:
            raise ValueError(f"PolicyConfig.horizon ({self.horizon}) must cover a stride ({self.stride}): "
                             "the closed loop executes `stride` actions of each chunk")
        if not self.use_velocity and self.proprio_dim <= max(PROPRIO_VELOCITY):
            raise ValueError(f"PolicyConfig.use_velocity=False drops proprio dims {PROPRIO_VELOCITY}, "
                             f"but proprio_dim is {self.proprio_dim}")
        self.binary_actions = tuple(int(i) for i in self.binary_actions)
        if any(not 0 <= i < self.action_dim for i in self.binary_actions):
            raise ValueError(f"PolicyConfig.binary_actions {self.binary_actions} must index the {self.action_dim} "
                             "action dims")
        if self.memory_input not in ("images", "objects", "text"):
            raise ValueError(f"PolicyConfig.memory_input must be images, objects or text, got {self.memory_input!r}")
        if self.d_model % self.n_heads:
            raise ValueError(f"PolicyConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")

    @property
    def entries_per_stride(self) -> int:
        return self.num_cameras + int(self.action_entries)

    @property
    def tokens_per_step(self) -> int:
        return 1 + self.num_cameras + 1  # instruction, cameras, readout

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_saved(cls, saved: dict) -> "PolicyConfig":
        """The config a run saved; fields added since then take the value the run was trained with,
        options removed since then are dropped where the run left them off. Raises a ValueError naming
        the fields this version does not know (a run saved by another one), or a removed option the
        run was trained with."""
        saved = drop_removed(saved, REMOVED_OPTIONS)
        unknown = sorted(set(saved) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"the saved policy config has fields this version of halo-policy does not know: "
                             f"{', '.join(unknown)} (saved by another version?)")
        return cls(**({"token_positions": False, "keypoints": 0, "frame_refs": False} | saved))


# a removed option's setting that acted only with its switch on (pixel_size with pixel_keypoints,
# box_reader_iters with box_reader): any saved value loads, since the switch's own entry refuses the
# runs that used the option
ANY_VALUE = object()


def drop_removed(saved: dict, removed: dict) -> dict:
    """`saved` without the `removed` options (name -> (off value, study)) it left off; a ValueError
    names one the run was trained with."""
    saved = dict(saved)
    for name, (off, record) in removed.items():
        if name in saved and off is not ANY_VALUE and saved[name] != off:
            raise ValueError(f"the run was trained with {name}, an option removed after its study "
                             f"({record}) found it did not help; retrain it without the option")
        saved.pop(name, None)
    return saved


# options the experiments record found no help in, and deleted: name -> (the value that left it off,
# the study). Runs that left them off still load
BOX_READER = "docs/experiments/2026-12-vqa-box-reader-v0.md"
CORRECTIONS = "docs/experiments/2026-12-returntocontainer-corrections-v0.md"
REMOVED_OPTIONS = {
    "text_tokens": (1, "docs/experiments/2026-12-vqa-text-tokens-v0.md"),
    "memory_dropout": (0.0, "docs/experiments/2026-12-returntocontainer-action-entries-v0.md"),
    "entry_deltas": (False, "docs/experiments/2026-12-vqa-memorised-not-read-v0.md"),
    "text_layers": (0, "docs/experiments/2026-12-vqa-text-layers-v0.md"),
    "object_dim": (0, CORRECTIONS),
    "pixel_keypoints": (0, CORRECTIONS),
    "pixel_size": (ANY_VALUE, CORRECTIONS),
    "box_reader": (False, BOX_READER),
    **{name: (ANY_VALUE, BOX_READER) for name in ("box_reader_iters", "box_reader_shift", "box_reader_size",
                                                 "box_reader_objects", "box_reader_stems")},
    "box_copy": (False, "docs/experiments/2026-12-vqa-box-copy-other-tasks-v0.md"),
    "box_relation": (False, "docs/experiments/2026-12-vqa-box-relation-third-v0.md"),
}
