"""ICMP: instruction-conditioned motion prediction (SSI-Policy paper, section III-C), after ATM's Track Transformer.

Given one RGB frame, the instruction and the layout map, the track transformer predicts where N points of the scene
will move over the next H' = 16 steps. It learns from action-free video only (frames + instruction + point tracks),
so any embodiment's clips, a "human hand" proxy or a user's own video can train it. The paper's contribution here is
hybrid sampling of the query points: half uniform over the image, half from high-confidence regions of the layout
map, so that most queried points sit on the objects that will actually move.

The model (after ATM, Large-Trajectory-Model/ATM): the frame (plus the layout map as a 4th channel) is cut into
patches with fixed 2D sin-cos positions; in training half of the patches are replaced by a mask token and a head
reconstructs their pixels (MAE-style). The text tokens are projected and all kept (ATM pools one BERT token). Each
point's track, with every future step overwritten by its start position, is cut along time by a Conv1d
(kernel = stride = time_patch: 4 in `paper`, as ATM; 16, one token per point, in `cpu`) with a learned time
embedding. Two additions for small models, not in ATM: each track token also gets the sin-cos code of its start
and a linear embedding of the RGB + layout values in a 3x3 neighbourhood around it, and the head predicts offsets
from the start (so step 0 is exact). A pre-norm transformer mixes all tokens; a linear head turns each track token
into time_patch future (x, y). Loss: 10 * visibility-weighted track MSE (invisible points weigh 0.1) + 1 * MSE of
the masked patches (the cpu preset masks nothing and so trains on the track loss alone; see MotionConfig.cpu).

Ground-truth tracks come from the simulator's labels (sim.episode_tracks) or, for any video, from `lk_tracks`:
OpenCV pyramidal Lucas-Kanade with a forward-backward check, keeping moving points plus a grid, as ATM keeps tracks.

All coordinates are (x, y) normalised by (W, H) unless a name says px. Pixel (i, j) covers [j, j+1) x [i, i+1), so
its centre is (j + 0.5, i + 0.5); OpenCV puts pixel centres on integers, hence the 0.5 shifts around cv2 calls.
The model works on single views: callers flatten (B, V) into the batch.

Public API
    MotionConfig.paper() / MotionConfig.cpu()
    TrackTransformer(cfg)
        .forward(frames, text, text_mask, layout, points, mask_ratio) -> dict   (training; see track_loss)
        .predict(frames, text, text_mask, layout, points) -> (B, N, H', 2)    (inference, no masking)
    track_loss(out, tracks, vis, cfg) -> (loss, parts)
    make_optimizer(model) -> torch.optim.Adam;  train_step(model, opt, batch, generator) -> float
    sample_points(layout, n, mode="hybrid"|"uniform", threshold, generator) -> (B, n, 2)
    sample_training_points(tracks, vis, n, generator) -> (tracks (B, n, T, 2), vis (B, n, T))
    augment(frames, layout, tracks, cfg, generator) -> (frames, layout, tracks)  (colour jitter + consistent shift)
    lk_tracks(frames, query) -> (tracks (T, N, 2) px, vis (T, N));  read_video(path);  video_tracks(path) -> dict
    make_windows(frames, tracks_px, vis, horizon) -> dict of training windows for one video
    to_normalised / to_pixels;  ade_fde(pred, gt, vis, size) -> (ade_px, fde_px);  still_tracks(gt)
    moving_share(tracks, size, min_px);  bench(cfg, views, points, threads) -> ms per prediction

Example
    cfg = MotionConfig.cpu()
    model = TrackTransformer(cfg)
    opt = make_optimizer(model)
    batch = {"frames": (B,3,H,W) in [0,1], "layout": (B,1,H,W), "text": (B,L,64), "text_mask": (B,L),
             "tracks": (B,N,16,2) normalised, "vis": (B,N,16)}
    loss = train_step(model, opt, batch)
    points = sample_points(layout, 64)                        # hybrid: half on the layout map
    tracks = model.predict(frames, text, text_mask, layout, points)   # (B, 64, 16, 2), tracks[:, :, 0] == points
"""
import os
import time
from dataclasses import dataclass

