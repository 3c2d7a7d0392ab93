"""planner.py — the Diffusion Action Planner (DAP) of SSI-Policy (paper §III-D, the fusion-network figure).

Two halves:
1. Multi-modal fusion. Per view and observation step, one small CNN per image modality (RGB, depth features,
   layout map) maps its input to an n×n grid of `width`-d features; the modalities of a view are concatenated on
   channels and one shared MLP turns each cell into a spatial token. Every track (H'×2) becomes a trajectory token,
   the instruction one more token. A [CLS] token, positional and modality-type encodings, a pre-norm Transformer on
   F.scaled_dot_product_attention; the CLS outputs of the To observation steps, each concatenated with the
   instruction feature and the normalised proprio, form the structured scene vector s_t of size
   To·(width + width·[text_dim > 0] + d_p). With `keypoints` K > 0, a spatial softmax over each CNN's last-but-one
   map adds K (x, y) keypoints per view and modality to s_t (the image encoder robomimic gives Diffusion Policy).
2. Action diffusion. Diffusion Policy's ConditionalUnet1D (Conv1d–GroupNorm(8)–Mish, FiLM from [step embedding ‖ s_t])
   predicts the noise of a normalised (H, 7) action chunk; `NoiseScheduler` reproduces diffusers' DDPMScheduler /
   DDIMScheduler numbers with Diffusion Policy's settings (squaredcos_cap_v2, clip_sample, epsilon, fixed_small;
   DDIM eta 0, leading spacing, set_alpha_to_one, steps_offset 0).

Public API
    PlannerConfig.paper(**overrides) / PlannerConfig.cpu(**overrides); VARIANTS (switch sets for the experiments)
    SpatialSoftmax(cin, k): (N, cin, S, S) -> (N, k, 2) expected keypoint coordinates in [-1, 1]; Mish()
    DAP(cfg): set_normalizer(actions, proprio, text, state), fit_state_to_starts(start (E, state_dim), dims, task (E,)),
              encode(obs) -> s_t, compute_loss(obs, actions) -> loss,
              predict_action(obs, num_steps=16, method="ddpm", generator=None) -> (B, H, 7) in real units
    NoiseScheduler(num_train_steps=100): alphas_cumprod, add_noise(x0, noise, t), sample(eps_fn, x_T, num_steps, ...)
    ConditionalUnet1D(action_dim, cond_dim, down_dims, kernel_size, step_embed_dim): forward(x, t, cond) -> eps;
        films(t, cond) + denoise(x, films) split it for samplers (FiLM depends on t and the condition only)
    EMA(model), make_optimizer(model, total_steps) -> (AdamW, LambdaLR), train_step(model, ema, opt, sched, obs, actions)
        (under bf16 autocast with cfg.bf16 where bf16_supported(device))
    Policy(model, num_steps=16, method="ddpm", generator=None): reset(), act(obs_step) -> (7,) action, or
        (B, 7) for B envs stepped in lockstep (keep(rows) drops those that ended)
    bench(cfg, batch=64, repeats=5) -> dict(params, train_samples_per_s, chunk_ms_ddim16, chunk_ms_ddpm100, threads)
    traced(module, method, *inputs) -> module.<method> as a TorchScript trace, made once per input signature

obs is a dict of float32 tensors; only the enabled modalities are needed:
    "rgb" (B, To, V, 3, H, W) in [0, 1]   "depth" (B, To, V, C, h, w)   "layout" (B, To, V, 1, h, w) in [0, 1]
    "tracks" (B, To, V, N, H', 2) (x, y) in [0, 1]   "proprio" (B, To, d_p)
    "state" (B, To, state_dim): privileged low-dim object state (the ceiling of perfect perception, robomimic's
    "low-dim" setting), min-max normalised and fed to the U-Net beside proprio
    "text" (B, To, text_dim): one frozen vector for the instruction (ATM's policy takes BERT's pooled output; ssi.py
    passes the mean of its word tokens), repeated per step; min-max normalised like proprio
Image inputs of any resolution are resized to the config's size (a no-op when the caller caches at that size).

Example
    cfg = PlannerConfig.cpu(proprio_dim=17, depth_channels=32, text_dim=64)
    model = DAP(cfg); model.set_normalizer(all_actions, all_proprio, all_instruction_vectors)
    ema = EMA(model); opt, sched = make_optimizer(model, total_steps=5000)
    for obs, actions in batches: train_step(model, ema, opt, sched, obs, actions)
    policy = Policy(ema.model); policy.reset(); action = policy.act(obs_step)
"""
from __future__ import annotations

import collections
import copy
import dataclasses
import math
import statistics
import time
import warnings
import weakref
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F


# ----------------------------------------------------------------------------------------------------------- config
START_FITS = ("task", "suite")   # where fit_state_to_starts measures the start spread


