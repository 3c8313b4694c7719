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
    # self-attention blocks over the question's (or instruction's) tokens before the pooling, so each
    # token is read in its context: on HeatStove (two seeds) it lifted counting, events and time
    # frames by 2-15 points, on RetrieveObject it cost 9 points of counting
    # (docs/experiments/2026-12-vqa-text-layers-v0.md)
    text_layers: int = 0
    # auxiliary object loss (TrainConfig.object_weight): > 0 adds a head that predicts, from each
    # query's readout, this many numbers: the annotated objects' positions from the hand
    # (train/dataset.py object_offsets). Training sets it from the data; the closed loop ignores it
    object_dim: int = 0
    # learned keypoints on the raw frames, downsampled to pixel_size (0: none): per camera a small
    # conv net scores every pixel and a spatial softmax gives each keypoint's expected (x, y). The
    # frozen tokens are 16 px apart; on ReturnToContainer the hand closed 3-5 cm off the block in y
    # while the block filled a quarter of the wrist view. Needs the frames (PIXELS batch keys)
    pixel_keypoints: int = 0
    pixel_size: int = 32
    # the hand's proprioception in the memory's camera entries (the query step always has it). A
    # history of hand positions lets a policy extrapolate the demonstrated path instead of looking
    # where the object is (the copycat problem of imitation from history)
    memory_proprio: bool = True
    # a VQA question's named frames ("by frame 13") enter its tokens at the time code of that frame's
    # step, through a learned projection (train/vqa_data.py frame_reference_steps): the question's
    # own digits, pooled, hardly tell 13 from 31, and the memory entries are told apart by time
    frame_refs: bool = True
    # a box reader (models/box_reader.py): a conv net on the full frames, fitted on the training
    # episodes' annotated boxes before the policy trains (box_reader_iters steps, each frame shifted
    # by up to box_reader_shift px), then frozen; a projection of each camera's read boxes joins that
    # camera's embedding. The frozen token grid places 3-5 look-alike blocks no better than their mean
    # box (docs/analysis.md). Training sets the slots: the objects, and the stems numbered by place
    box_reader: bool = False
    box_reader_iters: int = 1500
    box_reader_shift: int = 8
    box_reader_size: int = 0
    box_reader_objects: tuple[str, ...] = ()
    box_reader_stems: tuple[str, ...] = ()
    # with the box reader, the text head writes each box of an answer as one copy token, and a
    # pointer picks which memory read it copies (models/box_copy.py): written as digits, the read
    # boxes stayed at the blind baseline even on the training episodes (docs/experiments/2026-12-vqa-box-copy-v0.md)
    box_copy: bool = False
    # with the copy, two more pointers pick the reads of the two objects a left/right (above/below)
    # question names, in each camera, and the difference of their centres adds to the answer's logits
    # (models/box_copy.py): with the copy alone those answers stayed at blind on HeatStove; with it
    # they reach 0.99 there (docs/experiments/2026-12-vqa-box-relation-v0.md)
    box_relation: bool = False

    def __post_init__(self):
        check_field_types(self)
        if self.attention not in attention_names():
            raise ValueError(f"PolicyConfig.attention must be one of {attention_names()}, got {self.attention!r}")
        for name in ("d_model", "n_heads", "window", "k", "horizon", "stride", "feature_dim", "n_tokens",
                     "pixel_size"):
            if getattr(self, name) <= 0:
                raise ValueError(f"PolicyConfig.{name} must be positive, got {getattr(self, name)}")
        if self.text_layers < 0:
            raise ValueError(f"PolicyConfig.text_layers must be 0 or more, got {self.text_layers}")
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
        self.box_reader_objects = tuple(self.box_reader_objects)
        self.box_reader_stems = tuple(self.box_reader_stems)
        if self.box_reader and self.memory_input != "images":
            raise ValueError(f"PolicyConfig.box_reader reads the frames into image memory entries, not "
                             f"memory_input={self.memory_input!r}")
        if self.box_reader and self.pixel_keypoints:
            raise ValueError("PolicyConfig.box_reader and pixel_keypoints both read the frames; choose one")
        if self.box_copy and not self.box_reader:
            raise ValueError("PolicyConfig.box_copy copies the box reader's reads; set box_reader=true as well")
        if self.box_relation and not self.box_copy:
            raise ValueError("PolicyConfig.box_relation points at reads as the box copy does; set box_copy=true as well")
        if self.d_model % self.n_heads:
            raise ValueError(f"PolicyConfig.d_model ({self.d_model}) must be divisible by n_heads ({self.n_heads})")

    def frame_pixels(self, image_size: int) -> int:
        """The size the policy reads the frames at (0: it does not read them)."""
        if self.pixel_keypoints:
            return self.pixel_size
        return image_size if self.box_reader else 0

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
        saved = dict(saved)
        for name, (off, record) in REMOVED_OPTIONS.items():
            if name in saved and saved.pop(name) != off:
                raise ValueError(f"the run was trained with {name}, an option removed after its study "
                                 f"({record}) found it did not help; retrain it without the option")
        unknown = sorted(set(saved) - {f.name for f in fields(cls)})
        if unknown:
            raise ValueError(f"the saved policy config has fields this version of halo-policy does not know: "
                             f"{', '.join(unknown)} (saved by another version?)")
        return cls(**({"token_positions": False, "keypoints": 0, "frame_refs": False} | saved))


# options the experiments record found no help in, and deleted: name -> (the value that left it off,
# the study). Runs that left them off still load
REMOVED_OPTIONS = {
    "text_tokens": (1, "docs/experiments/2026-12-vqa-text-tokens-v0.md"),
    "memory_dropout": (0.0, "docs/experiments/2026-12-returntocontainer-action-entries-v0.md"),
    "entry_deltas": (False, "docs/experiments/2026-12-vqa-memorised-not-read-v0.md"),
}
