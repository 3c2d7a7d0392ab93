"""MDE — monocular depth features for the Structured Scene Interface (paper §III-C, "MDE").

The paper runs Depth Anything V2 off the shelf and hands the planner its intermediate features. No weights can be
downloaded here, so the default is a small encoder–decoder trained on the simulator's privileged depth labels with
the affine-invariant loss of MiDaS / Depth Anything (prediction and target normalised per image by median and mean
absolute deviation, then L1 plus multi-scale gradient matching), so the network learns *relative* depth — the part a
single RGB image determines. It is scored the standard way: per-image least-squares scale and shift, then AbsRel and
δ<1.25. At inference it sees RGB only; the planner consumes the intermediate features, frozen.
Depth Anything V2 itself is an optional backend (`DepthAnythingBackend`, needs `transformers` and a local
checkpoint) with the same interface.

Public API
    DepthConfig                        sizes and training knobs; presets DepthConfig.cpu() (default), .paper()
    DepthNet(cfg)                      forward(frames (B,V,3,H,W) or (B,3,H,W) float32 in [0,1])
                                         -> features (B,V,C,h,w), rel_depth (B,V,1,H,W) (larger = farther;
                                         trained to be the depth normalised per image: median 0, mean |dev| 1)
    align_scale_shift(pred, target, valid) -> pred least-squares aligned per image (scale >= 0), (N,H,W)
    ssi_loss(pred, target, valid, ...)   scale-and-shift-invariant L1 + gradient matching (a scalar)
                                         (pred, target, valid: any (..., H, W), flattened to images)
    depth_metrics(pred, target, valid)   dict(absrel, delta1) after alignment
    baseline_metrics(target, valid, train_depth, train_valid) -> {'constant': ..., 'per_image_mean': ...,
                                         'mean_map': ...} (the trivial predictions the model must beat)
    train_step(model, opt, frames, depth, valid=None) -> float (one optimiser step; ssi.py owns the loop)
    DepthAnythingBackend(path_or_config, feat_hw=16)  same interface on Depth Anything V2 (optional)
    bench(model, batch=32, size=128, threads=2) -> ms per frame

Sizes (cpu preset, 128×128 input): features are 16 channels × 16 × 16 = 4,096 floats = 16 KiB per view in float32
(32 KiB per two-view step, ~1 GB for 30k steps; half that cached as float16). 80 k parameters, 35 M MACs per frame.

Example
    cfg = DepthConfig.cpu(); net = DepthNet(cfg); opt = torch.optim.AdamW(net.parameters(), cfg.lr)
    loss = train_step(net, opt, frames, depth)            # frames (B,V,3,H,W) [0,1], depth (B,V,H,W) metres
    net.eval(); feats, rel = net(frames)                  # (B,V,16,16,16), (B,V,1,128,128)
    print(depth_metrics(rel, depth, depth > 0))          # {'absrel': ..., 'delta1': ...}
"""
import time
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F


@dataclass
class DepthConfig:
    widths: tuple = (16, 24, 32, 48)  # encoder channels at 1/2, 1/4, 1/8, 1/16 of the input
    feat_dim: int = 16                # C of the features handed to the planner
    dec_dims: tuple = (16, 8)         # decoder channels at 1/4 and 1/2 of the input
    grad_weight: float = 0.5          # gradient-matching weight (MiDaS uses 0.5)
    grad_scales: int = 4
    lr: float = 5e-3                  # AdamW; learns fastest as the peak of a one-cycle schedule
    weight_decay: float = 1e-4
    jitter: float = 0.2               # colour-jitter strength in train_step (0 = off)
    flip: bool = True                 # horizontal flip in train_step (depth flips with the image)
    anchor_weight: float = 1.0        # train_step's pull of the raw prediction to the normalised target (see there)

    @classmethod
    def cpu(cls) -> "DepthConfig":
        return cls()

    @classmethod
    def paper(cls) -> "DepthConfig":
        # The paper uses Depth Anything V2 (see DepthAnythingBackend); this is the widest in-house stand-in.
        return cls(widths=(32, 48, 64, 96), feat_dim=32, dec_dims=(32, 16))