@dataclasses.dataclass
class PlannerConfig:
    views: int = 2
    n_obs_steps: int = 2                 # To
    horizon: int = 16                    # H, actions per predicted chunk
    n_action_steps: int = 8              # executed per chunk: pred[To-1 : To-1+n_action_steps]
    action_dim: int = 7
    proprio_dim: int = 9                 # 0 = no proprio; the lead sets the simulator's size
    text_dim: int = 64                   # instruction vector; 0 = no instruction input (single-task use)
    state_dim: int = 0                   # privileged object state; 0 = none (every variant but the state ceiling)
    use_rgb: bool = True
    use_depth: bool = True
    use_layout: bool = True
    use_tracks: bool = True
    image_size: int = 128                # RGB is resized to this
    depth_channels: int = 64             # C of the depth module's features
    depth_size: int = 32                 # depth features are resized to this
    layout_size: int = 128               # the layout map is resized to this
    feat_dim: int = 128                  # channels of each modality's grid features (the paper: 128)
    rgb_base: int = 32                   # channels of the RGB CNN's first conv, doubling per stride-2 conv up to width
    n_points: int = 64                   # tracked points per view
    track_horizon: int = 16              # H'
    grid: int = 8                        # n_h = n_w
    keypoints: int = 0                   # K spatial-softmax keypoints per view and image modality; 0 = none
    width: int = 128
    layers: int = 7
    heads: int = 8
    mlp_ratio: int = 4
    down_dims: tuple = (256, 512, 1024)
    kernel_size: int = 5
    step_embed_dim: int = 128
    num_train_steps: int = 100
    lr: float = 5e-4
    betas: tuple = (0.95, 0.999)
    weight_decay: float = 1e-6
    warmup: int = 500
    ema_power: float = 0.75
    ema_max: float = 0.9999
    obs_min_span: float = 0.0            # > 0: the normaliser scales a proprio or state dimension as if it spanned
                                         # at least this over the training set (set_normalizer); 0: plain min-max
    start_span: float = 0.0              # > 0: the state's object positions are scaled by their spread over the
                                         # episodes' first states, floored at this many metres (fit_state_to_starts)
    start_fit: str = "task"              # that spread: within each task's starts, averaged over tasks ("task"),
                                         # or over all episodes' starts at once ("suite")
    bf16: bool = False                   # train under bfloat16 autocast where the device has bf16 matrix units
                                         # (bf16_supported); elsewhere, and always when sampling, float32

    @classmethod
    def paper(cls, **overrides) -> "PlannerConfig":
        """The paper's shape: 128² inputs, 8×8×128 grids, 7-layer transformer, 64 points per view, 100 DDPM steps;
        trained under bf16 autocast, ~1.5× faster a step on a CPU with bf16 units (the cpu preset's small products
        gain too little beside the casts)."""
        return cls._make(dict(bf16=True), overrides)

    @classmethod
    def cpu(cls, **overrides) -> "PlannerConfig":
        """Sized so a 10-task planner trains in ~20 min on 2 CPU cores. The fusion transformer is FLOP-bound on a
        CPU, so tokens × layers decide most of a training step's cost; each field's comment gives its reason."""
        return cls._make(dict(
            image_size=64,                   # 4× fewer pixels than 128²; 64² still shows the objects and the gripper
            rgb_base=8,                      # stem 8-16-32-64: the first convs dominate the RGB CNN's cost
            feat_dim=64,                     # 64-d cell features per modality: halves the last convs and the token MLP
            depth_size=16, layout_size=16,   # coarse depth and a blurry box map need little resolution (at 128² the
                                             # layout CNN costs as much as the RGB one)
            grid=4,                          # 16 spatial tokens per view instead of 64
            n_points=8,                      # 16 track tokens: 1 + 32 + 16 = 49 tokens per step (paper: 257)
            layers=2, heads=4, mlp_ratio=2,  # the transformer is the largest cost: 2 layers of 49 tokens halve it
            width=64,                        # faster steps: a 10-demo planner lacks training steps more than width
            down_dims=(48, 96, 192),         # three levels (16 → 8 → 4 steps), as Diffusion Policy: two levels
                                             # sample faster but succeed far less often. The width buys precision:
                                             # every planner measured places more often at 48-96-192 than at
                                             # 32-64-128 (README, the ceiling ladder)
            step_embed_dim=64,
            warmup=100,                      # short runs (a few thousand steps) cannot spend 500 on warm-up
            n_action_steps=12,               # 12 of 16 actions per chunk (Diffusion Policy: 8): each DDPM plan is a
                                             # new random draw, and fewer replans switch between draws less often
                                             # (higher success in ssi.py's simulator)
        ), overrides)

    @classmethod
    def _make(cls, preset: dict, overrides: dict) -> "PlannerConfig":
        names = {f.name for f in dataclasses.fields(cls)}
        bad = sorted(set(overrides) - names)
        if bad:
            raise ValueError(f"unknown PlannerConfig field(s) {bad}; valid: {sorted(names)}")
        return cls(**{**preset, **overrides})

    def __post_init__(self):
        self.down_dims, self.betas = tuple(self.down_dims), tuple(self.betas)
        checks = [
            (self.use_rgb or self.use_depth or self.use_layout or self.use_tracks or self.state_dim > 0,
             "at least one of use_rgb/use_depth/use_layout/use_tracks must be True, or state_dim > 0"),
            (self.width % self.heads == 0, f"width {self.width} must be divisible by heads {self.heads}"),
            (self.horizon % 2 ** (len(self.down_dims) - 1) == 0,
             f"horizon {self.horizon} must be divisible by 2**(len(down_dims)-1) = {2 ** (len(self.down_dims) - 1)}"),
            (all(d % 8 == 0 for d in self.down_dims), f"down_dims {self.down_dims} must be multiples of 8 (GroupNorm(8))"),
            (self.n_obs_steps - 1 + self.n_action_steps <= self.horizon,
             f"n_obs_steps-1+n_action_steps = {self.n_obs_steps - 1 + self.n_action_steps} exceeds horizon {self.horizon}"),
            (self.start_fit in START_FITS, f"start_fit {self.start_fit!r} must be one of {START_FITS}"),
        ]
        for size, name in [(self.image_size, "image_size"), (self.depth_size, "depth_size"),
                           (self.layout_size, "layout_size")]:
            checks.append((size >= self.grid and size % self.grid == 0 and _is_pow2(size // self.grid),
                           f"{name} {size} must be grid {self.grid} times a power of two"))
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)

    def arch(self) -> dict:
        """The fields that shape the weights (what a state_dict must agree on)."""
        train_only = {"n_action_steps", "lr", "betas", "weight_decay", "warmup", "ema_power", "ema_max", "bf16",
                      "obs_min_span", "start_span", "start_fit"}   # the normaliser's fit travels in its buffers
        return {k: v for k, v in dataclasses.asdict(self).items() if k not in train_only}


# The experiments' variants as switch sets: PlannerConfig.cpu(**VARIANTS["dp"]). The ablations drop one SSI signal
# and keep RGB (the paper's full > motion+depth ≈ motion+layout); "ssi-only" drops RGB instead.
VARIANTS = {
    "ssi": dict(use_rgb=True, use_depth=True, use_layout=True, use_tracks=True),            # the full SSI-Policy
    "dp": dict(use_rgb=True, use_depth=False, use_layout=False, use_tracks=False),          # Diffusion Policy
    "atm": dict(use_rgb=True, use_depth=False, use_layout=False, use_tracks=True),          # ATM-like
    "motion+depth": dict(use_rgb=True, use_depth=True, use_layout=False, use_tracks=True),
    "motion+layout": dict(use_rgb=True, use_depth=False, use_layout=True, use_tracks=True),
    "ssi-only": dict(use_rgb=False, use_depth=True, use_layout=True, use_tracks=True),      # SSI without RGB
}


def _is_pow2(n: int) -> bool:
    return n >= 1 and n & (n - 1) == 0


