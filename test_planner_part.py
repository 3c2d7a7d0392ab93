"""Tests of planner.py (the Diffusion Action Planner) on synthetic tensors."""
import io
import math

import pytest
import torch

import planner


def _planner_small(**kw) -> planner.PlannerConfig:
    """A cheap shape with every modality on, for the shape and error tests."""
    base = dict(image_size=32, depth_size=8, layout_size=8, depth_channels=8, grid=4, n_points=4, track_horizon=16,
                width=32, heads=4, layers=1, mlp_ratio=2, feat_dim=16, rgb_base=8, down_dims=(16, 32),
                step_embed_dim=16, proprio_dim=5)
    return planner.PlannerConfig.cpu(**{**base, **kw})


def _planner_obs(cfg, B, rgb_hw=40, dhw=6):
    """Inputs at sizes other than the config's, to exercise the resizing."""
    To, V = cfg.n_obs_steps, cfg.views
    obs = {"rgb": torch.rand(B, To, V, 3, rgb_hw, rgb_hw), "depth": torch.randn(B, To, V, cfg.depth_channels, dhw, dhw),
           "layout": torch.rand(B, To, V, 1, 16, 16), "tracks": torch.rand(B, To, V, cfg.n_points, cfg.track_horizon, 2),
           "proprio": torch.randn(B, To, cfg.proprio_dim)}
    return obs


# ------------------------------------------------------------------------------------------------- shapes, variants
@pytest.mark.parametrize("variant", sorted(planner.VARIANTS))
def test_planner_shapes_every_variant(variant):
    torch.manual_seed(0)
    cfg = _planner_small(**planner.VARIANTS[variant])
    model = planner.DAP(cfg)
    obs = {k: v for k, v in _planner_obs(cfg, 3).items() if k in model.expected_shapes()}
    s = model.encode(obs)
    assert s.shape == (3, cfg.n_obs_steps * (cfg.width + cfg.proprio_dim))
    loss = model.compute_loss(obs, torch.randn(3, cfg.horizon, cfg.action_dim))
    assert loss.dim() == 0 and torch.isfinite(loss)
    loss.backward()
    assert all(p.grad is not None for p in model.parameters()), "every parameter of an enabled part gets a gradient"
    for method in ("ddim", "ddpm"):
        a = model.predict_action(obs, num_steps=4, method=method)
        assert a.shape == (3, cfg.horizon, cfg.action_dim) and torch.isfinite(a).all()


def test_planner_switched_off_modality_has_no_parameters():
    full = planner.DAP(_planner_small())

    def count(m, prefix):
        return sum(p.numel() for n, p in m.named_parameters() if n.startswith(prefix))
    for flag, prefixes in [("use_rgb", ["rgb_cnn"]), ("use_depth", ["depth_cnn"]), ("use_layout", ["layout_cnn"]),
                           ("use_tracks", ["track_mlp", "track_view"])]:
        off = planner.DAP(_planner_small(**{flag: False}))
        for p in prefixes:
            assert count(full, p) > 0 and count(off, p) == 0, (flag, p)
    no_img = planner.DAP(_planner_small(use_rgb=False, use_depth=False, use_layout=False))
    assert count(no_img, "token_mlp") == 0 and count(no_img, "spatial_pos") == 0
    # the token MLP only sees the enabled modalities' channels
    assert count(planner.DAP(_planner_small(**planner.VARIANTS["dp"])), "token_mlp") < count(full, "token_mlp")
    # and a switched-off modality is not even asked for
    dp = planner.DAP(_planner_small(**planner.VARIANTS["dp"]))
    assert set(dp.expected_shapes()) == {"rgb", "proprio"}


def test_planner_presets():
    paper, cpu = planner.PlannerConfig.paper(), planner.PlannerConfig.cpu(proprio_dim=17)
    assert (paper.image_size, paper.grid, paper.width, paper.layers, paper.num_train_steps) == (128, 8, 128, 7, 100)
    assert (cpu.views, cpu.n_obs_steps, cpu.horizon, cpu.n_action_steps, cpu.action_dim) == (2, 2, 16, 8, 7)
    assert cpu.proprio_dim == 17 and cpu.ema_power == 0.75 and cpu.ema_max == 0.9999
    with pytest.raises(ValueError, match="unknown PlannerConfig field"):
        planner.PlannerConfig.cpu(widht=3)
    with pytest.raises(ValueError, match="at least one"):
        planner.PlannerConfig.cpu(use_rgb=False, use_depth=False, use_layout=False, use_tracks=False)