import cv2
import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class MotionConfig:
    image_size: int = 128       # frames (and the layout map) are resized to this square before patching
    patch_size: int = 16
    width: int = 384
    depth: int = 8
    heads: int = 8
    mlp_ratio: int = 4
    dropout: float = 0.2
    text_dim: int = 64
    horizon: int = 16           # H': predicted steps, the first being the start point
    time_patch: int = 4         # Conv1d kernel = stride along time: horizon / time_patch tokens per point
    mask_ratio: float = 0.5     # MAE-style share of patches masked during training
    track_weight: float = 10.0
    recon_weight: float = 1.0
    invisible_weight: float = 0.1
    train_points: int = 32      # points per sample in training, drawn from those visible at the first frame
    lr: float = 1e-4
    grad_clip: float = 10.0
    aug_prob: float = 0.9
    jitter: float = 0.3         # colour jitter strength (brightness, contrast, saturation)
    shift_frac: float = 4 / 128  # max shift as a share of the image side (ATM: +-4 px at 128)

    @classmethod
    def paper(cls) -> "MotionConfig":
        """Near ATM: 128^2 input, 16-px patches (64 tokens), width 384, depth 8, 8 heads, 4 tokens per point."""
        return cls()

    @classmethod
    def cpu(cls) -> "MotionConfig":
        """Trains in minutes on 2 CPU cores: 64^2 input, 8-px patches (still 64 tokens), width 96, depth 3.

        One token per point (time_patch = horizon): the future is masked, so ATM's 4 tokens of a point carry the
        same input and only make prediction ~2.5x slower.
        No patch masking (so no reconstruction loss): in a few hundred steps it only slows the track loss down
        (with ATM's masking and weights, no better than points standing still); the paper preset keeps ATM's MAE
        objective."""
        return cls(image_size=64, patch_size=8, width=96, depth=3, heads=4, dropout=0.0, time_patch=16, lr=1e-3,
                   mask_ratio=0.0)


# ---- coordinates and metrics ----

