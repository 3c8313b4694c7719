"""A box reader: a small conv net, trained on the pixels, that places every annotated object in a frame.

The frozen backbone's 4 x 4 token grid places a lone object well but not 3-5 look-alike blocks in
clutter (`halo probe`, docs/analysis.md "Object boxes"): StoreNObjects' location answers stay at the
blind baseline however the policy is trained. A conv net on the raw frames, with coordinate
channels and trained on frames shifted by a few pixels (new layouts from the recorded ones), places
them in new episodes. The policy (`PolicyConfig.box_reader`) fits one before its own training, on the
training episodes' annotated boxes (the supervision the VQA location answers come from), freezes it,
and adds a projection of what it reads from each frame to that camera's embedding. In closed loop it
reads the live frames; no annotation is needed after training.

What it reads per camera and object slot: the box (x0, y0, x1, y1) over the image size and whether
the slot holds an object. Look-alikes (a task profile's `numbered_by_place` stems) have no identity
one frame can show, so their slots hold the visible members left to right in that frame; which
block is which over time is the memory's to keep.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

BOX_SCALE = 10.0  # pixels per unit of the net's box edges
STRIDE = 4  # pixels per cell of the reader's output grid: about one agent-view block
CENTRE_WEIGHT = 20.0  # a frame has a few centre cells among hundreds; weigh them up in the loss
PRESENT = 0.5  # a peak at least this likely is an object
NMS_IOU = 0.3  # a weaker peak whose box overlaps a found one this much is the same object


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """IoU of boxes (..., 4) with boxes (..., 4), broadcast against each other."""
    lo, hi = torch.maximum(a[..., :2], b[..., :2]), torch.minimum(a[..., 2:], b[..., 2:])
    inter = (hi - lo).clamp_min(0).prod(-1)
    area_a, area_b = ((x[..., 2:] - x[..., :2]).clamp_min(0).prod(-1) for x in (a, b))
    return inter / (area_a + area_b - inter).clamp_min(1e-6)


def with_coordinates(x: torch.Tensor) -> torch.Tensor:
    """uint8 or float images (M, 3, H, W) in [0, 255] -> (M, 5, H, W): centred colours and each pixel's
    (x, y) in [-1, 1]; a box is a position, and convs alone do not know where they are."""
    M, _, H, W = x.shape
    ys, xs = torch.meshgrid(torch.linspace(-1, 1, H, device=x.device), torch.linspace(-1, 1, W, device=x.device),
                            indexing="ij")
    return torch.cat([x.float() / 255.0 - 0.5, torch.stack([xs, ys])[None].expand(M, -1, -1, -1)], 1)


def shift_batch(x: torch.Tensor, y: torch.Tensor, shift: int,
                gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    """Each image of x (B, 3, H, W) moved by its own random (dx, dy) in [-shift, shift] (edges
    replicated) and its boxes y (B, ..., 4) with it: new layouts from the ones recorded."""
    H, W = x.shape[-2:]
    padded = torch.nn.functional.pad(x.float(), (shift,) * 4, mode="replicate")
    d = torch.randint(-shift, shift + 1, (len(x), 2), generator=gen)
    out = torch.stack([padded[i, :, shift - dy:shift - dy + H, shift - dx:shift - dx + W]
                       for i, (dx, dy) in enumerate(d.tolist())])
    inside = torch.tensor([W, H, W, H], dtype=y.dtype)  # a box moved past an edge is cut there
    moved = y + d.repeat(1, 2).view(len(x), *([1] * (y.dim() - 2)), 4).to(y.dtype)
    return out, moved.clamp(min=torch.zeros_like(inside), max=inside)


def reader_targets(boxes: np.ndarray, visible: np.ndarray, names: list[str], slots: tuple[str, ...],
                   stems: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """One episode's annotated boxes (F, C, O, 4) and visibility (F, C, O) of objects `names` -> the
    reader's targets (F, C, S, 4) and visibility (F, C, S) for `slots`. The members of a look-alike stem
    fill that stem's slots left to right (then top to bottom) in each frame, as they are seen then."""
    from halo_policy.answers import split_index

    F, C = visible.shape[:2]
    out_boxes = np.zeros((F, C, len(slots), 4), np.float32)
    out_seen = np.zeros((F, C, len(slots)), bool)
    stem_of = [split_index(s)[0] if split_index(s)[0] in stems else None for s in slots]
    for j, slot in enumerate(slots):
        if stem_of[j] is None and slot in names:
            o = names.index(slot)
            out_boxes[:, :, j], out_seen[:, :, j] = boxes[:, :, o], visible[:, :, o]
    for stem in dict.fromkeys(s for s in stem_of if s is not None):
        members = [o for o, n in enumerate(names) if split_index(n)[0] == stem]
        places = [j for j, s in enumerate(stem_of) if s == stem]
        for f in range(F):
            for c in range(C):
                seen = sorted((o for o in members if visible[f, c, o]),  # by centre: x, then y
                              key=lambda o: (boxes[f, c, o, 0] + boxes[f, c, o, 2], boxes[f, c, o, 1] + boxes[f, c, o, 3]))
                for j, o in zip(places, seen):
                    out_boxes[f, c, j], out_seen[f, c, j] = boxes[f, c, o], True
    return out_boxes, out_seen


