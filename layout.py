"""LGOL — language-grounded object localisation and the layout map (SSI-Policy, paper §III-C).

The paper runs Grounding DINO on each camera frame with the phrases of the task-relevant objects named in the
instruction plus the manipulator ("gripper"), keeps the boxes whose confidence passes 0.35, and paints them into a
one-channel *layout map* B that the planner reads next to depth features and point tracks. Box augmentations
(random translation, scaling, deletion and insertion) make the planner robust to the detector's mistakes.

No weights can be downloaded here, so the default detector is a small CenterNet-style localiser trained on the
simulator's privileged boxes: a phrase-free convolutional trunk gives features at 1/4 resolution, a phrase-
conditioned head (FiLM from the pooled phrase tokens) predicts a centre heatmap, box size and sub-cell offset, and
peaks are read out by 3×3 max-pool NMS plus a box-level Fast NMS — so several instances of one phrase ("red cube"
twice in the spatial suite) are all found; the policy, not the localiser, decides which one the instruction means.
Grounding DINO remains available as an optional backend (`GroundingDinoBackend`, transformers, local model only).
Cost: ≈46 MMAC a 128² frame for the trunk, ≈2.5 MMAC for each phrase's head (P phrases a frame: +~5% each).

Training (`train_step`): CenterNet's penalty-reduced focal loss on the heatmap, L1 on log size and offset at the
centres. Give it P phrases a frame — every phrase of the scene plus a few absent ones as negatives: the trunk then
runs once a frame (≈5× cheaper per row than one phrase a row) and a softmax over the frame's phrases at each
object's centre (`contrast_weight`) teaches "orange can" from "orange basket" far faster than the focal loss alone.

Public API
    LayoutConfig                              sizes; presets LayoutConfig.cpu() (default) and LayoutConfig.paper()
    Localiser(cfg)                            nn.Module
      .detect(frames, text, mask, max_boxes)  frames (B,3,H,W) float [0,1]; text (B,L,D)+mask (B,L), one phrase a row
                                              -> boxes (B,K,4) pixels x0,y0,x1,y1, scores (B,K) sorted descending;
                                              text (B,P,L,D)+mask (B,P,L): P phrases a frame, the trunk runs once
                                              -> boxes (B,P,K,4), scores (B,P,K)
      .loss(frames, text, mask, gt_boxes (B,M,4), gt_valid (B,M)) -> scalar   (or (B,P,L,D), (B,P,M,4), (B,P,M))
    train_step(model, opt, frames, text, mask, gt_boxes, gt_valid) -> float  (AdamW lr 4e-3, wd 1e-4, cosine)
    group_boxes(boxes (...,K,4), valid (...,K), names [K], vocab=None) -> (phrases [P], boxes (...,P,M,4),
                valid (...,P,M))
    layout_map(boxes (...,K,4), scores (...,K), H, W, threshold=0.35) -> (...,1,H,W)
    augment_boxes(boxes, scores, H, W, generator=None, p_translate=.., p_scale=.., p_delete=.., p_insert=..)
    box_metrics(pred_boxes, pred_scores, gt_boxes, gt_valid, iou=0.5, threshold=0.35) -> dict
    GroundingDinoBackend(model, tokenizer).detect(frames, phrases [B str], max_boxes) -> same (boxes, scores)
    bench(cfg=None, image_size=128, phrases=1, threads=2, batch=1) -> dict of ms per frame

Pixel convention (as in sim.py and motion.py): pixel (i, j) covers [j, j+1) × [i, i+1). A pixel belongs to a box
when its centre (j + 0.5, i + 0.5) lies in the half-open box [x0, x1) × [y0, y1); a box with integer corners then
covers exactly (x1 − x0) × (y1 − y0) pixels and two abutting boxes never share a pixel.

Example
    >>> import torch, layout
    >>> model = layout.Localiser(layout.LayoutConfig()).eval()
    >>> text, mask = torch.randn(1, 2, 64), torch.ones(1, 2, dtype=torch.bool)   # e.g. ssi.text_features(["red cube"])
    >>> boxes, scores = model.detect(torch.rand(1, 3, 128, 128), text, mask, max_boxes=8)
    >>> layout.layout_map(boxes, scores, 128, 128).shape
    torch.Size([1, 1, 128, 128])
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

STRIDE = 4  # output stride of the heatmap: 128-px frames give a 32×32 grid, fine enough for 6-px objects


@dataclass
class LayoutConfig:
    text_dim: int = 64          # width of ssi.text_features tokens
    width: int = 16             # trunk channels at 1/2 resolution; 2× at 1/4, 4× at 1/8 and 1/16
    head_dim: int = 32          # channels of the phrase-conditioned head at 1/4 resolution
    max_boxes: int = 16         # K: boxes returned per phrase (padded with score 0)
    threshold: float = 0.35     # box confidence threshold (paper)
    nms_iou: float = 0.5        # a box overlapping a higher-scoring one by more than this is dropped
    image_size: int = 128       # frames the model is trained on (any size works, multiples of 16 are exact)
    size_weight: float = 1.0    # L1 on log box size, in grid cells
    offset_weight: float = 1.0  # L1 on the sub-cell centre offset
    min_sigma: float = 0.5      # heatmap Gaussian spread floor, in grid cells
    contrast_weight: float = 1.0  # softmax over a frame's phrases at object centres (P phrases a frame only)

    @classmethod
    def cpu(cls) -> "LayoutConfig":
        return cls()

    @classmethod
    def paper(cls) -> "LayoutConfig":
        # The paper uses Grounding DINO; this is just a wider localiser for when the CPU budget does not bind.
        return cls(width=32, head_dim=64)


def _conv_bn(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


def _check_frames(frames: torch.Tensor) -> None:
    if not isinstance(frames, torch.Tensor) or frames.dim() != 4 or frames.shape[1] != 3:
        got = tuple(frames.shape) if isinstance(frames, torch.Tensor) else type(frames).__name__
        raise ValueError(f"frames must be (B, 3, H, W), got {got}")
    if not frames.is_floating_point():
        raise ValueError(f"frames must be float in [0, 1], got dtype {frames.dtype}")
    if frames.shape[2] < 16 or frames.shape[3] < 16:
        raise ValueError(f"frames must be at least 16×16, got {frames.shape[2]}×{frames.shape[3]}")


def _check_text(text: torch.Tensor, mask: torch.Tensor, dim: int, lead: tuple) -> None:
    if text.dim() != len(lead) + 2 or tuple(text.shape[:len(lead)]) != lead or text.shape[-1] != dim:
        raise ValueError(f"text must be {lead + ('L', dim)} like the frames, got {tuple(text.shape)}")
    if tuple(mask.shape) != tuple(text.shape[:-1]):
        raise ValueError(f"mask must be {tuple(text.shape[:-1])} like text, got {tuple(mask.shape)}")
    if text.numel() == 0 or not bool(mask.any(-1).all()):
        raise ValueError("empty phrase list: every row needs at least one real token (mask True)")


class Localiser(nn.Module):
    """Phrase-conditioned CenterNet: trunk (frames only) → FiLM head (frames × phrase) → heatmap, size, offset."""

    def __init__(self, cfg: LayoutConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or LayoutConfig()
        w, h = cfg.width, cfg.head_dim
        self.stem = _conv_bn(3, w, 2)
        self.s4 = nn.Sequential(_conv_bn(w, 2 * w, 2), _conv_bn(2 * w, 2 * w))
        self.s8 = nn.Sequential(_conv_bn(2 * w, 4 * w, 2), _conv_bn(4 * w, 4 * w))
        # 1/16 gives every cell a view of most of a 128-px frame: "gripper" vs an object is a question of context.
        self.s16 = nn.Sequential(_conv_bn(4 * w, 4 * w, 2), _conv_bn(4 * w, 4 * w))
        self.lat4, self.lat8, self.lat16 = nn.Conv2d(2 * w, h, 1), nn.Conv2d(4 * w, h, 1), nn.Conv2d(4 * w, h, 1)
        self.fuse4 = _conv_bn(h, h)
        self.text_in = nn.Sequential(nn.Linear(cfg.text_dim, h), nn.ReLU(), nn.Linear(h, h))
        self.film = nn.Linear(h, 4 * h)  # (gamma, beta) for the two head layers
        # The head is cheap (a 1×1 and a small 3×3) so that each extra phrase costs little: the trunk carries the
        # spatial work once a frame, the phrase only selects and mixes its channels.
        self.head1 = nn.Sequential(nn.Conv2d(h, h, 1, bias=False), nn.BatchNorm2d(h))
        self.out = nn.Conv2d(h, 5, 3, 1, 1)  # heat logit, log w, log h (cells), offset x, y (logits)
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)
        nn.init.constant_(self.out.bias[0], -math.log((1 - 0.1) / 0.1))  # CenterNet prior: few cells are centres
        # NHWC weights: oneDNN then runs the convs without reordering each layer (detect ~25% faster, the same boxes)
        self.to(memory_format=torch.channels_last)

    def features(self, frames: torch.Tensor) -> torch.Tensor:
        """(B,3,H,W) float [0,1] → phrase-free features (B, head_dim, ⌈H/4⌉, ⌈W/4⌉)."""
        x4 = self.s4(self.stem(frames * 2 - 1))
        x8 = self.s8(x4)
        x16 = self.s16(x8)
        size = x4.shape[-2:]
        return self.fuse4(self.lat4(x4) + F.interpolate(self.lat8(x8), size=size, mode="nearest")
                          + F.interpolate(self.lat16(x16), size=size, mode="nearest"))

    def phrase(self, text: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(N,L,D) tokens + (N,L) mask → (N, head_dim) masked mean of projected tokens (word order barely matters
        for object names; the hashed word vectors already carry their positions)."""
        m = mask.unsqueeze(-1).to(text.dtype)
        return (self.text_in(text) * m).sum(1) / m.sum(1).clamp(min=1)

    def head(self, feats: torch.Tensor, phrase: torch.Tensor) -> torch.Tensor:
        """(N,C,h,w) features × (N,C) phrase → (N,5,h,w) raw outputs."""
        g1, b1, g2, b2 = self.film(phrase)[:, :, None, None].chunk(4, dim=1)
        x = F.relu(feats * (1 + g1) + b1)
        x = F.relu(self.head1(x) * (1 + g2) + b2)
        return self.out(x)

    def forward(self, frames: torch.Tensor, text: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """frames (B,3,H,W) with text (B,L,D)+mask (B,L), one phrase a row → raw outputs (B,5,⌈H/4⌉,⌈W/4⌉);
        or text (B,P,L,D)+mask (B,P,L), P phrases a frame → (B·P,5,⌈H/4⌉,⌈W/4⌉), the trunk run once a
        frame."""
        _check_frames(frames)
        B = frames.shape[0]
        per_frame = text.dim() == 4
        _check_text(text, mask, self.cfg.text_dim, (B, text.shape[1]) if per_frame else (B,))
        P = text.shape[1] if per_frame else 1
        feats = self.features(frames.float())
        phr = self.phrase(text.reshape(B * P, *text.shape[-2:]).float(), mask.reshape(B * P, -1))
        return self.head(feats.repeat_interleave(P, 0) if P > 1 else feats, phr)

    # ---- training ----
    def targets(self, gt_boxes: torch.Tensor, gt_valid: torch.Tensor, h: int, w: int):
        """Heatmap (B,h,w) with exact 1 at each valid box's centre cell, Gaussian around it; centre cell index
        (B,M), log size (B,M,2) and sub-cell offset (B,M,2) targets in grid cells."""
        c = (gt_boxes[..., :2] + gt_boxes[..., 2:]) / (2 * STRIDE)
        size = (gt_boxes[..., 2:] - gt_boxes[..., :2]).clamp(min=1.0) / STRIDE
        cell_x = c[..., 0].floor().clamp(0, w - 1)
        cell_y = c[..., 1].floor().clamp(0, h - 1)
        sigma = (size / 6).clamp(min=self.cfg.min_sigma)
        xs = torch.arange(w, dtype=c.dtype, device=c.device) + 0.5
        ys = torch.arange(h, dtype=c.dtype, device=c.device) + 0.5
        gx = torch.exp(-(xs - c[..., 0:1]) ** 2 / (2 * sigma[..., 0:1] ** 2))    # (B,M,w)
        gy = torch.exp(-(ys - c[..., 1:2]) ** 2 / (2 * sigma[..., 1:2] ** 2))    # (B,M,h)
        g = gy.unsqueeze(-1) * gx.unsqueeze(-2) * gt_valid[..., None, None]      # (B,M,h,w)
        heat = g.amax(1) if g.shape[1] else g.new_zeros(g.shape[0], h, w)
        ind = (cell_y * w + cell_x).long()
        heat = heat.flatten(1).scatter_reduce(1, ind, gt_valid.to(heat.dtype), reduce="amax").view(-1, h, w)
        offset = torch.stack([c[..., 0] - cell_x, c[..., 1] - cell_y], -1)
        return heat, ind, size.log(), offset

    def loss(self, frames: torch.Tensor, text: torch.Tensor, mask: torch.Tensor,
             gt_boxes: torch.Tensor, gt_valid: torch.Tensor) -> torch.Tensor:
        """Penalty-reduced focal loss on the heatmap (CenterNet) + L1 on log size and offset at the centres.
        One phrase a row: text (B,L,D), gt_boxes (B,M,4), gt_valid (B,M); or P phrases a frame: text (B,P,L,D),
        gt (B,P,M,4), (B,P,M) — several times cheaper per row, the trunk being most of the cost.
        A row whose gt_valid is all False is a negative: the phrase is not in that frame."""
        out = self(frames, text, mask)
        B, _, h, w = out.shape
        if gt_boxes.shape[:-1] != gt_valid.shape or gt_boxes.shape[-1] != 4 or gt_valid.shape[:-1].numel() != B:
            lead = tuple(text.shape[:-2])
            raise ValueError(f"gt_boxes must be {lead} + (M, 4) with gt_valid {lead} + (M,), got "
                             f"{tuple(gt_boxes.shape)} and {tuple(gt_valid.shape)}")
        gt_boxes, gt_valid = gt_boxes.reshape(B, -1, 4), gt_valid.reshape(B, -1)
        heat, ind, log_size, offset = self.targets(gt_boxes.to(out.dtype), gt_valid.bool(), h, w)
        logit = out[:, 0]
        pos = heat.eq(1).to(out.dtype)
        p = torch.sigmoid(logit)
        focal = -(pos * (1 - p) ** 2 * F.logsigmoid(logit)
                  + (1 - pos) * (1 - heat) ** 4 * p ** 2 * F.logsigmoid(-logit)).sum()
        v = gt_valid.to(out.dtype)
        n = v.sum().clamp(min=1)
        at = out[:, 1:].flatten(2).gather(2, ind.unsqueeze(1).expand(B, 4, -1)).transpose(1, 2)  # (B,M,4)
        size_l1 = ((at[..., :2] - log_size).abs().sum(-1) * v).sum() / n
        off_l1 = ((torch.sigmoid(at[..., 2:]) - offset).abs().sum(-1) * v).sum() / n
        loss = focal / n + self.cfg.size_weight * size_l1 + self.cfg.offset_weight * off_l1
        if text.dim() == 4 and text.shape[1] > 1 and self.cfg.contrast_weight > 0:
            loss = loss + self.cfg.contrast_weight * self._contrast(logit, heat, ind, v, text.shape[1])
        return loss

    @staticmethod
    def _contrast(logit, heat, ind, v, P):
        """With P phrases a frame: at each object's centre cell, its phrase must win a softmax over the frame's
        phrases (phrases that are also centred there excluded). The sigmoid focal loss alone pushes a wrong
        phrase down only as p², which made 'orange can' vs 'orange basket' slow to separate."""
        BP, h, w = logit.shape
        B, M = BP // P, ind.shape[1]
        cells = ind.view(B, 1, P * M).expand(B, P, P * M)                         # (B, q, p·m)
        at = logit.view(B, P, h * w).gather(2, cells).transpose(1, 2)           # (B, p·m, q)
        also = heat.view(B, P, h * w).gather(2, cells).transpose(1, 2) > 0.99
        own = torch.arange(P, device=logit.device).repeat_interleave(M)          # p of each (p, m)
        also &= own.view(1, -1, 1) != torch.arange(P, device=logit.device).view(1, 1, -1)
        ce = F.cross_entropy(at.masked_fill(also, float("-inf")).flatten(0, 1), own.repeat(B), reduction="none")
        vv = v.view(B, P * M).flatten()
        return (ce * vv).sum() / vv.sum().clamp(min=1)

    # ---- inference ----
    def decode(self, out: torch.Tensor, H: int, W: int, max_boxes: int):
        """Raw outputs (N,5,h,w) → boxes (N,K,4) pixels clipped to the image, scores (N,K) sorted descending."""
        N, _, h, w = out.shape
        heat = torch.sigmoid(out[:, 0])
        peaks = heat * (F.max_pool2d(heat, 3, 1, 1) == heat)  # a cell is a detection only if it is a local max
        k = min(2 * max_boxes, h * w)
        scores, idx = peaks.flatten(1).topk(k, dim=1)
        rest = out[:, 1:].flatten(2).gather(2, idx.unsqueeze(1).expand(N, 4, k))  # (N,4,k)
        cx = (idx % w + torch.sigmoid(rest[:, 2])) * STRIDE
        cy = (idx // w + torch.sigmoid(rest[:, 3])) * STRIDE
        half_w, half_h = rest[:, 0].exp() * (STRIDE / 2), rest[:, 1].exp() * (STRIDE / 2)
        boxes = torch.stack([(cx - half_w).clamp(0, W), (cy - half_h).clamp(0, H),
                             (cx + half_w).clamp(0, W), (cy + half_h).clamp(0, H)], -1)
        # Fast NMS (YOLACT): drop a box that overlaps a higher-scoring one. A large box whose centre lies on empty
        # space (the eye-in-hand gripper: two fingers at the frame's corners) can raise two heat peaks; two
        # identical objects side by side barely overlap and both stay.
        over = box_iou(boxes, boxes).triu(diagonal=1).amax(1) > self.cfg.nms_iou
        scores, order = scores.masked_fill(over, 0).topk(min(max_boxes, k), dim=1)
        boxes = boxes.gather(1, order.unsqueeze(-1).expand(-1, -1, 4))
        if boxes.shape[1] < max_boxes:
            boxes = F.pad(boxes, (0, 0, 0, max_boxes - boxes.shape[1]))
            scores = F.pad(scores, (0, max_boxes - scores.shape[1]))
        return boxes, scores

    @torch.no_grad()
    def detect(self, frames: torch.Tensor, text: torch.Tensor, mask: torch.Tensor, max_boxes: int | None = None):
        """frames (B,3,H,W) float [0,1]; text (B,L,D)+mask (B,L) → boxes (B,K,4), scores (B,K);
        or text (B,P,L,D)+mask (B,P,L) → boxes (B,P,K,4), scores (B,P,K) with the trunk run once a frame.
        Call .eval() first (BatchNorm)."""
        K = self.cfg.max_boxes if max_boxes is None else max_boxes
        if K < 1:
            raise ValueError(f"max_boxes must be >= 1, got {K}")
        out = self(frames, text, mask)
        boxes, scores = self.decode(out, frames.shape[2], frames.shape[3], K)
        if text.dim() == 4:
            return boxes.view(*text.shape[:2], K, 4), scores.view(*text.shape[:2], K)
        return boxes, scores


def train_step(model: Localiser, opt: torch.optim.Optimizer, frames: torch.Tensor, text: torch.Tensor,
               mask: torch.Tensor, gt_boxes: torch.Tensor, gt_valid: torch.Tensor) -> float:
    """One optimiser step on rows (frame, phrase, all boxes of that phrase): frames (B,3,H,W) float [0,1],
    text (B,L,D), mask (B,L), gt_boxes (B,M,4) pixels, gt_valid (B,M); or P phrases a frame: text (B,P,L,D),
    mask (B,P,L), gt_boxes (B,P,M,4), gt_valid (B,P,M). Returns the loss."""
    model.train()
    loss = model.loss(frames, text, mask, gt_boxes, gt_valid)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


def group_boxes(boxes: torch.Tensor, valid: torch.Tensor, names: list[str], vocab: list[str] | None = None):
    """Group the simulator's per-object boxes by phrase (duplicates = identical objects).
    boxes (...,K,4), valid (...,K), names K phrases → phrases P, boxes (...,P,M,4), valid (...,P,M), M the most
    instances of one phrase. P: the distinct names in first-seen order, or `vocab` (a phrase of vocab absent from
    names gets no valid box: a negative row), which gives frames of different scenes one table to index."""
    if boxes.shape[-2] != len(names) or valid.shape != boxes.shape[:-1]:
        raise ValueError(f"boxes (...,K,4) and valid (...,K) must match {len(names)} names, "
                         f"got {tuple(boxes.shape)} and {tuple(valid.shape)}")
    if vocab is not None and not set(names) <= set(vocab):
        raise ValueError(f"vocab must hold every name; missing {sorted(set(names) - set(vocab))}")
    phrases = list(dict.fromkeys(names)) if vocab is None else list(vocab)
    slots = [[k for k, n in enumerate(names) if n == p] for p in phrases]
    M = max([len(s) for s in slots] + [1])
    # index K (one past the end) is a padding slot: a zero box, never valid
    index = torch.tensor([s + [len(names)] * (M - len(s)) for s in slots], dtype=torch.long).view(len(phrases), M)
    pad_b = torch.cat([boxes, boxes.new_zeros(*boxes.shape[:-2], 1, 4)], -2)
    pad_v = torch.cat([valid.bool(), valid.new_zeros(*valid.shape[:-1], 1).bool()], -1)
    return phrases, pad_b[..., index, :], pad_v[..., index]


def layout_map(boxes: torch.Tensor, scores: torch.Tensor, H: int, W: int, threshold: float = 0.35) -> torch.Tensor:
    """Boxes (...,K,4) pixels + scores (...,K) → layout map (...,1,H,W): each box with score > threshold is
    filled with its score (pixel centre inside the half-open box), overlaps keep the maximum, the rest is 0.
    Memory: one (...,K,H,W) float tensor."""
    if boxes.shape[-1] != 4 or scores.shape != boxes.shape[:-1]:
        raise ValueError(f"boxes must be (...,K,4) and scores (...,K), got {tuple(boxes.shape)} and "
                         f"{tuple(scores.shape)}")
    xs = torch.arange(W, dtype=boxes.dtype, device=boxes.device) + 0.5
    ys = torch.arange(H, dtype=boxes.dtype, device=boxes.device) + 0.5
    in_x = (xs >= boxes[..., 0:1]) & (xs < boxes[..., 2:3])                      # (...,K,W)
    in_y = (ys >= boxes[..., 1:2]) & (ys < boxes[..., 3:4])                      # (...,K,H)
    value = torch.where(scores > threshold, scores, torch.zeros_like(scores))
    fill = (in_y * value.unsqueeze(-1)).unsqueeze(-1) * in_x.unsqueeze(-2)         # (...,K,H,W), one allocation
    if fill.shape[-3] == 0:
        return boxes.new_zeros(*boxes.shape[:-2], 1, H, W)
    return fill.amax(-3, keepdim=True)


def augment_boxes(boxes: torch.Tensor, scores: torch.Tensor, H: int, W: int,
                  generator: torch.Generator | None = None, p_translate: float = 0.3, p_scale: float = 0.3,
                  p_delete: float = 0.1, p_insert: float = 0.1, max_shift: float = 0.2,
                  scale_range: tuple[float, float] = (0.8, 1.25), insert_size: tuple[float, float] = (0.05, 0.3),
                  threshold: float = 0.35):
    """The paper's box augmentations for planner training. boxes (...,K,4), scores (...,K) → new (boxes, scores).
    Per box: translation by up to max_shift × its size (prob p_translate), scaling about its centre by a factor in
    scale_range (p_scale), deletion (score → 0, p_delete). Per row of K boxes: insertion of one random box, side a
    fraction insert_size of the image and score in (threshold, 1), into the lowest-scoring slot (p_insert).
    Every box ends inside [0, W] × [0, H]."""
    for name, p in (("p_translate", p_translate), ("p_scale", p_scale), ("p_delete", p_delete),
                    ("p_insert", p_insert)):
        if not 0.0 <= p <= 1.0:
            raise ValueError(f"{name} must be in [0, 1], got {p}")
    if boxes.shape[-1] != 4 or scores.shape != boxes.shape[:-1] or boxes.shape[-2] == 0:
        raise ValueError(f"boxes must be (...,K>=1,4) and scores (...,K), got {tuple(boxes.shape)} and "
                         f"{tuple(scores.shape)}")

    def rand(*shape):
        return torch.rand(*shape, generator=generator, dtype=boxes.dtype).to(boxes.device)

    lead = scores.shape
    centre = (boxes[..., :2] + boxes[..., 2:]) / 2
    size = boxes[..., 2:] - boxes[..., :2]
    move = rand(*lead, 1) < p_translate
    centre = torch.where(move, centre + (rand(*lead, 2) * 2 - 1) * max_shift * size, centre)
    lo, hi = scale_range
    grow = rand(*lead, 1) < p_scale
    size = torch.where(grow, size * lo * (hi / lo) ** rand(*lead, 1), size)  # log-uniform: shrink and grow alike
    scores = torch.where(rand(*lead) < p_delete, torch.zeros_like(scores), scores)

    side = torch.tensor([W, H], dtype=boxes.dtype, device=boxes.device)
    new_size = (insert_size[0] + (insert_size[1] - insert_size[0]) * rand(*lead[:-1], 2)) * side
    new_centre = new_size / 2 + rand(*lead[:-1], 2) * (side - new_size)
    new_score = threshold + (1 - threshold) * rand(*lead[:-1])
    slot = F.one_hot(scores.argmin(-1), lead[-1]).bool() & (rand(*lead[:-1], 1) < p_insert)  # (...,K)
    centre = torch.where(slot.unsqueeze(-1), new_centre.unsqueeze(-2), centre)
    size = torch.where(slot.unsqueeze(-1), new_size.unsqueeze(-2), size)
    scores = torch.where(slot, new_score.unsqueeze(-1), scores)

    lo_xy = torch.minimum(torch.maximum(centre - size / 2, torch.zeros_like(side)), side)
    hi_xy = torch.minimum(torch.maximum(centre + size / 2, lo_xy), side)
    changed = move | grow | slot.unsqueeze(-1)
    # untouched boxes come back bit-exact (only clipped into the image)
    kept = torch.minimum(boxes.clamp(min=0), torch.cat([side, side]))
    return torch.where(changed, torch.cat([lo_xy, hi_xy], -1), kept), scores


def box_iou(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(...,N,4) × (...,M,4) → IoU (...,N,M)."""
    lt = torch.maximum(a[..., :, None, :2], b[..., None, :, :2])
    rb = torch.minimum(a[..., :, None, 2:], b[..., None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)
    area_a = (a[..., 2:] - a[..., :2]).clamp(min=0).prod(-1)
    area_b = (b[..., 2:] - b[..., :2]).clamp(min=0).prod(-1)
    return inter / (area_a[..., :, None] + area_b[..., None, :] - inter).clamp(min=1e-9)


def box_metrics(pred_boxes: torch.Tensor, pred_scores: torch.Tensor, gt_boxes: torch.Tensor, gt_valid: torch.Tensor,
                iou: float = 0.5, threshold: float = 0.35) -> dict:
    """Greedy matching, highest score first, of predictions above the threshold to unmatched valid ground truth
    with IoU ≥ iou. pred (N,K,4)+(N,K), gt (N,M,4)+(N,M) → dict(recall, precision, tp, n_pred, n_gt);
    recall is 1 when there is no ground truth and precision 1 when nothing is predicted."""
    order = pred_scores.argsort(-1, descending=True)
    scores = pred_scores.gather(-1, order)
    ious = box_iou(pred_boxes.gather(-2, order.unsqueeze(-1).expand(*order.shape, 4)), gt_boxes)
    free = gt_valid.bool().clone()
    active = scores > threshold
    tp = torch.zeros((), dtype=torch.long)
    for k in range(scores.shape[-1]):  # K is small; each step is vectorised over the rows
        cand = torch.where(free, ious[..., k, :], torch.full_like(ious[..., k, :], -1.0))
        best, j = cand.max(-1) if cand.shape[-1] else (torch.full_like(scores[..., k], -1.0), None)
        hit = active[..., k] & (best >= iou)
        if j is not None:
            free = free & ~(F.one_hot(j, free.shape[-1]).bool() & hit.unsqueeze(-1))
        tp = tp + hit.sum()
    n_pred, n_gt = int(active.sum()), int(gt_valid.bool().sum())
    return dict(recall=int(tp) / n_gt if n_gt else 1.0, precision=int(tp) / n_pred if n_pred else 1.0,
                tp=int(tp), n_pred=n_pred, n_gt=n_gt)


class GroundingDinoBackend:
    """Grounding DINO (transformers) behind the same (boxes, scores) interface, one phrase a row as strings.
    `GroundingDinoBackend.from_pretrained(path)` loads a local model and its tokenizer (no download), or pass a
    model (GroundingDinoForObjectDetection) and a BERT tokenizer. Frames are resized and normalised here in torch,
    as GroundingDinoImageProcessor does (shorter side `resize`, ImageNet mean/std), because that processor needs
    torchvision and PIL."""

    MEAN, STD = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)

    def __init__(self, model, tokenizer, resize: int = 800):
        self.model, self.tokenizer, self.resize = model.eval(), tokenizer, resize

    @classmethod
    def from_pretrained(cls, path: str, resize: int = 800) -> "GroundingDinoBackend":
        from transformers import AutoModelForZeroShotObjectDetection, AutoTokenizer
        return cls(AutoModelForZeroShotObjectDetection.from_pretrained(path, local_files_only=True),
                   AutoTokenizer.from_pretrained(path, local_files_only=True), resize)

    @torch.no_grad()
    def detect(self, frames: torch.Tensor, phrases: list[str], max_boxes: int = 16):
        """frames (B,3,H,W) float [0,1], phrases B strings → boxes (B,K,4) pixels, scores (B,K) descending.
        A box's score is its query's best token probability over the phrase's own tokens (what the processor's
        post-processing compares with box_threshold)."""
        _check_frames(frames)
        B, _, H, W = frames.shape
        if len(phrases) != B or any(not isinstance(p, str) or not p.strip() for p in phrases):
            raise ValueError(f"phrases must be {B} non-empty strings (one a frame), got {phrases!r}")
        scale = self.resize / min(H, W)
        x = F.interpolate(frames.float().clamp(0, 1), size=(round(H * scale), round(W * scale)), mode="bilinear",
                          align_corners=False, antialias=scale < 1)
        mean, std = torch.tensor(self.MEAN).view(1, 3, 1, 1), torch.tensor(self.STD).view(1, 3, 1, 1)
        # Grounding DINO expects lower-case phrases ended by '.'
        text = self.tokenizer([p.strip().lower().rstrip(".") + "." for p in phrases], return_tensors="pt",
                              padding=True)
        out = self.model(pixel_values=(x - mean) / std, **text)
        ids = text["input_ids"]
        tok = self.tokenizer
        special = torch.tensor(tok.convert_tokens_to_ids([tok.cls_token, tok.sep_token, tok.pad_token, "."]))
        keep = text["attention_mask"].bool() & ~torch.isin(ids, special)              # the phrase's own tokens
        prob = torch.sigmoid(out.logits[..., :ids.shape[1]]).masked_fill(~keep[:, None, :], 0).amax(-1)  # (B,Q)
        k = min(max_boxes, prob.shape[1])
        scores, idx = prob.topk(k, dim=1)
        cxcywh = out.pred_boxes.gather(1, idx.unsqueeze(-1).expand(B, k, 4)).float()
        side = torch.tensor([W, H, W, H], dtype=torch.float32)
        xyxy = torch.cat([cxcywh[..., :2] - cxcywh[..., 2:] / 2, cxcywh[..., :2] + cxcywh[..., 2:] / 2], -1) * side
        boxes = torch.minimum(xyxy.clamp(min=0), side)
        if k < max_boxes:
            boxes, scores = F.pad(boxes, (0, 0, 0, max_boxes - k)), F.pad(scores, (0, max_boxes - k))
        return boxes, scores


def bench(cfg: LayoutConfig | None = None, image_size: int = 128, phrases: int = 1, threads: int = 2,
          batch: int = 1, reps: int = 30) -> dict:
    """Milliseconds per frame of Localiser.detect (random weights; the cost does not depend on them) with `phrases`
    phrases a frame, on `threads` CPU threads. Returns dict(ms_per_frame (median), ms_min, batch, phrases, threads,
    image_size)."""
    cfg = cfg or LayoutConfig()
    model = Localiser(cfg).eval()
    frames = torch.rand(batch, 3, image_size, image_size)
    text, mask = torch.randn(batch, phrases, 3, cfg.text_dim), torch.ones(batch, phrases, 3, dtype=torch.bool)
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        for _ in range(3):
            model.detect(frames, text, mask)
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            model.detect(frames, text, mask)
            times.append(time.perf_counter() - t0)
    finally:
        torch.set_num_threads(old)
    times.sort()
    # the minimum is the least disturbed by other processes on a shared machine; the median is what is typical
    return dict(ms_per_frame=1000 * times[len(times) // 2] / batch, ms_min=1000 * times[0] / batch, batch=batch,
                phrases=phrases, threads=threads, image_size=image_size)