# --------------------------------------------------------------------------------------------------------- scheduler
class NoiseScheduler:
    """DDPM/DDIM with diffusers' numbers and Diffusion Policy's settings (no diffusers dependency).

    betas: squaredcos_cap_v2 (max beta 0.999), alphas_cumprod in float32 as diffusers keeps them.
    Sampling with n steps uses 'leading' spacing: t = (n-1)·k, ..., k, 0 with k = T // n, previous t = t − k, and
    alpha_cumprod of a negative t is 1 (diffusers' `one` for DDPM, `set_alpha_to_one` for DDIM).
    """

    def __init__(self, num_train_steps: int = 100):
        self.num_train_steps = num_train_steps

        def alpha_bar(s):
            return math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2
        T = num_train_steps
        betas = [min(1 - alpha_bar((i + 1) / T) / alpha_bar(i / T), 0.999) for i in range(T)]
        self.betas = torch.tensor(betas, dtype=torch.float32)
        self.alphas_cumprod = torch.cumprod(1.0 - self.betas, dim=0)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x_0): sqrt(ᾱ_t)·x0 + sqrt(1−ᾱ_t)·noise; t (B,) long, x0 (B, ...)."""
        a = self.alphas_cumprod.to(x0.device)[t].view(-1, *([1] * (x0.dim() - 1)))
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def timesteps(self, num_steps: int) -> list[int]:
        if not 1 <= num_steps <= self.num_train_steps:
            raise ValueError(f"num_steps {num_steps} must be in 1..{self.num_train_steps}")
        k = self.num_train_steps // num_steps
        return [i * k for i in reversed(range(num_steps))]

    @torch.no_grad()
    def sample(self, eps_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor], x_T: torch.Tensor,
               num_steps: int, method: str = "ddpm", generator: torch.Generator | list | None = None) -> torch.Tensor:
        """Run the reverse process from x_T; eps_fn(x_t, t (B,) long) -> predicted noise. Returns x_0. generator:
        one, or one per batch row (randn)."""
        if method not in ("ddpm", "ddim"):
            raise ValueError(f"method {method!r} must be one of 'ddpm', 'ddim'")
        k = self.num_train_steps // num_steps
        ts = self.timesteps(num_steps)
        a_t = self.alphas_cumprod[ts]
        a_prev = torch.stack([self.alphas_cumprod[t - k] if t - k >= 0 else torch.ones(()) for t in ts])
        alpha_t = a_t / a_prev
        beta_t = 1 - alpha_t
        # each step's coefficients as Python floats (their float32 values): at batch 1 an op on a 0-d tensor costs as
        # much as one on x, and a DDIM-16 chunk made 12 of them a step
        coefs = [c.tolist() for c in ((1 - a_t).sqrt(), a_t.sqrt(), a_prev.sqrt(), (1 - a_prev).sqrt(),
                                      a_prev.sqrt() * beta_t / (1 - a_t), alpha_t.sqrt() * (1 - a_prev) / (1 - a_t),
                                      ((1 - a_prev) / (1 - a_t) * beta_t).clamp(min=1e-20).sqrt())]
        x = x_T
        for t, sqrt_1m_at, sqrt_at, sqrt_ap, sqrt_1m_ap, mean_x0, mean_xt, std in zip(ts, *coefs):
            eps = eps_fn(x, torch.full((x.shape[0],), t, dtype=torch.long, device=x.device))
            x0 = ((x - sqrt_1m_at * eps) / sqrt_at).clamp(-1, 1)   # clip_sample
            if method == "ddim":   # eta 0; the model's eps is used as given (use_clipped_model_output=False)
                x = sqrt_ap * x0 + sqrt_1m_ap * eps
            else:                  # posterior mean of q(x_{t-k} | x_t, x0), fixed_small variance
                x = mean_x0 * x0 + mean_xt * x
                if t > 0:
                    x = x + std * randn(x.shape, generator, x.device)
        return x


def randn(shape: tuple, generator: torch.Generator | list | None = None, device=None) -> torch.Tensor:
    """Standard normal noise of `shape`; with a list of generators, one per batch row, row i is drawn from
    generator i alone, so a rollout's noise does not depend on which others share its batch."""
    if isinstance(generator, (list, tuple)):
        if len(generator) != shape[0]:
            raise ValueError(f"{len(generator)} generators for a batch of {shape[0]}")
        return torch.cat([torch.randn((1, *shape[1:]), generator=g, device=device) for g in generator])
    return torch.randn(shape, generator=generator, device=device)


# ------------------------------------------------------------------------------------------------------- the U-Net
class _SinusoidalEmb(nn.Module):
    def __init__(self, dim: int):
        super().__init__()
        half = dim // 2
        self.register_buffer("freqs", torch.exp(torch.arange(half) * -(math.log(10000) / (half - 1))), persistent=False)

    def forward(self, t: torch.Tensor) -> torch.Tensor:
        e = t.float()[:, None] * self.freqs[None]
        return torch.cat([e.sin(), e.cos()], dim=-1)


class _Conv1d(nn.Conv1d):
    """nn.Conv1d with the same weights and state_dict, computed as one matrix product over unfolded windows
    (im2col). A chunk is only 16 steps long, and on a CPU oneDNN's direct convolution is slow on such short inputs:
    the paper's 512- and 1024-channel levels run 2–3× faster as a product, and even the cpu preset's narrow ones
    train and sample faster (its backward pass most of all)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, C, L) -> (B, out_channels, L')."""
        (k,), (s,), (p,) = self.kernel_size, self.stride, self.padding
        cols = F.pad(x, (p, p)).unfold(2, k, s)                     # (B, C, L', k)
        B, C, L, _ = cols.shape
        y = F.linear(cols.transpose(1, 2).reshape(B * L, C * k), self.weight.reshape(self.out_channels, C * k),
                     self.bias)
        return y.view(B, L, self.out_channels).transpose(1, 2)


def _tanh_softplus(x: torch.Tensor) -> torch.Tensor:
    """tanh(log(1 + e^x)) = n / (n + 2) with n = e^x (e^x + 2); x is clamped at 20, where it is 1 in float32."""
    e = torch.exp(x.clamp(max=20))
    n = e * (e + 2)
    return n / (n + 2)


class _MishFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x):
        t = _tanh_softplus(x)
        ctx.save_for_backward(x, t)
        return x * t

    @staticmethod
    def backward(ctx, grad):
        x, t = ctx.saved_tensors
        return grad * (t + x * torch.sigmoid(x) * (1 - t * t))


class Mish(nn.Module):
    """nn.Mish, x·tanh(softplus(x)), in elementwise ops with its derivative written out: on this CPU aten::mish is
    ~4× slower forward and ~2× backward, and Mish is the largest cost of the U-Net after its matrix products."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return _MishFunction.apply(x)
        return x * _tanh_softplus(x)     # plain ops, which torch.jit.trace records


def _conv_block(cin: int, cout: int, k: int) -> nn.Sequential:
    return nn.Sequential(_Conv1d(cin, cout, k, padding=k // 2), nn.GroupNorm(8, cout), Mish())


class _CondResBlock(nn.Module):
    """Two conv blocks; FiLM (scale·x + bias) from the condition after the first (Diffusion Policy)."""

    def __init__(self, cin: int, cout: int, cond_dim: int, k: int):
        super().__init__()
        self.block1, self.block2 = _conv_block(cin, cout, k), _conv_block(cout, cout, k)
        self.film = nn.Sequential(Mish(), nn.Linear(cond_dim, 2 * cout))
        self.residual = _Conv1d(cin, cout, 1) if cin != cout else nn.Identity()

    def forward(self, x: torch.Tensor, film: torch.Tensor) -> torch.Tensor:
        """x (B, cin, L), film (B, 2·cout, 1) = this block's film(cond), computed by ConditionalUnet1D.films."""
        scale, bias = film.chunk(2, dim=1)
        return self.block2(scale * self.block1(x) + bias) + self.residual(x)