# ------------------------------------------------------------------------------------------------------- scheduler
def test_planner_scheduler_matches_diffusers_numbers():
    sch = planner.NoiseScheduler(100)
    acp = sch.alphas_cumprod
    assert acp.shape == (100,) and acp.dtype == torch.float32
    # squaredcos_cap_v2: alpha_bar(t) = cos²((t/T + s)/(1 + s)·π/2) / alpha_bar(0), s = 0.008
    f = lambda x: math.cos((x + 0.008) / 1.008 * math.pi / 2) ** 2   # noqa: E731
    for t in (0, 10, 50, 98):
        assert acp[t].item() == pytest.approx(f((t + 1) / 100) / f(0), rel=1e-4)
    assert 0 < acp[-1] < 1e-3 and (acp[1:] < acp[:-1]).all()
    assert sch.timesteps(16) == [i * 6 for i in reversed(range(16))]   # leading spacing, steps_offset 0
    assert sch.timesteps(100) == list(reversed(range(100)))
    with pytest.raises(ValueError, match="num_steps"):
        sch.timesteps(101)


def test_planner_add_noise_closed_form_marginal():
    sch = planner.NoiseScheduler(100)
    g = torch.Generator().manual_seed(0)
    n = 40000
    x0 = torch.full((n, 3), 0.7)
    for t in (5, 40, 90):
        xt = sch.add_noise(x0, torch.randn(n, 3, generator=g), torch.full((n,), t))
        a = sch.alphas_cumprod[t]
        assert xt.mean().item() == pytest.approx((a.sqrt() * 0.7).item(), abs=0.01)
        assert xt.var().item() == pytest.approx((1 - a).item(), rel=0.03)


def _planner_oracle(x0):
    """eps_fn that returns the true noise of x_t given the known x0: eps = (x_t − sqrt(ᾱ)x0)/sqrt(1−ᾱ)."""
    acp = planner.NoiseScheduler(100).alphas_cumprod

    def eps_fn(x, t):
        assert t.dtype == torch.long and t.shape == (x.shape[0],)
        a = acp[t].view(-1, 1, 1)
        return (x - a.sqrt() * x0) / (1 - a).sqrt()
    return eps_fn


def test_planner_oracle_recovers_x0_ddpm_and_ddim():
    sch = planner.NoiseScheduler(100)
    g = torch.Generator().manual_seed(1)
    x0 = torch.rand(8, 16, 7, generator=g) * 1.8 - 0.9
    for method, steps in [("ddpm", 100), ("ddim", 16), ("ddim", 100), ("ddim", 7), ("ddpm", 10)]:
        out = sch.sample(_planner_oracle(x0), torch.randn(8, 16, 7, generator=g), steps, method, generator=g)
        assert (out - x0).abs().max() < 1e-3, (method, steps)


def test_planner_ddim_deterministic_and_ddpm_stochastic():
    sch = planner.NoiseScheduler(100)
    eps_fn = lambda x, t: 0.5 * x   # noqa: E731  (any fixed function)
    xT = torch.randn(4, 16, 7, generator=torch.Generator().manual_seed(2))
    a = sch.sample(eps_fn, xT, 16, "ddim", generator=torch.Generator().manual_seed(3))
    b = sch.sample(eps_fn, xT, 16, "ddim", generator=torch.Generator().manual_seed(4))
    assert torch.equal(a, b)
    c = sch.sample(eps_fn, xT, 16, "ddpm", generator=torch.Generator().manual_seed(3))
    d = sch.sample(eps_fn, xT, 16, "ddpm", generator=torch.Generator().manual_seed(4))
    assert not torch.allclose(c, d)
    with pytest.raises(ValueError, match="method"):
        sch.sample(eps_fn, xT, 16, "euler")