class _Residual(nn.Module):
    def __init__(self, width: int, dilation: int):
        super().__init__()
        self.conv = nn.Conv2d(width, width, 3, 1, dilation, dilation=dilation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + nn.functional.gelu(self.conv(x))


class BoxReader(nn.Module):
    """Per camera a fully convolutional net from a frame (..., s, s, 3) uint8 to a grid of cells
    (one per STRIDE x STRIDE pixels) that says, per object category (a unique object, or a stem of
    look-alikes), whether an object's centre lies in the cell and where that object's box edges
    are from the cell's centre. The peaks become the slots' boxes (a stem's left to right), read out
    as (..., 5 * slots) features: each box over the image size (zeros when absent), then whether the
    slot holds an object. One global regression of every slot's box placed the 4 px agent-view blocks
    in 0.01-0.2 of new frames; a cell per place keeps the blocks apart."""

    def __init__(self, num_cameras: int, slots: tuple[str, ...], stems: tuple[str, ...], size: int, width: int = 64):
        super().__init__()
        from halo_policy.answers import split_index

        cats = [split_index(s)[0] if split_index(s)[0] in stems else s for s in slots]
        self.categories = list(dict.fromkeys(cats))
        self.slots, self.size = len(slots), size
        # per category, its slots in order: the places left to right fill them
        self.category_slots = [[j for j, c in enumerate(cats) if c == k] for k in self.categories]
        self.register_buffer("slot_category", torch.tensor([self.categories.index(c) for c in cats]), persistent=False)
        K = len(self.categories)
        self.nets = nn.ModuleList(nn.Sequential(
            nn.Conv2d(5, 24, 3, 2, 1), nn.GELU(), nn.Conv2d(24, width, 3, 2, 1), nn.GELU(),
            # residual context at growing dilation: 63 px seen (a wrist-view bin's edges), and the
            # cell's own colours kept (which category it is)
            *(_Residual(width, dilation) for dilation in (1, 2, 4)),
            nn.Conv2d(width, 5 * K, 1)) for _ in range(num_cameras))

    def raw(self, pixels: torch.Tensor, which: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames (M, s, s, 3) -> centre logits (M, K, h, w) and box edges from each cell's centre
        (M, K, 4, h, w), in units of BOX_SCALE pixels."""
        out = self.nets[which](with_coordinates(pixels.permute(0, 3, 1, 2)))
        K = len(self.categories)
        return out[:, :K], out[:, K:].unflatten(1, (K, 4))

    def _cell_centres(self, h: int, w: int, device) -> tuple[torch.Tensor, torch.Tensor]:
        return ((torch.arange(w, device=device) + 0.5) * STRIDE, (torch.arange(h, device=device) + 0.5) * STRIDE)

    def decode(self, logits: torch.Tensor, edges: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """-> each slot's box in pixels (M, S, 4) and whether it holds an object (M, S) bool."""
        M, K, h, w = logits.shape
        prob = logits.sigmoid()
        peaks = prob * (prob == nn.functional.max_pool2d(prob, 3, 1, 1))  # one peak per object
        xs, ys = self._cell_centres(h, w, logits.device)
        boxes = logits.new_zeros(M, self.slots, 4)
        present = torch.zeros(M, self.slots, dtype=torch.bool, device=logits.device)
        for k, slots in enumerate(self.category_slots):
            n = len(slots)
            score, cell = peaks[:, k].flatten(1).topk(min(2 * n + 2, h * w), dim=1)  # (M, m), best first
            cx, cy = xs[cell % w], ys[cell // w]
            d = edges[:, k].flatten(2).gather(2, cell[:, None].expand(-1, 4, -1)).transpose(1, 2) * BOX_SCALE
            box = torch.stack([cx - d[..., 0], cy - d[..., 1], cx + d[..., 2], cy + d[..., 3]], -1)
            found = score >= PRESENT
            overlap = box_iou(box[:, :, None], box[:, None]) > NMS_IOU  # (M, m, m)
            for i in range(1, box.shape[1]):  # a peak that boxes an object already found is a duplicate
                found[:, i] &= ~(overlap[:, i, :i] & found[:, :i]).any(1)
            # the found ones left to right (then top to bottom), the rest after them; n slots to fill
            order = ((box[..., 0] + box[..., 2]) * (4 * self.size) + box[..., 1] + box[..., 3]
                     + (~found) * 1e9 + torch.arange(box.shape[1], device=box.device) * (~found)).argsort(1)[:, :n]
            boxes[:, slots] = box.gather(1, order[..., None].expand(-1, -1, 4))
            present[:, slots] = found.gather(1, order)
        return boxes, present

    def forward(self, pixels: torch.Tensor, which: int) -> torch.Tensor:
        lead = pixels.shape[:-3]
        boxes, present = self.decode(*self.raw(pixels.reshape(-1, *pixels.shape[-3:]), which))
        on = present.float()
        return torch.cat([(boxes / self.size * on[..., None]).flatten(1), on], -1).reshape(*lead, -1)

    @torch.no_grad()
    def read(self, frames: np.ndarray, chunk: int = 512) -> np.ndarray:
        """One episode's frames (F, C, s, s, 3) uint8 -> (F, C, 5 * slots) float32 features."""
        x = torch.as_tensor(np.asarray(frames))
        out = [torch.cat([self(x[i:i + chunk, c], c) for i in range(0, len(x), chunk)]) for c in range(x.shape[1])]
        return torch.stack(out, 1).numpy().astype(np.float32)

    def targets(self, boxes: torch.Tensor, seen: torch.Tensor, h: int, w: int):
        """Slot boxes (B, S, 4) and visibility (B, S) -> centre targets (B, K, h, w) and edge targets
        (B, K, 4, h, w) with the cells that have one (B, K, h, w)."""
        B, K = len(boxes), len(self.categories)
        centres = torch.zeros(B, K, h, w)
        edges = torch.zeros(B, K, 4, h, w)
        b, s = torch.nonzero(seen, as_tuple=True)
        box = boxes[b, s]
        col = ((box[:, 0] + box[:, 2]) / 2 / STRIDE).long().clamp(0, w - 1)
        row = ((box[:, 1] + box[:, 3]) / 2 / STRIDE).long().clamp(0, h - 1)
        k = self.slot_category[s]
        cx, cy = (col + 0.5) * STRIDE, (row + 0.5) * STRIDE
        centres[b, k, row, col] = 1.0
        edges[b, k, :, row, col] = torch.stack([cx - box[:, 0], cy - box[:, 1], box[:, 2] - cx, box[:, 3] - cy], -1) / BOX_SCALE
        return centres, edges, centres.bool()

    def fit(self, frames: list[np.ndarray], boxes: list[np.ndarray], seen: list[np.ndarray], iters: int,
            shift: int, seed: int = 0, progress: bool = False, batch: int = 32) -> dict[str, float]:
        """Train on episodes' frames (F, C, s, s, 3), slot boxes (F, C, S, 4) and visibility (F, C, S)
        (:func:`reader_targets`): cross-entropy on the centre cells, L1 on the edges there, each batch
        shifted by up to `shift` pixels. Returns the last 100 steps' mean losses."""
        from tqdm.auto import tqdm

        gen = torch.Generator().manual_seed(seed)
        x = torch.as_tensor(np.concatenate(frames))  # (N, C, s, s, 3)
        y = torch.as_tensor(np.concatenate(boxes)).float()  # (N, C, S, 4)
        v = torch.as_tensor(np.concatenate(seen))  # (N, C, S)
        h = w = (self.size + STRIDE - 1) // STRIDE
        opt = torch.optim.AdamW(self.nets.parameters(), 2e-3, weight_decay=1e-2)
        # cosine decay: the last steps refine the edges to the pixel or two that IoU 0.5 allows
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1 + np.cos(np.pi * i / max(1, iters))))
        self.train()
        recent: list[tuple[float, float]] = []
        for _ in tqdm(range(iters), desc="box reader", disable=not progress, mininterval=2.0):
            loss_centre = loss_edges = 0.0
            for c in range(x.shape[1]):
                b = torch.randint(len(x), (batch,), generator=gen)
                img, box, vis = x[b, c].permute(0, 3, 1, 2), y[b, c], v[b, c]
                if shift:
                    img, box = shift_batch(img, box, shift, gen)
                    vis = vis & ((box[..., 2] - box[..., 0]) > 0) & ((box[..., 3] - box[..., 1]) > 0)
                logits, edges = self.raw(img.permute(0, 2, 3, 1), c)
                centres, edge_targets, cells = self.targets(box, vis, h, w)
                loss_centre = loss_centre + nn.functional.binary_cross_entropy_with_logits(
                    logits, centres, pos_weight=torch.tensor(CENTRE_WEIGHT))
                err = (edges - edge_targets).abs().sum(2)  # (B, K, h, w)
                loss_edges = loss_edges + (err * cells).sum() / cells.sum().clamp_min(1)
            opt.zero_grad()
            (loss_centre + loss_edges).backward()
            opt.step()
            sched.step()
            recent = (recent + [(loss_centre.item(), loss_edges.item())])[-100:]
        self.eval()
        return {"centre_bce": float(np.mean([r[0] for r in recent])), "edges_l1": float(np.mean([r[1] for r in recent]))}