class ConditionalUnet1D(nn.Module):
    """(B, H, A) noisy chunk, t (B,), global cond (B, G) -> predicted noise (B, H, A)."""

    def __init__(self, action_dim: int, cond_dim: int, down_dims: tuple, kernel_size: int, step_embed_dim: int):
        super().__init__()
        d = step_embed_dim
        self.step_emb = nn.Sequential(_SinusoidalEmb(d), nn.Linear(d, 4 * d), Mish(), nn.Linear(4 * d, d))
        c, k = d + cond_dim, kernel_size
        dims = [action_dim, *down_dims]
        pairs = list(zip(dims[:-1], dims[1:]))
        self.down = nn.ModuleList()
        for i, (a, b) in enumerate(pairs):
            last = i == len(pairs) - 1
            self.down.append(nn.ModuleList([_CondResBlock(a, b, c, k), _CondResBlock(b, b, c, k),
                                            nn.Identity() if last else _Conv1d(b, b, 3, 2, 1)]))
        self.mid = nn.ModuleList([_CondResBlock(dims[-1], dims[-1], c, k), _CondResBlock(dims[-1], dims[-1], c, k)])
        self.up = nn.ModuleList()
        for i, (a, b) in enumerate(reversed(pairs[1:])):
            last = i == len(pairs) - 1   # as Diffusion Policy: never true, so every up level upsamples
            self.up.append(nn.ModuleList([_CondResBlock(2 * b, a, c, k), _CondResBlock(a, a, c, k),
                                          nn.Identity() if last else nn.ConvTranspose1d(a, a, 4, 2, 1)]))
        self.final = nn.Sequential(_conv_block(down_dims[0], down_dims[0], k), _Conv1d(down_dims[0], action_dim, 1))
        # the residual blocks in registration order — denoise's — listed once, not registered twice (a plain list):
        # walking modules() on every chunk would cost Python time at batch 1
        self.res_blocks = [m for m in self.modules() if isinstance(m, _CondResBlock)]

    def films(self, t: torch.Tensor, cond: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """Every residual block's FiLM input, (B, 2·C, 1) each, for steps t (B,) and condition (B, G). They depend
        on t and the condition only, so a sampler computes those of all its steps in one batch."""
        g = torch.cat([self.step_emb(t), cond], dim=-1)
        return tuple(b.film(g).unsqueeze(-1) for b in self.res_blocks)

    def denoise(self, x: torch.Tensor, films: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """(B, H, A) noisy chunk and films(t, cond) -> predicted noise (B, H, A)."""
        film = iter(films)
        x = x.transpose(1, 2)
        skips = []
        for res1, res2, down in self.down:
            x = res2(res1(x, next(film)), next(film))
            skips.append(x)
            x = down(x)
        for res in self.mid:
            x = res(x, next(film))
        for res1, res2, up in self.up:   # the finest skip is unused, as in Diffusion Policy
            x = up(res2(res1(torch.cat([x, skips.pop()], dim=1), next(film)), next(film)))
        return self.final(x).transpose(1, 2)

    def forward(self, x: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.denoise(x, self.films(t, cond))


# ------------------------------------------------------------------------------------------------------ the fusion
def _cnn(cin: int, in_size: int, grid: int, base: int, width: int) -> nn.Sequential:
    """log2(in_size/grid) stride-2 3×3 convs over the input plus two coordinate channels, channels base, 2·base, ...
    capped at width, the last one width; GELU between them, none after the last (the token MLP's LayerNorm
    normalises it)."""
    n = max(1, int(math.log2(in_size // grid)))
    chans = [cin + 2] + [min(width, base * 2 ** i) for i in range(n - 1)] + [width]
    stride = 2 if in_size > grid else 1
    layers = []
    for a, b in zip(chans[:-1], chans[1:]):
        layers += [nn.Conv2d(a, b, 3, stride, 1), nn.GELU()]
    return nn.Sequential(*layers[:-1])


class SpatialSoftmax(nn.Module):
    """(N, C, S, S) -> (N, K, 2): the expected (x, y) in [-1, 1] of K learnt feature maps, each a softmax over the
    cells (Finn et al. 2016; robomimic's and Diffusion Policy's image encoders). A grid token says which cell holds an
    object; a keypoint is a continuous coordinate the U-Net reads directly."""

    def __init__(self, cin: int, k: int):
        super().__init__()
        self.proj = nn.Conv2d(cin, k, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        N, _, S, _ = x.shape
        attn = torch.softmax(self.proj(x).flatten(2) / self.log_temperature.exp(), dim=-1)    # (N, K, S²)
        r = torch.linspace(-1, 1, S, device=x.device, dtype=x.dtype)
        xy = torch.stack([r.repeat(S), r.repeat_interleave(S)], dim=-1)                     # (S², 2) row-major
        return attn @ xy


class _Block(nn.Module):
    """Pre-norm transformer block on F.scaled_dot_product_attention."""

    def __init__(self, width: int, heads: int, mlp_ratio: int):
        super().__init__()
        self.heads = heads
        self.ln1, self.ln2 = nn.LayerNorm(width), nn.LayerNorm(width)
        self.qkv, self.proj = nn.Linear(width, 3 * width), nn.Linear(width, width)
        self.mlp = nn.Sequential(nn.Linear(width, mlp_ratio * width), nn.GELU(), nn.Linear(mlp_ratio * width, width))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, L, D = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(B, L, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        x = x + self.proj(F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, L, D))
        return x + self.mlp(self.ln2(x))


def _with_coords(x: torch.Tensor) -> torch.Tensor:
    """(N, C, S, S) -> (N, C+2, S, S) with x and y in [-1, 1] (CoordConv, Liu et al. 2018). A 4×4 grid cell spans
    32 px of a 128² frame; a convolution alone cannot say where in its cell an object lies, and a grasp needs ~1 cm."""
    N, _, S, _ = x.shape
    r = torch.linspace(-1, 1, S, device=x.device, dtype=x.dtype)
    return torch.cat([x, r.view(1, 1, 1, S).expand(N, 1, S, S), r.view(1, 1, S, 1).expand(N, 1, S, S)], dim=1)


def _resize(x: torch.Tensor, size: int) -> torch.Tensor:
    if x.shape[-2:] == (size, size):
        return x
    # antialias: a downscale must average, not alias (a thin box edge would flicker in and out)
    return F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=True)


class DAP(nn.Module):
    """The Diffusion Action Planner: fusion transformer -> s_t -> conditional 1D U-Net over action chunks."""

    def __init__(self, cfg: PlannerConfig):
        super().__init__()
        self.cfg = cfg
        w, g, V = cfg.width, cfg.grid, cfg.views
        f = cfg.feat_dim
        self.rgb_cnn = _cnn(3, cfg.image_size, g, cfg.rgb_base, f) if cfg.use_rgb else None
        self.depth_cnn = _cnn(cfg.depth_channels, cfg.depth_size, g, 32, f) if cfg.use_depth else None
        self.layout_cnn = _cnn(1, cfg.layout_size, g, 16, f) if cfg.use_layout else None
        n_img = cfg.use_rgb + cfg.use_depth + cfg.use_layout
        if n_img:
            # one MLP shared by all views: a cell's features of all modalities, concatenated, -> one token
            self.token_mlp = nn.Sequential(nn.LayerNorm(n_img * f), nn.Linear(n_img * f, w), nn.GELU(), nn.Linear(w, w))
            self.spatial_pos = nn.Parameter(torch.randn(V * g * g, w) * 0.02)   # per (view, cell)
        if cfg.keypoints:
            # read off each CNN's last-but-one map (2·grid per side), straight into s_t beside proprio: robomimic
            # conditions Diffusion Policy on such keypoints, as the state rung on object positions
            self.keypoint_heads = nn.ModuleList([SpatialSoftmax(cnn[-1].in_channels, cfg.keypoints) for cnn in
                                                 (self.rgb_cnn, self.depth_cnn, self.layout_cnn) if cnn is not None])
        if cfg.use_tracks:
            self.track_mlp = nn.Sequential(nn.Linear(2 * cfg.track_horizon, w), nn.GELU(), nn.Linear(w, w))
            self.track_view = nn.Parameter(torch.randn(V, w) * 0.02)            # the start point carries position
        if cfg.text_dim:
            # A multi-task planner must know its task (the goal suite has one scene for ten goals). The ten spatial
            # instructions share 13 of 14 words: their mean word vectors have cosine 0.97-0.99, too close to tell
            # apart raw. Min-max normalised over the training instructions (set_normalizer), each dimension spans
            # [-1, 1] and the words that differ are the signal.
            self.text_mlp = nn.Sequential(nn.Linear(cfg.text_dim, w), nn.GELU(), nn.Linear(w, w))
            self.ln_text = nn.LayerNorm(w)   # unit scale, as ln_f gives the CLS
        if cfg.state_dim:
            # robomimic's low-dim encoder: an MLP over the normalised state and proprio. The U-Net's FiLM is linear
            # in its condition, and a grasp needs the tool-to-object offset, a difference the raw state only holds
            # across two of its entries
            self.state_mlp = nn.Sequential(nn.Linear(cfg.state_dim + cfg.proprio_dim, 4 * w), nn.GELU(),
                                           nn.Linear(4 * w, w))
        self.cls = nn.Parameter(torch.randn(w) * 0.02)
        self.type_emb = nn.Parameter(torch.randn(4, w) * 0.02)                  # cls, spatial, track, instruction
        self.blocks = nn.ModuleList([_Block(w, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.layers)])
        self.ln_f = nn.LayerNorm(w)
        self.unet = ConditionalUnet1D(cfg.action_dim, self.s_dim, cfg.down_dims, cfg.kernel_size, cfg.step_embed_dim)
        self.scheduler = NoiseScheduler(cfg.num_train_steps)
        # min-max normaliser x_n = x·scale + offset (identity until set_normalizer); saved in the state_dict
        self.register_buffer("action_scale", torch.ones(cfg.action_dim))
        self.register_buffer("action_offset", torch.zeros(cfg.action_dim))
        self.register_buffer("proprio_scale", torch.ones(cfg.proprio_dim))
        self.register_buffer("proprio_offset", torch.zeros(cfg.proprio_dim))
        self.register_buffer("text_scale", torch.ones(cfg.text_dim))
        self.register_buffer("text_offset", torch.zeros(cfg.text_dim))
        self.register_buffer("state_scale", torch.ones(cfg.state_dim))
        self.register_buffer("state_offset", torch.zeros(cfg.state_dim))

    @property
    def s_dim(self) -> int:
        c = self.cfg
        n_img = c.use_rgb + c.use_depth + c.use_layout
        return c.n_obs_steps * (c.width + (c.width if c.text_dim else 0) + c.proprio_dim
                                + (c.state_dim + c.width if c.state_dim else 0) + 2 * c.keypoints * c.views * n_img)

    # ---- normaliser
    @torch.no_grad()
    def set_normalizer(self, actions: torch.Tensor, proprio: torch.Tensor | None = None,
                       text: torch.Tensor | None = None, state: torch.Tensor | None = None) -> None:
        """Fit min-max -> [-1, 1] on all training actions (..., action_dim), proprio (..., proprio_dim),
        instruction vectors (..., text_dim) and privileged states (..., state_dim).

        With cfg.obs_min_span > 0, a proprio or state dimension that spans less is scaled as if it spanned that
        much. Min-max alone blows a nearly constant dimension up: a standing can's cos(yaw) spans 2e-4 over the goal
        suite's demonstrations, and scaled ×10⁴ it reads 2·10⁴ once the can tips in a rollout, where training saw
        [-1, 1]. The floor bounds the gain (×10 at 0.2; metres and rotation entries alike), and a dimension keeps
        its sign and order. Diffusion Policy's normaliser has only the 1e-4 guard below, and so do the image
        planners here: the floor helps the state planner, not dp (README, the ceiling ladder)."""
        pairs = [("action", actions, self.cfg.action_dim)]
        c = self.cfg
        for name, x, d in [("proprio", proprio, c.proprio_dim), ("text", text, c.text_dim),
                           ("state", state, c.state_dim)]:
            if d:
                if x is None:
                    raise ValueError(f"set_normalizer: {name} (N, {d}) is required")
                pairs.append((name, x, d))
        for name, x, d in pairs:
            if x.shape[-1] != d or not x.is_floating_point() or x.numel() == 0:
                raise ValueError(f"set_normalizer: {name} expected (N, {d}) float, got {tuple(x.shape)} {x.dtype}")
            x = x.reshape(-1, d).float()
            lo, hi = x.min(0).values, x.max(0).values
            span = hi - lo
            if name in ("proprio", "state") and c.obs_min_span:
                mid, span = (lo + hi) / 2, span.clamp(min=c.obs_min_span)
                lo = mid - span / 2
            const = span < 1e-4            # a constant dimension is only centred, not blown up
            scale = torch.where(const, torch.ones_like(span), 2 / span.clamp(min=1e-4))
            offset = torch.where(const, -lo, -1 - lo * scale)
            getattr(self, f"{name}_scale").copy_(scale)
            getattr(self, f"{name}_offset").copy_(offset)

    @torch.no_grad()
    def fit_state_to_starts(self, start: torch.Tensor, dims: list[int], task: torch.Tensor | None = None) -> None:
        """Refit the state dimensions `dims` (object positions) on the episodes' first states start (E, state_dim):
        min-max over their spread there, floored at cfg.start_span, instead of over every training step. With
        cfg.start_fit "task" the spread is that within one task's starts (task (E,): each episode's task index),
        averaged over the tasks, and the range is centred on the middle of all starts; with "suite", the spread
        over all of them (task unread).

        From 10 demonstrations a planner reproduces its demonstrations rather than interpolating between them: on
        held-out scenes its grasp ignores where the object stands. Fitted on every step, a position spans the ~30 cm
        its object travels, so the ±1.2 cm that tells one start configuration from another is a tenth of the
        input's range or less; fitted on the starts it spans [-1, 1] (README, the ceiling ladder). Over a suite's
        starts an object slot can stand 25–70 cm apart from one task to the next (tasks that lay their scenes out
        differently), so it is the spread within a task that tells one start from another. A carried
        object, or one standing where another task puts it, then reads outside [-1, 1], as it did in training."""
        if not self.cfg.start_span:
            raise ValueError("fit_state_to_starts: cfg.start_span is 0 (the positions keep set_normalizer's fit)")
        if start.dim() != 2 or start.shape[-1] != self.cfg.state_dim or not start.is_floating_point():
            raise ValueError(f"fit_state_to_starts: start expected (E, {self.cfg.state_dim}) float, "
                             f"got {tuple(start.shape)} {start.dtype}")
        if self.cfg.start_fit == "task" and (task is None or task.shape != start.shape[:1]):
            raise ValueError(f"fit_state_to_starts: start_fit 'task' needs task ({len(start)},), each episode's task, "
                             f"got {None if task is None else tuple(task.shape)}")
        x = start[:, dims].float()
        lo, hi = x.min(0).values, x.max(0).values
        if self.cfg.start_fit == "task":
            groups = [x[task == t] for t in task.unique()]
            spread = torch.stack([g.max(0).values - g.min(0).values for g in groups]).mean(0)
        else:
            spread = hi - lo
        span = spread.clamp(min=self.cfg.start_span)
        self.state_scale[dims] = 2 / span
        self.state_offset[dims] = -(lo + hi) / span

    def normalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return a * self.action_scale + self.action_offset

    def unnormalize_actions(self, a: torch.Tensor) -> torch.Tensor:
        return (a - self.action_offset) / self.action_scale

    # ---- input checks
    def expected_shapes(self) -> dict:
        """Per enabled modality, the dims after (B, To); a string is a free size."""
        c = self.cfg
        out = {}
        if c.use_rgb:
            out["rgb"] = (c.views, 3, "H", "W")
        if c.use_depth:
            out["depth"] = (c.views, c.depth_channels, "h", "w")
        if c.use_layout:
            out["layout"] = (c.views, 1, "h", "w")
        if c.use_tracks:
            out["tracks"] = (c.views, c.n_points, c.track_horizon, 2)
        if c.text_dim:
            out["text"] = (c.text_dim,)
        if c.proprio_dim:
            out["proprio"] = (c.proprio_dim,)
        if c.state_dim:
            out["state"] = (c.state_dim,)
        return out

    def check_obs(self, obs: dict, batched: bool = True, steps: bool = True) -> None:
        """ValueError naming expected vs received shape; batched=False checks one env step (no B, To dims),
        steps=False one step of B envs (a B dim, no To)."""
        if not isinstance(obs, dict):
            raise ValueError(f"obs must be a dict with keys {sorted(self.expected_shapes())}, got {type(obs).__name__}")
        B = "B"
        for key, dims in self.expected_shapes().items():
            x = obs.get(key)
            if batched and B == "B" and isinstance(x, torch.Tensor) and x.dim() > 0:
                B = x.shape[0]   # the first modality fixes the batch size the others must share
            want = (((B, self.cfg.n_obs_steps) if steps else (B,)) if batched else ()) + dims
            ok = (isinstance(x, torch.Tensor) and x.is_floating_point() and x.dim() == len(want)
                  and all(isinstance(w, str) or w == s for w, s in zip(want, x.shape)))
            if not ok:
                got = f"{tuple(x.shape)} {x.dtype}" if isinstance(x, torch.Tensor) else \
                    ("nothing" if x is None else type(x).__name__)
                raise ValueError(f"obs[{key!r}]: expected shape ({', '.join(map(str, want))}) float, got {got}")

    # ---- fusion
    def encode(self, obs: dict) -> torch.Tensor:
        """obs (see module docstring) -> s_t (B, s_dim)."""
        self.check_obs(obs)
        c = self.cfg
        To, w = c.n_obs_steps, c.width
        B = obs[next(iter(self.expected_shapes()))].shape[0]
        feats, keypoints = [], []
        for key, cnn, size in [("rgb", self.rgb_cnn, c.image_size), ("depth", self.depth_cnn, c.depth_size),
                               ("layout", self.layout_cnn, c.layout_size)]:
            if cnn is not None:
                x = _resize(obs[key].flatten(0, 2).float(), size)
                x = cnn[:-1](_with_coords(x * 2 - 1 if key == "rgb" else x))      # RGB to [-1, 1] (Diffusion Policy)
                if c.keypoints:
                    keypoints.append(self.keypoint_heads[len(feats)](x).reshape(B, To, -1))
                feats.append(cnn[-1](x))
        tokens = []
        if feats:
            f = torch.cat(feats, dim=1).flatten(2).transpose(1, 2)               # (B·To·V, g², n·w)
            f = self.token_mlp(f).reshape(B * To, -1, w)                          # (B·To, V·g², w)
            tokens.append(f + self.spatial_pos + self.type_emb[1])
        if c.use_tracks:
            tr = self.track_mlp(obs["tracks"].float().flatten(-2) * 2 - 1)       # (B, To, V, N, w)
            tokens.append((tr + self.track_view[:, None] + self.type_emb[2]).reshape(B * To, -1, w))
        if c.text_dim:
            instr = self.ln_text(self.text_mlp(obs["text"].float().flatten(0, 1) * self.text_scale + self.text_offset))
            tokens.append((instr + self.type_emb[3])[:, None])                    # (B·To, 1, w)
        x = torch.cat([(self.cls + self.type_emb[0]).expand(B * To, 1, w), *tokens], dim=1)
        for blk in self.blocks:
            x = blk(x)
        s = self.ln_f(x[:, 0]).reshape(B, To, w)
        if c.text_dim:
            # also straight into the condition, as proprio: at an episode's first step the CLS output hardly varies
            # across tasks, so the U-Net's FiLM must see the task directly
            s = torch.cat([s, instr.reshape(B, To, w)], dim=-1)
        proprio = obs["proprio"].float() * self.proprio_scale + self.proprio_offset if c.proprio_dim else None
        if c.proprio_dim:
            s = torch.cat([s, proprio], dim=-1)
        if c.state_dim:
            state = obs["state"].float() * self.state_scale + self.state_offset
            both = torch.cat([state, proprio], dim=-1) if c.proprio_dim else state
            s = torch.cat([s, state, self.state_mlp(both)], dim=-1)
        return torch.cat([s, *keypoints], dim=-1).reshape(B, -1)

    # ---- diffusion
    def forward(self, obs: dict, actions: torch.Tensor) -> torch.Tensor:
        """The training loss (as LeRobot's policies): what DistributedDataParallel wraps."""
        return self.compute_loss(obs, actions)

    def compute_loss(self, obs: dict, actions: torch.Tensor) -> torch.Tensor:
        """Epsilon-prediction MSE on a normalised chunk; actions (B, H, action_dim) in real units."""
        c = self.cfg
        want = (c.horizon, c.action_dim)
        if actions.dim() != 3 or tuple(actions.shape[1:]) != want or not actions.is_floating_point():
            raise ValueError(f"actions: expected shape (B, {c.horizon}, {c.action_dim}) float, "
                             f"got {tuple(actions.shape)} {actions.dtype}")
        s = self.encode(obs)
        if actions.shape[0] != s.shape[0]:
            raise ValueError(f"actions: expected shape ({s.shape[0]}, {c.horizon}, {c.action_dim}), got {tuple(actions.shape)}")
        x0 = self.normalize_actions(actions.float())
        noise = torch.randn_like(x0)
        t = torch.randint(0, c.num_train_steps, (x0.shape[0],), device=x0.device)
        return F.mse_loss(self.unet(self.scheduler.add_noise(x0, noise, t), t, s), noise)

    @torch.no_grad()
    def predict_action(self, obs: dict, num_steps: int = 16, method: str = "ddpm",
                       generator: torch.Generator | list | None = None) -> torch.Tensor:
        """Sample a chunk (B, H, action_dim) in real units. generator: one, or one per batch row, so that each
        row's chunk is what it would be alone (randn)."""
        self.check_obs(obs)
        one = next(iter(obs.values())).shape[0] == 1   # one env: traced (see traced)
        s = (traced(self, "encode", obs) if one else self.encode)(obs)
        c = self.cfg
        x_T = randn((s.shape[0], c.horizon, c.action_dim), generator, s.device)
        # the FiLM inputs of all sampling steps in one batch, then per step only the convolutions run (~10-15%
        # less time per chunk at batch 1)
        steps = self.scheduler.timesteps(num_steps)
        B = s.shape[0]
        films = self.unet.films(torch.tensor(steps, device=s.device).repeat_interleave(B), s.repeat(len(steps), 1))
        film_of = {t: tuple(f[i * B:(i + 1) * B] for f in films) for i, t in enumerate(steps)}
        denoise = traced(self.unet, "denoise", x_T, film_of[steps[0]]) if one else self.unet.denoise
        x0 = self.scheduler.sample(lambda x, t: denoise(x, film_of[int(t[0])]), x_T, num_steps, method, generator)
        return self.unnormalize_actions(x0)

    # ---- saving: the config travels in the state_dict, so a foreign file is refused by name, not by a size error
    def get_extra_state(self) -> dict:
        return {"planner_config": self.cfg.arch()}

    def set_extra_state(self, state) -> None:
        pass   # checked in load_state_dict, before any tensor is touched

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        theirs = (state_dict.get("_extra_state") or {}).get("planner_config") if isinstance(state_dict, dict) else None
        if theirs is None:
            raise ValueError("not a planner.DAP state_dict (no '_extra_state' planner_config entry)")
        mine = self.cfg.arch()
        diff = [f"{k} {theirs.get(k)!r} (file) vs {v!r} (model)" for k, v in mine.items() if _norm(theirs.get(k)) != _norm(v)]
        if diff:
            raise ValueError("planner state_dict is from another config: " + "; ".join(diff))
        return super().load_state_dict(state_dict, strict=strict, assign=assign)


_TRACES = weakref.WeakKeyDictionary()   # module -> {(method, input signature): its TorchScript trace}


def traced(module: nn.Module, method: str, *inputs):
    """module.<method> traced once per input signature, for inference at batch 1, where Python's per-module
    overhead dominates (tracing about halves a denoise call; ssi.py traces the perception modules with it
    too). The trace shares the module's parameters and buffers, so later in-place updates
    (training, EMA, load_state_dict, set_normalizer) reach it. It runs no Python: check the inputs first.
    Callers trace one env's inputs only: making a trace costs about a second, and a batch of rollouts that shrinks
    as they end would make one per size, where Python's overhead matters less anyway."""
    key = (method, _signature(inputs))
    traces = _TRACES.setdefault(module, {})
    if key not in traces:
        with warnings.catch_warnings():   # deprecated in favour of torch.compile, which compiles C++ at first use
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            warnings.simplefilter("ignore", DeprecationWarning)
            traces[key] = getattr(torch.jit.trace_module(module, {method: inputs}, check_trace=False), method)
    return traces[key]


def _signature(x):
    if isinstance(x, torch.Tensor):
        return tuple(x.shape), x.dtype, str(x.device)
    if isinstance(x, dict):
        return tuple((k, _signature(v)) for k, v in x.items())
    return tuple(_signature(v) for v in x)


def _norm(v):
    return list(v) if isinstance(v, (list, tuple)) else v


# ------------------------------------------------------------------------------------------------------- training
class EMA:
    """Exponential moving average of the weights (Diffusion Policy's EMAModel): decay = 1 − (1 + step)^−power,
    capped at max_decay, 0 for the first two updates. `ema.model` is the evaluation model."""

    def __init__(self, model: nn.Module, power: float = 0.75, max_decay: float = 0.9999):
        self.model = copy.deepcopy(model).eval().requires_grad_(False)
        self.power, self.max_decay, self.updates = power, max_decay, 0

    def decay(self) -> float:
        step = self.updates - 1
        return 0.0 if step <= 0 else min(self.max_decay, 1 - (1 + step) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module) -> None:
        d = self.decay()
        # one multi-tensor op each, not one op per tensor: the planner has ~180 of them
        torch._foreach_lerp_(list(self.model.parameters()), [p.detach() for p in model.parameters()], 1 - d)
        torch._foreach_copy_(list(self.model.buffers()), list(model.buffers()))
        self.updates += 1


def make_optimizer(model: DAP, total_steps: int) -> tuple[torch.optim.Optimizer, torch.optim.lr_scheduler.LambdaLR]:
    """AdamW (the config's lr, betas, weight decay) with linear warm-up then cosine decay to 0 over total_steps.
    The fused kernel: one pass over all parameters instead of a chain of multi-tensor ops, ~5× cheaper a step."""
    c = model.cfg
    opt = torch.optim.AdamW(model.parameters(), lr=c.lr, betas=c.betas, weight_decay=c.weight_decay, fused=True)
    warm = min(c.warmup, max(total_steps // 10, 1))   # a short run still gets most of its steps at a useful lr

    def factor(step: int) -> float:
        if step < warm:
            return (step + 1) / warm
        return 0.5 * (1 + math.cos(math.pi * min(1.0, (step - warm) / max(1, total_steps - warm))))
    return opt, torch.optim.lr_scheduler.LambdaLR(opt, factor)


def bf16_supported(device: torch.device | str = "cpu") -> bool:
    """Whether bfloat16 matrix products run natively: a CUDA GPU that supports bf16, or a CPU with AVX512-BF16 or
    AMX (where oneDNN's bf16 products are ~4× its float32 ones; elsewhere bf16 is emulated, slower than float32)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.is_bf16_supported()
    return device.type == "cpu" and torch.backends.mkldnn.is_available() and \
        torch.ops.mkldnn._is_mkldnn_bf16_supported()


def train_step(model: nn.Module, ema: EMA | None, opt: torch.optim.Optimizer, sched, obs: dict,
               actions: torch.Tensor) -> float:
    """One optimisation step; returns the loss. `model` is a DAP or a DistributedDataParallel around one: the loss
    goes through its __call__ (DAP.forward) so that DDP's gradient hooks fire. With cfg.bf16 on a device that
    supports it, the forward pass runs under bfloat16 autocast (weights, gradients and AdamW stay float32)."""
    model.train()
    dap = getattr(model, "module", model)
    device = next(dap.parameters()).device
    with torch.autocast(device.type, torch.bfloat16, enabled=dap.cfg.bf16 and bf16_supported(device)):
        loss = model(obs, actions)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()
    if sched is not None:
        sched.step()
    if ema is not None:
        ema.update(getattr(model, "module", model))
    return loss.item()


# --------------------------------------------------------------------------------------------------------- policy
class Policy:
    """Rollout wrapper (LeRobot's scheme): keeps the last To observations (the first one duplicated at reset) and
    a queue of actions; when the queue is empty it samples a chunk and queues pred[To−1 : To−1+n_action_steps].
    n_action_steps overrides the config's (it shapes no weights): fewer executed actions replan more often.
    Stochastic DDPM over 16 steps by default: in ssi.py's simulator it succeeds clearly more often than
    deterministic DDIM-16 (the paper's robot setting) with the same weights, at the same cost.

    Observation steps come one env at a time (no batch dim; act returns (7,)) or for B envs stepped in lockstep
    (a leading B; act returns (B, 7)): then one planner call serves all B, `generator` may be a list of one
    generator per env (each env's chunk is what it would be alone), and keep(rows) drops the envs that ended."""

    def __init__(self, model: DAP, num_steps: int = 16, method: str = "ddpm",
                 generator: torch.Generator | list | None = None, n_action_steps: int | None = None):
        self.model, self.num_steps, self.method, self.generator = model.eval(), num_steps, method, generator
        c = model.cfg
        self.n_action_steps = c.n_action_steps if n_action_steps is None else n_action_steps
        if not 1 <= self.n_action_steps <= c.horizon - c.n_obs_steps + 1:
            raise ValueError(f"n_action_steps {self.n_action_steps}: expected 1..{c.horizon - c.n_obs_steps + 1} "
                             f"(horizon {c.horizon}, {c.n_obs_steps} observation steps)")
        self.reset()

    def reset(self) -> None:
        self.history = collections.deque(maxlen=self.model.cfg.n_obs_steps)
        self.queue = collections.deque()   # (B, action_dim) per step
        self.batched = None

    def act(self, obs_step) -> torch.Tensor:
        """obs_step: one env step's modalities, e.g. "rgb" (V, 3, H, W) or batched (B, V, 3, H, W) — or a function
        returning them, called only if a plan reads that step: costly perception then runs for the To frames of
        each plan, not for every control step, and each as its step arrives, so a plan waits for the perception
        of its newest frame only. Returns (action_dim,), or (B, action_dim) for batched steps."""
        if not callable(obs_step):
            obs_step = self._checked(obs_step)
        if not self.history:
            self.history.extend([obs_step] * self.model.cfg.n_obs_steps)
        else:
            self.history.append(obs_step)
        if not self.queue:
            steps = [self._resolve(i) for i in range(len(self.history))]
            obs = {k: torch.stack([h[k] for h in steps], 1) for k in steps[0]}
            pred = self.model.predict_action(obs, self.num_steps, self.method, self.generator)
            To, n = self.model.cfg.n_obs_steps, self.n_action_steps
            self.queue.extend(pred[:, To - 1: To - 1 + n].unbind(1))
        action = self.queue.popleft()
        if len(self.queue) <= self.model.cfg.n_obs_steps - 2:   # the next plan reads this step
            self._resolve(len(self.history) - 1)
        return action if self.batched else action[0]

    def keep(self, rows: torch.Tensor) -> None:
        """Keep only the batch rows where `rows` (B,) bool is True: the envs still running."""
        rows = torch.as_tensor(rows, dtype=torch.bool)
        idx = rows.nonzero()[:, 0]
        self.queue = collections.deque(a[idx.to(a.device)] for a in self.queue)
        self.history = collections.deque(
            [(lambda f=h: {k: v[idx.to(v.device)] for k, v in f().items()}) if callable(h)
             else {k: v[idx.to(v.device)] for k, v in h.items()} for h in self.history], maxlen=self.history.maxlen)
        if isinstance(self.generator, (list, tuple)):
            self.generator = [g for g, r in zip(self.generator, rows.tolist()) if r]

    def _checked(self, h: dict) -> dict:
        """One step's modalities, checked, with a leading batch dim (added for one env's step)."""
        shapes = self.model.expected_shapes()
        first = h.get(next(iter(shapes))) if isinstance(h, dict) else None
        batched = isinstance(first, torch.Tensor) and first.dim() == len(next(iter(shapes.values()))) + 1
        if self.batched is None:
            self.batched = batched
        self.model.check_obs(h, batched=batched, steps=False)
        return {k: h[k] if batched else h[k][None] for k in shapes}

    def _resolve(self, i: int) -> dict:
        h = self.history[i]
        if callable(h):
            h = self._checked(h())
            self.history = collections.deque([h if x is self.history[i] else x for x in self.history],
                                             maxlen=self.history.maxlen)   # a duplicated first frame resolves once
        return h


# ---------------------------------------------------------------------------------------------------------- bench
def synthetic_obs(cfg: PlannerConfig, batch: int, generator: torch.Generator | None = None) -> dict:
    """Random inputs of the config's shapes (each image modality at the size the planner uses)."""
    B, To, V = batch, cfg.n_obs_steps, cfg.views
    r = lambda *s: torch.rand(s, generator=generator)   # noqa: E731
    obs = {}
    if cfg.use_rgb:
        obs["rgb"] = r(B, To, V, 3, cfg.image_size, cfg.image_size)
    if cfg.use_depth:
        obs["depth"] = r(B, To, V, cfg.depth_channels, cfg.depth_size, cfg.depth_size)
    if cfg.use_layout:
        obs["layout"] = r(B, To, V, 1, cfg.layout_size, cfg.layout_size)
    if cfg.use_tracks:
        obs["tracks"] = r(B, To, V, cfg.n_points, cfg.track_horizon, 2)
    if cfg.text_dim:
        obs["text"] = r(B, To, cfg.text_dim)
    if cfg.proprio_dim:
        obs["proprio"] = r(B, To, cfg.proprio_dim)
    if cfg.state_dim:
        obs["state"] = r(B, To, cfg.state_dim)
    return obs


def bench(cfg: PlannerConfig, batch: int = 64, repeats: int = 5) -> dict:
    """Parameters, training samples/s at `batch` (forward + backward + AdamW + EMA) and the latency of one chunk
    (batch 1: fusion + DDIM-16, and fusion + DDPM-100), medians over `repeats`, at the current torch thread count."""
    g = torch.Generator().manual_seed(0)
    model = DAP(cfg)
    ema = EMA(model, cfg.ema_power, cfg.ema_max)
    opt, sched = make_optimizer(model, total_steps=1000)
    obs, actions = synthetic_obs(cfg, batch, g), torch.rand(batch, cfg.horizon, cfg.action_dim, generator=g) * 2 - 1
    times = []
    for i in range(repeats + 1):   # the first step pays one-off allocation costs
        t0 = time.perf_counter()
        train_step(model, ema, opt, sched, obs, actions)
        times.append(time.perf_counter() - t0)
    one = synthetic_obs(cfg, 1, g)
    chunk = {}
    for key, steps, method in [("chunk_ms_ddim16", 16, "ddim"), ("chunk_ms_ddpm100", 100, "ddpm")]:
        ms = []
        for i in range(repeats + 1):
            t0 = time.perf_counter()
            model.predict_action(one, steps, method, g)
            ms.append((time.perf_counter() - t0) * 1000)
        chunk[key] = statistics.median(ms[1:])
    return dict(params=sum(p.numel() for p in model.parameters()),
                train_samples_per_s=batch / statistics.median(times[1:]), **chunk, threads=torch.get_num_threads())