# -------------------------------------------------------------------------------------------------------- learning
def _planner_toy_data(n, g, horizon=8, action_dim=2):
    """The condition is the direction the tracked points move (right, left, down); its chunk is a fixed smooth
    curve, and for condition 2 one of two mirrored curves at random (bimodal). Actions in real units (~0.05)."""
    k = torch.linspace(0, 1, horizon)[:, None]
    d = torch.arange(action_dim)[None].float()
    curve = lambda phase, amp: amp * torch.sin(2 * math.pi * (k * 0.7 + d * 0.13 + phase))  # noqa: E731
    modes = torch.stack([curve(0.0, 0.05), curve(0.5, 0.05), curve(0.25, 0.04), -curve(0.25, 0.04)])
    cond = torch.randint(0, 3, (n,), generator=g)
    which = torch.where(cond == 2, 2 + torch.randint(0, 2, (n,), generator=g), cond)
    actions = modes[which] + 0.002 * torch.randn(n, horizon, action_dim, generator=g)
    start = torch.rand(n, 1, 1, 4, 1, 2, generator=g) * 0.5 + 0.25
    step = torch.tensor([[0.2, 0.0], [-0.2, 0.0], [0.0, 0.2]])[cond].view(n, 1, 1, 1, 1, 2)
    tracks = (start + step * torch.linspace(0, 1, 16).view(1, 1, 1, 1, 16, 1)).expand(n, 2, 1, 4, 16, 2)
    return {"tracks": tracks.contiguous()}, actions, cond, modes


def test_planner_learns_conditional_and_bimodal_chunks():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = planner.PlannerConfig.cpu(views=1, use_rgb=False, use_depth=False, use_layout=False, use_tracks=True,
                                    n_points=4, horizon=8, n_action_steps=4, action_dim=2, proprio_dim=0, width=64,
                                    heads=4, layers=1, mlp_ratio=2, down_dims=(32, 64), step_embed_dim=32,
                                    lr=3e-3, warmup=20)
    model = planner.DAP(cfg)
    obs, actions, _, _ = _planner_toy_data(2048, g)
    model.set_normalizer(actions)
    steps = 250
    opt, sched = planner.make_optimizer(model, total_steps=steps)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, 2048, (128,), generator=g)
        losses.append(planner.train_step(model, None, opt, sched, {"tracks": obs["tracks"][idx]}, actions[idx]))
    first, last = sum(losses[:10]) / 10, sum(losses[-30:]) / 30
    assert last < 0.3 * first, (first, last)

    n = 150
    test_obs, _, cond, modes = _planner_toy_data(n, torch.Generator().manual_seed(7))
    pred = model.predict_action(test_obs, num_steps=16, method="ddim", generator=torch.Generator().manual_seed(1))
    norm = model.normalize_actions
    dist = ((norm(pred)[:, None] - norm(modes)[None]) ** 2).mean(dim=(-1, -2)).sqrt()   # (n, 4) RMS, in [-1, 1] units
    is_right = torch.where(cond[:, None] == 2, torch.tensor([False, False, True, True]),
                           torch.nn.functional.one_hot(cond, 4).bool())
    right = torch.where(cond[:, None] == 2, dist[:, 2:], dist[torch.arange(n), cond][:, None].expand(n, 2))
    nearest = right.min(dim=1).values
    nearest_wrong = dist.masked_fill(is_right, float("inf")).min(dim=1).values
    # a wrong mode is ~1.25 away and the mean chunk (what a condition-blind regressor gives) ~0.7
    assert nearest.median() < 0.35, nearest
    assert (nearest < 0.5 * nearest_wrong).float().mean() > 0.6, (nearest, nearest_wrong)
    hit = right[cond == 2].argmin(dim=1)
    assert (hit == 0).float().mean() > 0.2 and (hit == 1).float().mean() > 0.2, hit


