"""Box copy (`PolicyConfig.box_copy`): the text head writes a box by pointing at one its memory read.

With a box reader (models/box_reader.py) the policy has, for every frame it saw, camera and slot, a
read box; the reader places StoreNObjects' agent-view blocks in 0.95 of new frames. Yet the text head,
writing those boxes out as digits, stayed at the blind baseline, even on its training episodes
(docs/experiments/2026-12-vqa-box-copy-v0.md): copying a past entry's coordinates to within a pixel through attention and an output
layer is not what it learns. So a copy token in the answer vocabulary stands for a whole box, and
where the head emits it a pointer picks the read to copy: the head's state, with the time code of the
frame the question names, scored against a key made of each read's frame time code, camera, slot and
box. Training points at any visible read that matches the true box (IoU >= 0.5; where none does,
that copy has no pointer loss).

The pointer sees the reads of every memory frame before the question's (and of its current frame),
not only the entries the top-k retrieval picks: it costs one dot product per read.

Box relation (`PolicyConfig.box_relation`, with the copy): whether one object was left or right of
(above or below) another in a past frame is a comparison of two reads. With the copy, the answers no
longer write coordinates, and HeatStove's left/right answers fell to blind in every run with it
(docs/experiments/2026-12-vqa-box-copy-v0.md). So two more pointers, one per object the question names, soft-pick a read each; the
difference of the picked boxes' centres, through a gate of the head's state, adds to the logits of
the four relation words at the answer's first token (the answers are one word). Training points them
at reads that overlap the two objects' true boxes.

The two pointers pick one pair of reads per camera, and a weight of the head's state mixes the
cameras' answers. It was meant to let a wrist question about ReturnToContainer's plates be answered
in the agent view, where the plates never move; trained, the mixture leans on the wrist, whose
pointers find the named plate in 0.93 of the test pairs (docs/experiments/2026-12-vqa-box-copy-v0.md).
"""

from __future__ import annotations

import math

import torch
from torch import nn

from halo_policy.models.box_reader import box_iou
from halo_policy.answers import BOX_IOU, RELATION_WORDS

UNSEEN = -1e9  # the score of a read a question may not point at
RELATION_SCALE = 4.0  # pixels of centre difference per unit of the relation's input (a margin is 3)