def to_normalised(px: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(..., 2) pixel (x, y) -> normalised by (W, H); size = (H, W)."""
    return px / px.new_tensor([size[1], size[0]])


def to_pixels(xy: torch.Tensor, size: tuple[int, int]) -> torch.Tensor:
    """(..., 2) normalised (x, y) -> pixels; size = (H, W)."""
    return xy * xy.new_tensor([size[1], size[0]])


def still_tracks(gt: torch.Tensor) -> torch.Tensor:
    """The 'points stay still' baseline: (..., N, T, 2) tracks with every step equal to the first."""
    return gt[..., :1, :].expand_as(gt)


def ade_fde(pred: torch.Tensor, gt: torch.Tensor, vis: torch.Tensor, size: tuple[int, int]) -> tuple[float, float]:
    """Average / final displacement error in pixels over visible future steps.

    pred, gt (..., N, T, 2) normalised, vis (..., N, T) bool, size (H, W). Step 0 is the given start, so ADE
    averages steps 1..T-1 and FDE the last step, each over the points visible there.
    """
    err = (to_pixels(pred, size) - to_pixels(gt, size)).norm(dim=-1)
    v = vis.bool()
    ade = err[..., 1:][v[..., 1:]].mean()
    fde = err[..., -1][v[..., -1]].mean()
    return float(ade), float(fde)


def moving_share(tracks: torch.Tensor, size: tuple[int, int], min_px: float = 2.0) -> float:
    """Share of points whose track (..., N, T, 2) normalised ever moves more than min_px from its start."""
    disp = (to_pixels(tracks, size) - to_pixels(tracks[..., :1, :], size)).norm(dim=-1).amax(dim=-1)
    return float((disp > min_px).float().mean())


# ---- the track transformer ----

def sincos_2d(xy: torch.Tensor, dim: int) -> torch.Tensor:
    """(..., 2) positions in [0, 1] -> (..., dim) fixed sin-cos code (dim/2 for x, dim/2 for y), as MAE / ATM."""
    quarter = dim // 4
    freqs = 1.0 / 10000 ** (torch.arange(quarter, dtype=torch.float32, device=xy.device) / quarter)
    # Scaled to the patch-grid range MAE uses, so neighbouring patches get distinct codes at every frequency band.
    ang = (xy[..., :, None] * 64.0) * freqs                        # (..., 2, quarter)
    return torch.cat([ang.sin(), ang.cos()], dim=-1).flatten(-2)  # (..., dim)


class Block(nn.Module):
    """Pre-norm transformer block on F.scaled_dot_product_attention."""

    def __init__(self, width: int, heads: int, mlp_ratio: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1, self.norm2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width),
                                 nn.Dropout(dropout))

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None) -> torch.Tensor:
        B, S, D = x.shape
        q, k, v = self.qkv(self.norm1(x)).view(B, S, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask,
                                           dropout_p=self.dropout if self.training else 0.0)
        x = x + self.proj(a.transpose(1, 2).reshape(B, S, D))
        return x + self.mlp(self.norm2(x))


class TrackTransformer(nn.Module):
    """Frame patches + layout channel + text tokens + track tokens -> future tracks (B, N, H', 2)."""

    def __init__(self, cfg: MotionConfig):
        super().__init__()
        if cfg.image_size % cfg.patch_size or cfg.horizon % cfg.time_patch or cfg.width % (4 * cfg.heads):
            raise ValueError(f"MotionConfig: image_size {cfg.image_size} must divide by patch_size {cfg.patch_size}, "
                             f"horizon {cfg.horizon} by time_patch {cfg.time_patch}, width {cfg.width} by 4*heads")
        self.cfg = cfg
        g = cfg.image_size // cfg.patch_size
        D = cfg.width
        self.patch_embed = nn.Conv2d(4, D, cfg.patch_size, stride=cfg.patch_size)  # RGB + layout map
        centres = (torch.stack(torch.meshgrid(torch.arange(g), torch.arange(g), indexing="xy"), -1) + 0.5) / g
        self.register_buffer("patch_pos", sincos_2d(centres.reshape(1, g * g, 2), D), persistent=False)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, D))
        self.text_proj = nn.Linear(cfg.text_dim, D)
        self.track_embed = nn.Conv1d(2, D, cfg.time_patch, stride=cfg.time_patch)
        # A 3x3 neighbourhood of the 4 input channels (RGB + layout), half a patch apart, around each start point.
        step = cfg.patch_size / 2 / cfg.image_size
        self.register_buffer("look", step * torch.stack(torch.meshgrid(torch.arange(-1.0, 2), torch.arange(-1.0, 2),
                                                                      indexing="xy"), -1).reshape(9, 2),
                             persistent=False)
        self.point_embed = nn.Linear(4 * 9, D)
        self.time_embed = nn.Parameter(0.02 * torch.randn(1, 1, cfg.horizon // cfg.time_patch, D))
        self.blocks = nn.ModuleList(Block(D, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(D)
        self.track_head = nn.Linear(D, 2 * cfg.time_patch)
        # Zero offsets at the start: an untrained model predicts 'points stay still', and training improves on it.
        nn.init.zeros_(self.track_head.weight)
        nn.init.zeros_(self.track_head.bias)
        self.patch_head = nn.Linear(D, 3 * cfg.patch_size ** 2)

    def _check(self, frames, text, text_mask, layout, points):
        B = frames.shape[0] if frames.ndim == 4 else -1
        if frames.ndim != 4 or frames.shape[1] != 3 or not frames.is_floating_point():
            raise ValueError(f"frames: expected (B, 3, H, W) float in [0, 1], got {tuple(frames.shape)} {frames.dtype}")
        if layout.ndim != 4 or layout.shape[:2] != (B, 1):
            raise ValueError(f"layout: expected ({B}, 1, H, W), got shape {tuple(layout.shape)}")
        if text.ndim != 3 or text.shape[0] != B or text.shape[2] != self.cfg.text_dim or text_mask.shape != text.shape[:2]:
            raise ValueError(f"text: expected ({B}, L, {self.cfg.text_dim}) with mask ({B}, L), "
                             f"got {tuple(text.shape)} and {tuple(text_mask.shape)}")
        if points.ndim != 3 or points.shape[0] != B or points.shape[1] < 1 or points.shape[2] != 2:
            raise ValueError(f"points: expected ({B}, N >= 1, 2) normalised (x, y), got shape {tuple(points.shape)}")

    def _pixels(self, frames: torch.Tensor, layout: torch.Tensor) -> torch.Tensor:
        """(B, 4, S, S): RGB in [-1, 1] (as ATM) and the layout map, both at the model's resolution."""
        S = self.cfg.image_size

        def fit(x):
            return x if x.shape[-2:] == (S, S) else F.interpolate(x, size=(S, S), mode="bilinear", antialias=True)
        return torch.cat([fit(frames) * 2 - 1, fit(layout.to(frames.dtype))], 1)

    def forward(self, frames: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor, layout: torch.Tensor,
                points: torch.Tensor, mask_ratio: float = 0.0) -> dict:
        """frames (B,3,H,W) [0,1], text (B,L,text_dim), text_mask (B,L) True = real, layout (B,1,h,w) [0,1],
        points (B,N,2) normalised start points. Returns {"tracks" (B,N,H',2), "patches" (B,P,3p^2) predicted,
        "target" (B,P,3p^2), "masked" (B,P) bool} — the last three feed the reconstruction loss (patches and
        target are None when nothing is masked)."""
        self._check(frames, text, text_mask, layout, points)
        cfg = self.cfg
        B, N = points.shape[:2]
        pix = self._pixels(frames, layout)
        img = self.patch_embed(pix).flatten(2).transpose(1, 2)           # (B, P, D)
        P = img.shape[1]
        masked = torch.zeros(B, P, dtype=torch.bool, device=img.device)
        n_mask = int(P * mask_ratio)
        if n_mask:
            masked.scatter_(1, torch.rand(B, P, device=img.device).argsort(1)[:, :n_mask], True)
            img = torch.where(masked[..., None], self.mask_token.to(img.dtype), img)
        img = img + self.patch_pos

        # Every future step carries the start position: the model must infer motion, not copy it.
        K = cfg.horizon // cfg.time_patch
        seq = points.reshape(B * N, 2, 1).expand(B * N, 2, cfg.horizon)
        trk = self.track_embed(seq).transpose(1, 2).reshape(B, N, K, -1) + self.time_embed
        # What lies under a point (its colour, whether the layout map marks it) and the same sin-cos code as the
        # patches: a small model learns slowly to find these from a linear (x, y) embedding alone, as ATM has it.
        grid = (points[:, :, None] + self.look) * 2 - 1                   # (B, N, 9, 2) in grid_sample's [-1, 1]
        under = F.grid_sample(pix, grid, align_corners=False, padding_mode="border")   # (B, 4, N, 9)
        under = self.point_embed(under.permute(0, 2, 1, 3).reshape(B, N, 36))
        trk = (trk + (sincos_2d(points, cfg.width) + under)[:, :, None]).reshape(B, N * K, -1)

        txt = self.text_proj(text)
        x = torch.cat([img, txt, trk], 1)
        attn_mask = None
        if not bool(text_mask.all()):
            keep = torch.ones(B, x.shape[1], dtype=torch.bool, device=x.device)
            keep[:, P:P + text.shape[1]] = text_mask
            attn_mask = keep[:, None, None, :]
        for blk in self.blocks:
            x = blk(x, attn_mask)
        x = self.norm(x)

        # Offsets from the start, so step 0 is exact.
        delta = self.track_head(x[:, -N * K:]).reshape(B, N, cfg.horizon, 2)
        tracks = points[:, :, None] + torch.cat([torch.zeros_like(delta[:, :, :1]), delta[:, :, 1:]], 2)
        if not n_mask:
            return {"tracks": tracks, "patches": None, "target": None, "masked": masked}
        p = cfg.patch_size
        target = F.unfold(pix[:, :3], p, stride=p).transpose(1, 2)       # (B, P, 3p^2)
        return {"tracks": tracks, "patches": self.patch_head(x[:, :P]), "target": target, "masked": masked}

    @torch.no_grad()
    def predict(self, frames: torch.Tensor, text: torch.Tensor, text_mask: torch.Tensor, layout: torch.Tensor,
                points: torch.Tensor) -> torch.Tensor:
        """Inference without masking: (B, N, H', 2) normalised absolute positions, [:, :, 0] == points."""
        was = self.training
        self.eval()
        out = self.forward(frames, text, text_mask, layout, points)["tracks"]
        self.train(was)
        return out


def track_loss(out: dict, tracks: torch.Tensor, vis: torch.Tensor, cfg: MotionConfig) -> tuple[torch.Tensor, dict]:
    """ATM's loss: track_weight * visibility-weighted MSE + recon_weight * MSE of the masked patches.

    out from TrackTransformer.forward; tracks (B, N, H', 2) normalised ground truth; vis (B, N, H') bool."""
    w = torch.where(vis.bool(), 1.0, cfg.invisible_weight)[..., None]
    track = (w * (out["tracks"] - tracks) ** 2).mean()
    m = out["masked"]
    recon = ((out["patches"] - out["target"]) ** 2)[m].mean() if bool(m.any()) else torch.zeros((), device=m.device)
    loss = cfg.track_weight * track + cfg.recon_weight * recon
    return loss, {"track": float(track.detach()), "recon": float(recon.detach())}


# ---- sampling ----

def sample_points(layout: torch.Tensor, n: int, mode: str = "hybrid", threshold: float = 0.35,
                  generator: torch.Generator | None = None) -> torch.Tensor:
    """Query points (B, n, 2) normalised for layout maps (B, 1, H, W) in [0, 1].

    hybrid: n // 2 points drawn from pixels with map >= threshold (weighted by the map, jittered inside the pixel),
    the rest uniform over the image; a sample whose map has no such pixel gets all uniform points.
    uniform: all points uniform (the paper's VAR ablation)."""
    if layout.ndim != 4 or layout.shape[1] != 1:
        raise ValueError(f"layout: expected (B, 1, H, W), got shape {tuple(layout.shape)}")
    if n < 1:
        raise ValueError(f"n: expected at least 1 point to sample, got {n} points")
    if mode not in ("hybrid", "uniform"):
        raise ValueError(f"mode: expected 'hybrid' or 'uniform', got {mode!r}")
    B, _, H, W = layout.shape
    pts = torch.rand(B, n, 2, generator=generator)
    k = n // 2
    if mode == "uniform" or k == 0:
        return pts.to(layout.device)
    m = layout[:, 0].flatten(1).float().cpu()
    w = torch.where(m >= threshold, m, 0.0)
    has = w.sum(1) > 0
    if bool(has.any()):
        idx = torch.multinomial(w[has], k, replacement=True, generator=generator)   # (b, k)
        cell = torch.stack([idx % W, idx // W], -1).float() + torch.rand(idx.shape + (2,), generator=generator)
        pts[has, :k] = cell / torch.tensor([W, H], dtype=torch.float32)
    return pts.to(layout.device)


def sample_training_points(tracks: torch.Tensor, vis: torch.Tensor, n: int = 32,
                           generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Draw n tracks per sample with replacement among those visible at the first frame, as ATM.

    tracks (B, N, T, 2), vis (B, N, T) -> (B, n, T, 2), (B, n, T). A sample with no visible start draws from all."""
    if tracks.ndim != 4 or tracks.shape[1] < 1 or vis.shape != tracks.shape[:3]:
        raise ValueError(f"tracks: expected (B, N >= 1, T, 2) with vis (B, N, T), "
                         f"got {tuple(tracks.shape)} and {tuple(vis.shape)}")
    w = vis[:, :, 0].float().cpu()
    w = torch.where(w.sum(1, keepdim=True) > 0, w, torch.ones_like(w))
    idx = torch.multinomial(w, n, replacement=True, generator=generator).to(tracks.device)   # (B, n)
    return (tracks.gather(1, idx[:, :, None, None].expand(-1, -1, *tracks.shape[2:])),
            vis.gather(1, idx[:, :, None].expand(-1, -1, vis.shape[2])))


# ---- augmentation and training ----

def augment(frames: torch.Tensor, layout: torch.Tensor, tracks: torch.Tensor, cfg: MotionConfig,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Colour jitter and a random shift with replicate padding, tracks shifted with the image.

    frames (B,3,H,W) [0,1], layout (B,1,H,W), tracks (B,N,T,2) normalised. Each sample is augmented with
    probability cfg.aug_prob. The shift pads by s px and crops at offset (ox, oy) in [0, 2s], so image content
    moves by (s - ox, s - oy) px: x gets the horizontal offset, y the vertical one (ATM's code adds the
    vertical offset to x)."""
    B, _, H, W = frames.shape
    on = torch.rand(B, generator=generator) < cfg.aug_prob
    j = cfg.jitter
    bright, contrast, sat = (1 - j + 2 * j * torch.rand(3, B, 1, 1, 1, generator=generator)).to(frames.device)
    x = frames * bright
    x = (x - x.mean((1, 2, 3), keepdim=True)) * contrast + x.mean((1, 2, 3), keepdim=True)
    gray = (x * x.new_tensor([0.299, 0.587, 0.114])[:, None, None]).sum(1, keepdim=True)
    x = ((x - gray) * sat + gray).clamp(0, 1)
    frames = torch.where(on.to(frames.device)[:, None, None, None], x, frames)

    s = max(1, round(cfg.shift_frac * min(H, W)))
    off = torch.randint(0, 2 * s + 1, (B, 2), generator=generator)
    off[~on] = s
    both = F.pad(torch.cat([frames, layout], 1), (s, s, s, s), mode="replicate")
    both = torch.stack([both[b, :, oy:oy + H, ox:ox + W] for b, (ox, oy) in enumerate(off.tolist())])
    move = (s - off).float().to(tracks.device) / tracks.new_tensor([W, H])
    return both[:, :3], both[:, 3:], tracks + move[:, None, None, :]


def make_optimizer(model: TrackTransformer) -> torch.optim.Adam:
    return torch.optim.Adam(model.parameters(), lr=model.cfg.lr)


def train_step(model: TrackTransformer, opt: torch.optim.Optimizer, batch: dict,
               generator: torch.Generator | None = None) -> float:
    """One step on batch {"frames" (B,3,H,W) [0,1], "layout" (B,1,H,W), "text" (B,L,D), "text_mask" (B,L),
    "tracks" (B,N,H',2) normalised, "vis" (B,N,H')}. Only these keys are read: never actions."""
    cfg = model.cfg
    model.train()
    frames, layout, tracks = augment(batch["frames"], batch["layout"], batch["tracks"], cfg, generator)
    tracks, vis = sample_training_points(tracks, batch["vis"], cfg.train_points, generator)
    out = model(frames, batch["text"], batch["text_mask"], layout, tracks[:, :, 0], mask_ratio=cfg.mask_ratio)
    loss, _ = track_loss(out, tracks, vis, cfg)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
    opt.step()
    return float(loss.detach())


def make_windows(frames: torch.Tensor, tracks_px: torch.Tensor, vis: torch.Tensor, horizon: int = 16,
                 stride: int = 1) -> dict:
    """Training windows from one video: frames (T,H,W,3) uint8, tracks_px (T,N,2), vis (T,N) ->
    {"frames" (n,3,H,W) [0,1], "tracks" (n,N,horizon,2) normalised, "vis" (n,N,horizon)}, one window per start
    t0 = 0, stride, ...; steps past the end repeat the last frame (the scene has stopped)."""
    T, H, W, _ = frames.shape
    if tracks_px.shape[0] != T or vis.shape != tracks_px.shape[:2]:
        raise ValueError(f"tracks_px: expected ({T}, N, 2) with vis ({T}, N), "
                         f"got {tuple(tracks_px.shape)} and {tuple(vis.shape)}")
    t0 = torch.arange(0, T, stride)
    steps = (t0[:, None] + torch.arange(horizon)).clamp(max=T - 1)      # (n, horizon)
    return {"frames": frames[t0].permute(0, 3, 1, 2).float() / 255,
            "tracks": to_normalised(tracks_px[steps].transpose(1, 2).float(), (H, W)),
            "vis": vis[steps].transpose(1, 2)}


# ---- ground truth from any video: Lucas-Kanade ----

def lk_tracks(frames: torch.Tensor, query: torch.Tensor | None = None, fb_px: float = 1.0, min_var: float = 10.0,
              spacing: int = 4, grid: int = 7, win: int = 15, levels: int = 3) -> tuple[torch.Tensor, torch.Tensor]:
    """Pyramidal Lucas-Kanade tracks from frame 0 with a forward-backward consistency check.

    frames (T,H,W,3) uint8 RGB; query (N,2) pixel (x, y) or None. With None, candidates on a grid every `spacing`
    px are tracked and those whose positions vary by more than min_var px^2 over time are kept, plus a double
    grid x grid of points (as ATM keeps moving tracks plus a grid). A point is visible while every step so far
    passed the check (forward-backward error < fb_px, inside the image); a lost point stays where it was lost.
    Returns tracks (T,N,2) pixels and vis (T,N) bool."""
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != torch.uint8 or frames.shape[0] < 1:
        raise ValueError(f"frames: expected (T, H, W, 3) uint8, got {tuple(frames.shape)} {frames.dtype}")
    T, H, W, _ = frames.shape
    if query is None:
        ys, xs = torch.meshgrid(torch.arange(spacing / 2, H, spacing), torch.arange(spacing / 2, W, spacing),
                                indexing="ij")
        cells = (torch.arange(grid) + 0.5) / grid
        g1 = torch.stack(torch.meshgrid(cells, cells, indexing="xy"), -1).reshape(-1, 2)
        g2 = (g1 + 0.5 / grid).clamp(max=1 - 0.25 / grid)                 # the second, offset grid
        fixed = to_pixels(torch.cat([g1, g2]), (H, W))
        cand = torch.cat([torch.stack([xs, ys], -1).reshape(-1, 2), fixed])
        always = torch.arange(len(cand)) >= len(cand) - len(fixed)
    else:
        if query.ndim != 2 or query.shape[1] != 2 or query.shape[0] < 1:
            raise ValueError(f"query: expected (N >= 1, 2) pixel (x, y), got shape {tuple(query.shape)}")
        cand = query.float()
    gray = [cv2.cvtColor(f.numpy(), cv2.COLOR_RGB2GRAY) for f in frames]
    lk = dict(winSize=(win, win), maxLevel=levels,
              criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    pos = (cand - 0.5).float().contiguous()              # cv2 puts pixel centres on integers
    alive = torch.ones(len(cand), dtype=torch.bool)
    tracks, vis = [pos.clone()], [alive.clone()]
    for t in range(1, T):
        prev = pos.reshape(-1, 1, 2).numpy()
        nxt, st, _ = cv2.calcOpticalFlowPyrLK(gray[t - 1], gray[t], prev, None, **lk)
        back, st2, _ = cv2.calcOpticalFlowPyrLK(gray[t], gray[t - 1], nxt, None, **lk)
        nxt, back = torch.from_numpy(nxt).reshape(-1, 2), torch.from_numpy(back).reshape(-1, 2)
        ok = (torch.from_numpy(st).reshape(-1).bool() & torch.from_numpy(st2).reshape(-1).bool()
              & ((back - pos).norm(dim=1) < fb_px)
              & (nxt[:, 0] >= -0.5) & (nxt[:, 0] <= W - 0.5) & (nxt[:, 1] >= -0.5) & (nxt[:, 1] <= H - 0.5))
        alive = alive & ok
        pos = torch.where(alive[:, None], nxt, pos).contiguous()
        tracks.append(pos.clone())
        vis.append(alive.clone())
    tracks, vis = torch.stack(tracks) + 0.5, torch.stack(vis)
    if query is not None:
        return tracks, vis
    keep = (tracks.var(dim=0, correction=0).sum(-1) > min_var) | always
    return tracks[:, keep], vis[:, keep]


def read_video(path: str, size: int | None = None, max_frames: int | None = None) -> torch.Tensor:
    """(T, H, W, 3) uint8 RGB frames of a video file (optionally resized to size x size)."""
    cap = cv2.VideoCapture(str(path))
    frames = []
    while cap.isOpened() and (max_frames is None or len(frames) < max_frames):
        ok, bgr = cap.read()
        if not ok:
            break
        if size is not None:
            bgr = cv2.resize(bgr, (size, size), interpolation=cv2.INTER_AREA)
        frames.append(torch.from_numpy(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)))
    cap.release()
    if not frames:
        raise ValueError(f"video: cannot read any frame from {str(path)!r} (expected a video file OpenCV can decode)")
    return torch.stack(frames)


def video_tracks(path: str, size: int | None = 128, max_frames: int | None = None, **lk) -> dict:
    """Tracks for any video (for `ssi.py tracks --video clip.mp4 --out clip_tracks.pt`): {"tracks" (T,N,2) px,
    "vis" (T,N) bool, "image_size" (H, W), "num_frames", "video"}. The frames are resized to size x size
    (None keeps them) so the pixels match what the model sees; lk goes to lk_tracks."""
    frames = read_video(path, size, max_frames)
    tracks, vis = lk_tracks(frames, None, **lk)
    return {"tracks": tracks, "vis": vis, "image_size": tuple(frames.shape[1:3]), "num_frames": frames.shape[0],
            "video": os.path.basename(str(path))}


# ---- speed ----

@torch.no_grad()
def bench(cfg: MotionConfig | None = None, views: int = 2, points: int = 64, threads: int = 2,
          repeats: int = 30) -> float:
    """Median ms of one predict() for `views` frames x `points` points (random weights), with `threads` threads."""
    cfg = cfg or MotionConfig.cpu()
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    model = TrackTransformer(cfg).eval()
    S = 128
    args = (torch.rand(views, 3, S, S), torch.randn(views, 12, cfg.text_dim), torch.ones(views, 12, dtype=torch.bool),
            torch.rand(views, 1, S, S), torch.rand(views, points, 2))
    for _ in range(3):
        model.predict(*args)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        model.predict(*args)
        times.append(1000 * (time.perf_counter() - t))
    torch.set_num_threads(old)
    return sorted(times)[len(times) // 2]