# ------------------------------------------------------------------------------------------------------- bad input
def test_planner_bad_shapes_raise_clear_errors():
    cfg = _planner_small()
    model = planner.DAP(cfg)
    obs = _planner_obs(cfg, 2)
    bad_views = dict(obs, rgb=torch.rand(2, 2, 3, 3, 32, 32))
    with pytest.raises(ValueError, match=r"obs\['rgb'\]: expected shape \(2, 2, 2, 3, H, W\).*got \(2, 2, 3, 3, 32, 32\)"):
        model.encode(bad_views)
    with pytest.raises(ValueError, match=r"obs\['rgb'\].*torch.uint8"):
        model.encode(dict(obs, rgb=(obs["rgb"] * 255).to(torch.uint8)))
    with pytest.raises(ValueError, match=r"obs\['tracks'\]: expected shape \(2, 2, 2, 4, 16, 2\)"):
        model.encode(dict(obs, tracks=torch.rand(2, 2, 2, 5, 16, 2)))
    with pytest.raises(ValueError, match=r"obs\['depth'\]: expected shape \(2, 2, 2, 8, h, w\)"):
        model.encode(dict(obs, depth=torch.rand(2, 2, 2, 3, 8, 8)))
    with pytest.raises(ValueError, match=r"obs\['proprio'\]: expected shape \(2, 2, 5\)"):
        model.encode(dict(obs, proprio=torch.rand(3, 2, 5)))   # batch disagrees with rgb's
    with pytest.raises(ValueError, match=r"obs\['layout'\] .*got nothing|obs\['layout'\]: expected.*got nothing"):
        model.encode({k: v for k, v in obs.items() if k != "layout"})
    with pytest.raises(ValueError, match=r"actions: expected shape \(B, 16, 7\)"):
        model.compute_loss(obs, torch.rand(2, 8, 7))
    with pytest.raises(ValueError, match="proprio"):
        model.set_normalizer(torch.rand(10, 7), torch.rand(10, 4))


def test_planner_state_dict_roundtrip_and_foreign_refused():
    cfg = _planner_small()
    model = planner.DAP(cfg)
    model.set_normalizer(torch.rand(50, 7) * 3, torch.rand(50, 5))
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    other = planner.DAP(cfg)
    other.load_state_dict(sd)
    assert torch.equal(other.action_scale, model.action_scale)          # the normaliser travels with the weights
    assert torch.equal(other.proprio_offset, model.proprio_offset)
    obs = _planner_obs(cfg, 2)
    g = lambda: torch.Generator().manual_seed(5)   # noqa: E731
    assert torch.allclose(model.predict_action(obs, 4, generator=g()), other.predict_action(obs, 4, generator=g()))
    with pytest.raises(ValueError, match=r"another config: width 32 \(file\) vs 64 \(model\)"):
        planner.DAP(_planner_small(width=64)).load_state_dict(sd)
    with pytest.raises(ValueError, match="use_rgb True .file. vs False .model."):
        planner.DAP(_planner_small(use_rgb=False)).load_state_dict(sd)
    with pytest.raises(ValueError, match="not a planner.DAP state_dict"):
        model.load_state_dict({k: v for k, v in sd.items() if k != "_extra_state"})
    # training-only fields may differ
    planner.DAP(_planner_small(lr=1.0, n_action_steps=4)).load_state_dict(sd)


def test_planner_normalizer_maps_to_unit_range():
    model = planner.DAP(_planner_small())
    a = torch.rand(100, 16, 7) * torch.tensor([0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 2.0]) - 0.05
    a[..., 5] = 0.3                                                                  # a constant dimension
    model.set_normalizer(a, torch.randn(100, 5))
    n = model.normalize_actions(a)
    assert n[..., :5].min() == pytest.approx(-1, abs=1e-5) and n[..., :5].max() == pytest.approx(1, abs=1e-5)
    assert torch.allclose(n[..., 5], torch.zeros(()))                                # centred, not blown up
    assert torch.allclose(model.unnormalize_actions(n), a, atol=1e-6)


def test_planner_ema_decay_schedule():
    model = planner.DAP(_planner_small())
    ema = planner.EMA(model, 0.75, 0.9999)
    decays = []
    for _ in range(4):
        decays.append(ema.decay())
        ema.update(model)
    assert decays[:2] == [0.0, 0.0] and decays[2] == pytest.approx(1 - 2 ** -0.75) and decays[3] == pytest.approx(1 - 3 ** -0.75)
    ema.updates = 10 ** 9
    assert ema.decay() == 0.9999
    with torch.no_grad():
        for p in model.parameters():
            p.add_(1.0)
    before = [p.clone() for p in ema.model.parameters()]
    ema.update(model)
    for b, e, p in zip(before, ema.model.parameters(), model.parameters()):
        assert torch.allclose(e, 0.9999 * b + 0.0001 * p, atol=1e-6)