def _check_frames(frames: torch.Tensor) -> tuple[torch.Tensor, bool]:
    """(B,V,3,H,W) or (B,3,H,W) float -> (B*V,3,H,W), and whether a view axis was given."""
    if not torch.is_tensor(frames) or not frames.is_floating_point():
        got = frames.dtype if torch.is_tensor(frames) else type(frames).__name__
        raise ValueError(f"frames: expected a float tensor in [0, 1] (B,V,3,H,W) or (B,3,H,W), got dtype {got}")
    if frames.dim() not in (4, 5) or frames.shape[-3] != 3 or frames.shape[-1] % 16 or frames.shape[-2] % 16:
        raise ValueError(f"frames: expected shape (B,V,3,H,W) or (B,3,H,W) with H, W multiples of 16, "
                         f"got {tuple(frames.shape)}")
    return frames.reshape(-1, *frames.shape[-3:]), frames.dim() == 5


def _conv(cin: int, cout: int, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, stride, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True))


class DepthNet(nn.Module):
    """A four-level U-Net. The features are the 1/8-resolution neck (encoder 1/8 fused with the 1/16 context) and the
    decoder starts from them, so everything the depth head knows beyond local skips passes through the features."""

    def __init__(self, cfg: DepthConfig = DepthConfig()):
        super().__init__()
        self.cfg = cfg
        w1, w2, w3, w4 = cfg.widths
        self.enc = nn.ModuleList([
            _conv(3, w1, 2),  # one conv at 1/2: a second one there would cost as much as the rest of the encoder
            nn.Sequential(_conv(w1, w2, 2), _conv(w2, w2)),
            nn.Sequential(_conv(w2, w3, 2), _conv(w3, w3)),
            nn.Sequential(_conv(w3, w4, 2), _conv(w4, w4)),
        ])
        self.neck = _conv(w3 + w4, cfg.feat_dim)
        self.dec2 = _conv(cfg.feat_dim + w2, cfg.dec_dims[0])
        self.dec1 = _conv(cfg.dec_dims[0] + w1, cfg.dec_dims[1])
        self.head = nn.Conv2d(cfg.dec_dims[1], 1, 1)  # 1x1: a 3x3 with one output channel is ~10x slower on CPU
        # NHWC weights: oneDNN then runs the convs without reordering each layer (~30% faster, the same outputs)
        self.to(memory_format=torch.channels_last)

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """frames (B,V,3,H,W) float [0,1] -> features (B,V,C,H/8,W/8), rel_depth (B,V,1,H,W). Without a view axis
        the outputs have none either."""
        x, has_views = _check_frames(frames)
        x = (x - 0.45) / 0.25
        s1 = self.enc[0](x)
        s2 = self.enc[1](s1)
        s3 = self.enc[2](s2)
        s4 = self.enc[3](s3)
        up = lambda t, ref: F.interpolate(t, size=ref.shape[-2:], mode="bilinear", align_corners=False)
        feats = self.neck(torch.cat([s3, up(s4, s3)], 1))
        d = self.dec2(torch.cat([up(feats, s2), s2], 1))
        d = self.dec1(torch.cat([up(d, s1), s1], 1))
        rel = F.interpolate(self.head(d), size=x.shape[-2:], mode="bilinear", align_corners=False)
        if has_views:
            feats = feats.reshape(*frames.shape[:2], *feats.shape[1:])
            rel = rel.reshape(*frames.shape[:2], *rel.shape[1:])
        return feats, rel


# ---- the scale-and-shift-invariant loss and the metrics ----

def _flat3(x: torch.Tensor, name: str) -> torch.Tensor:
    """Any (..., H, W) or (..., 1, H, W) -> (N, H, W)."""
    if x.dim() < 2:
        raise ValueError(f"{name}: expected (..., H, W), got {tuple(x.shape)}")
    return x.reshape(-1, *x.shape[-2:])