class BoxCopy(nn.Module):
    def __init__(self, d: int, num_cameras: int, slots: int, image_size: int, relation: bool = False):
        super().__init__()
        self.cameras, self.slots, self.size = num_cameras, slots, image_size
        self.time = nn.Linear(d, d)
        self.camera = nn.Parameter(torch.randn(num_cameras, d) * 0.02)
        self.slot = nn.Parameter(torch.randn(slots, d) * 0.02)
        self.box = nn.Linear(4, d)
        self.query = nn.Linear(d, d)
        self.named = nn.Linear(d, d)
        self.relation = None
        if relation:  # box relation: a pointer per named object, and the logits of their difference
            self.relation = nn.ModuleDict({"query": nn.Linear(d, 2 * d), "gate": nn.Linear(d, 1),
                                           "camera": nn.Linear(d, num_cameras),
                                           "out": nn.ModuleList(nn.Linear(2, len(RELATION_WORDS))
                                                                for _ in range(num_cameras))})

    def reads(self, reads: torch.Tensor, codes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Box reads (..., C, 5 * slots) of frames with time codes (..., d) -> per read (C * slots of
        them per frame) its key (..., C * slots, d), box in pixels (..., C * slots, 4) and whether the
        reader found an object there (..., C * slots)."""
        R = self.slots
        unit = reads[..., :4 * R].unflatten(-1, (R, 4))  # (..., C, R, 4), the box over the image size
        key = self.time(codes)[..., None, None, :] + self.camera[:, None] + self.slot + self.box(unit)
        return key.flatten(-3, -2), (unit * self.size).flatten(-3, -2), (reads[..., 4 * R:] >= 0.5).flatten(-2)

    def scores(self, states: torch.Tensor, named: torch.Tensor, keys: torch.Tensor,
               keys_now: torch.Tensor, seen: torch.Tensor, query: torch.Tensor | None = None) -> torch.Tensor:
        """The text head's states (B, V, L, d), the time codes of the frames the questions name (B, V, d),
        the memory's read keys (B, Sm, d), each question's current frame's (B, V, Sn, d), and which reads
        each question may point at (B, V, Sm + Sn) -> scores (B, V, L, Sm + Sn). `query` (B, V, L, d),
        in place of the copy's own query of the states, is another pointer's (box relation)."""
        q = self.query(states) if query is None else query
        q = (q + self.named(named)[:, :, None]) / math.sqrt(states.shape[-1])
        s = torch.cat([torch.einsum("bvld,bsd->bvls", q, keys), torch.einsum("bvld,bvsd->bvls", q, keys_now)], -1)
        return s.masked_fill(~seen[:, :, None], UNSEEN)

    def read_cameras(self, count: int, device=None) -> torch.Tensor:
        """The camera of each of `count` reads laid out as `reads` lays them, frame after frame (count,)."""
        return torch.arange(count, device=device) % (self.cameras * self.slots) // self.slots

    def _camera_masks(self, count: int, device=None) -> torch.Tensor:
        """Which of `count` reads each camera made (C, count)."""
        return self.read_cameras(count, device) == torch.arange(self.cameras, device=device)[:, None]

    def relation_logits(self, states: torch.Tensor, named: torch.Tensor, keys: torch.Tensor, keys_now: torch.Tensor,
                        seen: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """As `scores`, with the reads' boxes (B, V, S, 4) -> the logits the two objects' soft-picked boxes
        add to the relation words' (B, V, L, 4, in RELATION_WORDS' order), and each object's pointer
        scores within each camera's reads (B, V, L, 2, C, S)."""
        first, second = self.relation["query"](states).chunk(2, -1)
        scores = torch.stack([self.scores(states, named, keys, keys_now, seen, q) for q in (first, second)], 3)
        mine = self._camera_masks(boxes.shape[2], boxes.device)
        scores = scores[..., None, :].masked_fill(~mine, UNSEEN)  # (B, V, L, 2, C, S)
        centres = (boxes[..., :2] + boxes[..., 2:]) / 2  # (B, V, S, 2)
        picked = torch.einsum("bvlocs,bvsx->bvlocx", scores.softmax(-1), centres)  # (B, V, L, 2 objects, C, xy)
        readable = (seen[:, :, None] & mine).any(-1)[:, :, None, :, None]  # (B, V, 1, C, 1): a camera with reads
        diff = (picked[..., 0, :, :] - picked[..., 1, :, :]) / RELATION_SCALE * readable
        per_camera = torch.stack([out(diff[..., c, :]) for c, out in enumerate(self.relation["out"])], -2)
        mix = self.relation["camera"](states).softmax(-1)[..., None]  # (B, V, L, C, 1)
        return torch.sigmoid(self.relation["gate"](states)) * (mix * per_camera).sum(-2), scores

    @staticmethod
    def targets(true_boxes: torch.Tensor, boxes: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
        """True boxes (B, V, L, 4) and the reads' (B, V, S, 4) -> which reads the pointer may pick at each
        position (B, V, L, S): every read it may point at that overlaps the true box enough to count as
        the same box (IoU >= 0.5), since the copied box is all that is scored. A static camera reads a
        still object alike in every frame; a single best-overlap target among those reads is noise."""
        return (box_iou(true_boxes[:, :, :, None], boxes[:, :, None]) >= BOX_IOU) & seen[:, :, None]

    @staticmethod
    def pointer_loss(scores: torch.Tensor, right: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Pointer scores (N, S) and which reads are right picks (N, S), each row with at least one ->
        the mean negative log of the probability on the right picks, and how often the argmax is one."""
        ce = (scores.logsumexp(-1) - scores.masked_fill(~right, UNSEEN).logsumexp(-1)).mean()
        return ce, right.gather(-1, scores.argmax(-1, keepdim=True)).float().mean()

    def relation_targets(self, true_boxes: torch.Tensor, boxes: torch.Tensor, seen: torch.Tensor) -> torch.Tensor:
        """The two objects' true boxes per camera (B, V, 2, C, 4) and the reads' (B, V, S, 4) -> which reads
        each relation pointer may pick in each camera (B, V, 2, C, S): those of that camera that overlap
        the object's box there (IoU >= 0.5). Any of them will do, since only its centre is used: a static
        camera reads a still object alike in every frame, and one target read among them would be noise."""
        right = self.targets(true_boxes.flatten(2, 3), boxes, seen).unflatten(2, true_boxes.shape[2:4])
        return right & self._camera_masks(boxes.shape[2], boxes.device)