def test_planner_lr_warmup_then_cosine():
    model = planner.DAP(_planner_small(lr=1e-3, warmup=10))
    opt, sched = planner.make_optimizer(model, total_steps=110)
    lrs = []
    for _ in range(110):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[0] == pytest.approx(1e-4) and lrs[9] == pytest.approx(1e-3)
    assert lrs[60] == pytest.approx(0.5e-3, rel=0.02) and lrs[-1] < 1e-5
    assert isinstance(opt, torch.optim.AdamW) and opt.param_groups[0]["betas"] == (0.95, 0.999)


# ---------------------------------------------------------------------------------------------------------- policy
class _PlannerSpy(planner.DAP):
    """Records the observations each plan sees; its chunk is 0, 1, 2, ... so the executed slice is visible."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.seen = []

    def predict_action(self, obs, num_steps=16, method="ddim", generator=None):
        self.seen.append({k: v.clone() for k, v in obs.items()})
        n = len(self.seen)
        return (torch.arange(self.cfg.horizon).float()[None, :, None] + 100 * n).expand(1, -1, self.cfg.action_dim)


def test_planner_policy_history_and_queue():
    cfg = _planner_small(**planner.VARIANTS["dp"], n_action_steps=8)
    spy = _PlannerSpy(cfg)
    pol = planner.Policy(spy, num_steps=4)

    def step(i):
        return {"rgb": torch.full((2, 3, 8, 8), float(i)), "proprio": torch.full((5,), float(i))}
    out = [pol.act(step(i)) for i in range(10)]
    assert all(a.shape == (7,) for a in out)
    assert len(spy.seen) == 2                                     # replanned after n_action_steps = 8 actions
    assert [a[0].item() for a in out[:8]] == [100 + 1 + j for j in range(8)]   # pred[To-1 : To-1+8]
    assert out[8][0].item() == 201
    first, second = spy.seen
    assert first["rgb"].shape == (1, 2, 2, 3, 8, 8)
    assert first["rgb"][0, 0].eq(0).all() and first["rgb"][0, 1].eq(0).all()   # first frame duplicated at reset
    assert second["rgb"][0, 0].eq(7).all() and second["rgb"][0, 1].eq(8).all()  # the last To steps
    assert second["proprio"][0, :, 0].tolist() == [7.0, 8.0]
    pol.reset()
    pol.act(step(50))
    assert len(spy.seen) == 3 and spy.seen[2]["rgb"].eq(50).all()
    with pytest.raises(ValueError, match=r"obs\['rgb'\]: expected shape \(2, 3, H, W\)"):
        pol.act({"rgb": torch.rand(1, 2, 3, 8, 8), "proprio": torch.rand(5)})


def test_planner_policy_resolves_lazy_steps_only_when_planning():
    cfg = _planner_small(**planner.VARIANTS["dp"], n_action_steps=8)
    spy = _PlannerSpy(cfg)
    pol = planner.Policy(spy, num_steps=4)
    calls = []

    def lazy(i):
        def f():
            calls.append(i)
            return {"rgb": torch.full((2, 3, 8, 8), float(i)), "proprio": torch.full((5,), float(i))}
        return f
    out = [pol.act(lazy(i)) for i in range(17)]
    assert calls == [0, 7, 8, 15, 16]            # plans at steps 0, 8, 16 read steps (0, 0), (7, 8), (15, 16)
    assert spy.seen[1]["rgb"][0, 0].eq(7).all() and spy.seen[1]["rgb"][0, 1].eq(8).all()
    assert [a[0].item() for a in out[8:16]] == [200 + 1 + j for j in range(8)]


def test_planner_policy_runs_real_model():
    torch.manual_seed(0)
    cfg = _planner_small()
    pol = planner.Policy(planner.DAP(cfg), num_steps=2, generator=torch.Generator().manual_seed(0))
    obs = {k: v[0, 0] for k, v in _planner_obs(cfg, 1).items()}
    acts = torch.stack([pol.act(obs) for _ in range(9)])
    assert acts.shape == (9, 7) and torch.isfinite(acts).all()


def test_planner_bench_keys():
    r = planner.bench(_planner_small(), batch=4, repeats=1)
    assert set(r) >= {"params", "train_samples_per_s", "chunk_ms_ddim16", "chunk_ms_ddpm100", "threads"}
    assert r["params"] > 0 and r["train_samples_per_s"] > 0 and r["chunk_ms_ddpm100"] > 0