def _scale_shift(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per image (N,H,W), the least-squares (s, t) minimising sum_valid (s*pred + t - target)^2.
    Images with < 2 valid pixels or a flat prediction get s = 0 (the fit is then the mean)."""
    m = valid.float()
    n = m.sum((-2, -1)).clamp_min(1)
    mp = (pred * m).sum((-2, -1)) / n
    mt = (target * m).sum((-2, -1)) / n
    dp = (pred - mp[:, None, None]) * m
    var = (dp * dp).sum((-2, -1))
    cov = (dp * (target - mt[:, None, None])).sum((-2, -1))
    s = cov / var.clamp_min(1e-12) * (var > 1e-12)
    return s, mt - s * mp


def align_scale_shift(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
                      nonneg: bool = True) -> torch.Tensor:
    """pred, target, valid (..., H, W) -> pred mapped per image by its least-squares scale and shift, (N,H,W).
    nonneg: a negative scale becomes 0, so an inverted prediction (larger = nearer) scores like a constant one."""
    p, t, v = _flat3(pred, "pred"), _flat3(target, "target"), _flat3(valid, "valid").bool()
    if p.shape != t.shape or p.shape != v.shape:
        raise ValueError(f"pred/target/valid: expected equal shapes, got {tuple(pred.shape)}, "
                         f"{tuple(target.shape)}, {tuple(valid.shape)}")
    s, sh = _scale_shift(p, t, v)
    if nonneg:
        s, sh = s.clamp_min(0), torch.where(s < 0, sh + s * (p * v).sum((-2, -1)) / v.sum((-2, -1)).clamp_min(1), sh)
    return s[:, None, None] * p + sh[:, None, None]


def _normalise(x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Per image (N,H,W): subtract the median and divide by the mean absolute deviation over valid pixels."""
    flat = torch.where(valid, x, torch.nan).flatten(1)
    med = flat.nanmedian(1).values.nan_to_num()
    mad = (flat - med[:, None]).abs().nanmean(1).nan_to_num().clamp_min(1e-6)
    return (x - med[:, None, None]) / mad[:, None, None]


def ssi_loss(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor,
             grad_weight: float = 0.5, scales: int = 4) -> torch.Tensor:
    """Scale-and-shift-invariant loss of MiDaS / Depth Anything, pred/target/valid (..., H, W): both maps are
    normalised per image (median, mean absolute deviation over valid pixels), then the mean L1 over valid pixels plus
    the multi-scale gradient matching of the residual. Invariant to pred -> a*pred + b for any a > 0, b, and to the
    target's scale. Why not the least-squares fit (which depth_metrics uses): it fits an inverted map
    (larger = nearer) as well as the right one, so a network trained on two views can settle on opposite signs per
    view, and constraining its scale to >= 0 leaves inverted or flat views with no gradient. Normalising keeps the sign;
    train_step adds a non-invariant anchor term for the remaining trap at an exactly inverted map."""
    p, t, v = _flat3(pred, "pred"), _flat3(target, "target"), _flat3(valid, "valid").bool()
    if p.shape != t.shape or p.shape != v.shape:
        raise ValueError(f"pred/target/valid: expected equal shapes, got {tuple(pred.shape)}, "
                         f"{tuple(target.shape)}, {tuple(valid.shape)}")
    m = v.float()
    r = (_normalise(p, v) - _normalise(t, v)) * m
    loss = (r.abs().sum((-2, -1)) / m.sum((-2, -1)).clamp_min(1)).mean()
    for k in range(scales):
        step = 2 ** k
        rk, mk = r[:, ::step, ::step], m[:, ::step, ::step]
        gx = (rk[:, :, 1:] - rk[:, :, :-1]).abs() * mk[:, :, 1:] * mk[:, :, :-1]
        gy = (rk[:, 1:] - rk[:, :-1]).abs() * mk[:, 1:] * mk[:, :-1]
        loss = loss + grad_weight * ((gx.sum() + gy.sum()) / mk.sum().clamp_min(1))
    return loss


@torch.no_grad()
def depth_metrics(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> dict:
    """pred, target (metres), valid (..., H, W) -> {'absrel': mean |a-d|/d, 'delta1': fraction max(a/d, d/a) < 1.25},
    a = pred aligned per image (scale clamped >= 0, shift), clamped to the smallest valid target so ratios stay defined.
    Means are over all valid pixels of all images."""
    t, v = _flat3(target, "target"), _flat3(valid, "valid").bool() & (_flat3(target, "target") > 0)
    a = align_scale_shift(pred.float(), t, v)
    a = torch.maximum(a, t[v].min() if v.any() else torch.tensor(1e-3))
    absrel = ((a - t).abs() / t.clamp_min(1e-6))[v].mean()
    delta1 = (torch.maximum(a / t.clamp_min(1e-6), t / a) < 1.25)[v].float().mean()
    return {"absrel": absrel.item(), "delta1": delta1.item()}


@torch.no_grad()
def baseline_metrics(target: torch.Tensor, valid: torch.Tensor,
                     train_depth: torch.Tensor, train_valid: torch.Tensor) -> dict:
    """The trivial predictions, scored like depth_metrics. target/valid (N,V,H,W) held out; train_* (M,V,H,W).

    'constant'       one depth per view (its mean over the training pixels), NOT aligned: aligning a constant
                     yields exactly the per-image mean, so without this rule the two baselines would coincide.
    'per_image_mean' every pixel set to the image's own mean valid depth (= any constant after alignment; the floor
                     any informative prediction must beat under depth_metrics).
    'mean_map'       the per-view, per-pixel mean training depth, aligned: what a fixed camera's layout alone gives.
    """
    tv = train_valid.float()
    const = (train_depth * tv).sum((0, 2, 3)) / tv.sum((0, 2, 3)).clamp_min(1)          # (V,)
    mean_map = (train_depth * tv).sum(0) / tv.sum(0).clamp_min(1)                      # (V,H,W)
    v = valid.bool() & (target > 0)
    const_pred = const[None, :, None, None].expand_as(target)
    abs_const = ((const_pred - target).abs() / target.clamp_min(1e-6))[v].mean()
    d1_const = (torch.maximum(const_pred / target.clamp_min(1e-6), target / const_pred) < 1.25)[v].float().mean()
    n = v.float().sum((-2, -1), keepdim=True).clamp_min(1)
    img_mean = ((target * v).sum((-2, -1), keepdim=True) / n).expand_as(target)
    return {"constant": {"absrel": abs_const.item(), "delta1": d1_const.item()},
            "per_image_mean": depth_metrics(img_mean, target, v),
            "mean_map": depth_metrics(mean_map.expand_as(target), target, v)}


# ---- training ----

def _augment(x: torch.Tensor, d: torch.Tensor, v: torch.Tensor, cfg: DepthConfig):
    """Colour jitter (brightness, contrast, saturation per image) and a shared horizontal flip, x (N,3,H,W)."""
    if cfg.jitter > 0:
        j = cfg.jitter
        n = x.shape[0]
        r = lambda: 1 + (torch.rand(n, 1, 1, 1) * 2 - 1) * j
        grey = x.mean(1, keepdim=True)
        x = grey + (x - grey) * r()                                        # saturation
        x = x.mean((1, 2, 3), keepdim=True) + (x - x.mean((1, 2, 3), keepdim=True)) * r()   # contrast
        x = (x * r()).clamp(0, 1)                                          # brightness
    if cfg.flip:
        f = torch.rand(x.shape[0]) < 0.5
        x, d, v = x.clone(), d.clone(), v.clone()
        x[f], d[f], v[f] = x[f].flip(-1), d[f].flip(-1), v[f].flip(-1)
    return x, d, v


def train_step(model: DepthNet, opt: torch.optim.Optimizer, frames: torch.Tensor, depth: torch.Tensor,
               valid: torch.Tensor | None = None) -> float:
    """One optimiser step on frames (B,V,3,H,W) or (B,3,H,W) float [0,1] and metric depth (B,V,H,W) / (B,H,W)
    (a singleton channel is accepted). valid defaults to finite depth > 0. Returns the loss."""
    x, _ = _check_frames(frames)
    d = _flat3(depth.float(), "depth")
    if d.shape[0] != x.shape[0] or d.shape[-2:] != x.shape[-2:]:
        raise ValueError(f"depth: expected {x.shape[0]} maps of {tuple(x.shape[-2:])} to match frames, "
                         f"got {tuple(depth.shape)}")
    v = (d > 0) & torch.isfinite(d) if valid is None else _flat3(valid, "valid").bool()
    x, d, v = _augment(x, torch.nan_to_num(d), v, model.cfg)
    model.train()
    rel = model(x)[1][:, 0]
    loss = ssi_loss(rel, d, v, model.cfg.grad_weight, model.cfg.grad_scales)
    # Any scale-invariant loss is stationary at an inverted map (the way to the target runs along the prediction
    # itself, which the normalisation removes), so from some initialisations a view stays inverted. Pulling the raw
    # output to the normalised target has the same optimum and turns such a map round within ~100 steps.
    m = v.float()
    anchor = ((rel - _normalise(d, v)).abs() * m).sum() / m.sum().clamp_min(1)
    loss = loss + model.cfg.anchor_weight * anchor
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    return loss.item()


# ---- optional backend: Depth Anything V2 ----

class DepthAnythingBackend(nn.Module):
    """Depth Anything (V2) through transformers with DepthNet's interface (needs `pip install transformers`).

    source: a local path or model id for AutoModelForDepthEstimation, or a DepthAnythingConfig (random weights, for
    tests). Frames are resized to the nearest multiple of the patch size and normalised with ImageNet statistics.
    features: the neck's finest fused map (what DA's own head reads), average-pooled to feat_hw × feat_hw, with
    config.fusion_hidden_size channels. rel_depth: relative checkpoints predict affine-invariant *inverse* depth, so
    rel_depth = −prediction (larger = farther, an affine map of disparity — align it in disparity space for exact
    comparisons); metric checkpoints already predict depth and pass through."""

    def __init__(self, source, feat_hw: int = 16):
        super().__init__()
        from transformers import AutoModelForDepthEstimation, DepthAnythingConfig, DepthAnythingForDepthEstimation
        if isinstance(source, DepthAnythingConfig):
            self.model = DepthAnythingForDepthEstimation(source)
        else:
            self.model = AutoModelForDepthEstimation.from_pretrained(source)
        self.feat_hw = feat_hw
        self.sign = 1.0 if getattr(self.model.config, "depth_estimation_type", "relative") == "metric" else -1.0
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1), persistent=False)

    def forward(self, frames: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """frames (B,V,3,H,W) or (B,3,H,W) float [0,1] -> features (B,V,C,feat_hw,feat_hw), rel_depth (B,V,1,H,W)."""
        x, has_views = _check_frames(frames)
        H, W = x.shape[-2:]
        m, ps = self.model, self.model.config.patch_size
        size = (max(ps, round(H / ps) * ps), max(ps, round(W / ps) * ps))
        x = (F.interpolate(x, size=size, mode="bilinear", align_corners=False) - self.mean) / self.std
        hidden = m.backbone.forward_with_filtered_kwargs(x).feature_maps
        hidden = m.neck(hidden, size[0] // ps, size[1] // ps)
        pred = m.head(hidden, size[0] // ps, size[1] // ps)                       # (N, h', w')
        feats = F.adaptive_avg_pool2d(hidden[-1], self.feat_hw)
        rel = self.sign * F.interpolate(pred[:, None], size=(H, W), mode="bilinear", align_corners=False)
        if has_views:
            feats = feats.reshape(*frames.shape[:2], *feats.shape[1:])
            rel = rel.reshape(*frames.shape[:2], *rel.shape[1:])
        return feats, rel


@torch.no_grad()
def bench(model: nn.Module | None = None, batch: int = 32, size: int = 128, threads: int = 2,
          repeats: int = 5) -> float:
    """Milliseconds per frame of model.eval() on a (batch, 3, size, size) input with `threads` torch threads
    (best of `repeats` after one warm-up). Restores the thread count."""
    model = (model or DepthNet()).eval()
    old = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        x = torch.rand(batch, 3, size, size)
        model(x)
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            model(x)
            best = min(best, time.perf_counter() - t0)
    finally:
        torch.set_num_threads(old)
    return best * 1000 / batch
