"""Tests of depth.py: shapes, input checks, the invariance of the loss, a short training that beats the trivial
baselines on held-out scenes, and the optional Depth Anything backend on a tiny random config."""
import os
import random

os.environ.setdefault("MUJOCO_GL", "egl")
import mujoco
import pytest
import torch

import depth
import sim


def _depth_scene_frames(n_scenes: int, views: int, seed: int, size: int = 64):
    """Random tabletop scenes (checkered table, a wall, 2-5 coloured primitives) seen from random cameras, rendered
    by MuJoCo: frames (N,3,S,S) float [0,1], depth (N,S,S) metres, valid (N,S,S) (the sky is invalid)."""
    rng = random.Random(seed)
    rgbs, deps = [], []
    for _ in range(n_scenes):
        geoms = []
        for _ in range(rng.randint(2, 5)):
            sx, sy, sz = (rng.uniform(0.02, 0.07) for _ in range(3))
            kind = rng.choice(["box", "cylinder", "sphere"])
            size_s, z = {"box": (f"{sx} {sy} {sz}", sz), "cylinder": (f"{sx} {sz}", sz), "sphere": (f"{sx}", sx)}[kind]
            rgb = " ".join(f"{rng.random():.2f}" for _ in range(3))
            geoms.append(f"<geom type='{kind}' size='{size_s}' pos='{rng.uniform(-.3, .3):.3f} "
                         f"{rng.uniform(-.3, .3):.3f} {z:.3f}' euler='0 0 {rng.uniform(0, 180):.0f}' rgba='{rgb} 1'/>")
        c1, c2 = (" ".join(f"{rng.uniform(.2, .8):.2f}" for _ in range(3)) for _ in range(2))
        xml = f"""<mujoco><visual><quality shadowsize='0' offsamples='0'/><map znear='0.01'/></visual>
        <asset><texture name='t' type='2d' builtin='checker' rgb1='{c1}' rgb2='{c2}' width='64' height='64'/>
        <material name='m' texture='t' texrepeat='{rng.randint(2, 8)} {rng.randint(2, 8)}'/></asset>
        <worldbody><light pos='{rng.uniform(-1, 1):.2f} {rng.uniform(-1, 1):.2f} 2.5' dir='0 0 -1'/>
        <geom type='plane' size='.6 .6 .1' material='m'/><geom type='box' size='.02 .6 .15' pos='.62 0 .15'/>
        {''.join(geoms)}</worldbody></mujoco>"""
        model = mujoco.MjModel.from_xml_string(xml)
        data = mujoco.MjData(model)
        mujoco.mj_forward(model, data)
        renderer = mujoco.Renderer(model, size, size)
        for _ in range(views):
            cam = mujoco.MjvCamera()
            cam.lookat[:] = [rng.uniform(-.1, .1), rng.uniform(-.1, .1), 0.02]
            close = rng.random() < 0.5
            cam.distance = rng.uniform(0.25, 0.5) if close else rng.uniform(0.8, 1.3)
            cam.elevation = -rng.uniform(60, 90) if close else -rng.uniform(25, 55)
            cam.azimuth = rng.uniform(0, 360)
            renderer.disable_depth_rendering()
            renderer.update_scene(data, cam)
            rgbs.append(torch.from_numpy(renderer.render().copy()))
            renderer.enable_depth_rendering()
            renderer.update_scene(data, cam)
            deps.append(torch.from_numpy(renderer.render().copy()))
        renderer.close()
    frames = torch.stack(rgbs).permute(0, 3, 1, 2).float() / 255
    dep = torch.stack(deps).float()
    return frames, dep, dep < 3


def test_depth_shapes_and_feature_size():
    net = depth.DepthNet(depth.DepthConfig.cpu()).eval()
    with torch.no_grad():
        feats, rel = net(torch.rand(2, 2, 3, 128, 128))
        f1, r1 = net(torch.rand(3, 3, 64, 96))
    assert feats.shape == (2, 2, 16, 16, 16) and rel.shape == (2, 2, 1, 128, 128)
    assert f1.shape == (3, 16, 8, 12) and r1.shape == (3, 1, 64, 96)
    assert feats[0, 0].numel() * 4 == 16384  # 16 KiB per view in float32, as the docstring says


def test_depth_bad_input_is_one_line_value_error():
    net = depth.DepthNet()
    for bad in (torch.rand(2, 2, 4, 128, 128), torch.rand(2, 128, 128), torch.rand(1, 3, 100, 128),
                torch.zeros(1, 2, 3, 128, 128, dtype=torch.uint8)):
        with pytest.raises(ValueError) as e:
            net(bad)
        assert "\n" not in str(e.value) and "expected" in str(e.value) and "got" in str(e.value)


def test_depth_ssi_loss_invariant_to_scale_and_shift_of_prediction():
    g = torch.Generator().manual_seed(0)
    target = torch.rand(4, 32, 32, generator=g) + 0.5
    pred = torch.rand(4, 32, 32, generator=g)
    valid = torch.rand(4, 32, 32, generator=g) > 0.2
    base = depth.ssi_loss(pred, target, valid)
    for a, b in ((3.0, -7.0), (0.01, 2.0)):
        assert torch.allclose(depth.ssi_loss(a * pred + b, target, valid), base, atol=1e-5)
        assert abs(depth.depth_metrics(a * pred + b, target, valid)["absrel"]
                   - depth.depth_metrics(pred, target, valid)["absrel"]) < 1e-5
    # an exact affine image of the target costs nothing and scores perfectly; an inverted one does not
    assert depth.ssi_loss(2 * target + 1, target, valid) < 1e-5
    m = depth.depth_metrics(0.5 * target - 3, target, valid)
    assert m["absrel"] < 1e-5 and m["delta1"] == 1.0
    assert depth.ssi_loss(-target, target, valid) > 0.1


def test_depth_baselines_defined_apart():
    target = (torch.rand(1, 2, 16, 16) + 1).expand(3, 2, 16, 16) * torch.tensor([1.0, 2.0, 3.0])[:, None, None, None]
    valid = torch.ones_like(target, dtype=torch.bool)
    b = depth.baseline_metrics(target, valid, target, valid)
    assert b["mean_map"]["absrel"] < 1e-5     # the frames are scaled copies of one map: its mean map aligns exactly
    assert b["constant"]["absrel"] >= b["per_image_mean"]["absrel"] - 1e-6


def test_depth_short_training_beats_baselines_on_held_out_scenes():
    torch.manual_seed(0)
    ftr, dtr, vtr = _depth_scene_frames(24, 4, seed=1)
    fte, dte, vte = _depth_scene_frames(6, 4, seed=2)
    cfg = depth.DepthConfig.cpu()
    net = depth.DepthNet(cfg)
    opt = torch.optim.AdamW(net.parameters(), cfg.lr, weight_decay=cfg.weight_decay)
    steps = 100
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, cfg.lr, total_steps=steps, pct_start=0.1)
    for _ in range(steps):
        i = torch.randint(0, len(ftr), (8,))
        depth.train_step(net, opt, ftr[i], dtr[i], vtr[i])
        sched.step()
    net.eval()
    with torch.no_grad():
        _, rel = net(fte)
    got = depth.depth_metrics(rel, dte, vte)
    base = depth.baseline_metrics(dte[:, None], vte[:, None], dtr[:, None], vtr[:, None])
    # measured (2 torch seeds): AbsRel 0.053 vs per-image mean 0.138 and mean map 0.085; δ1 0.94 vs 0.79
    assert got["absrel"] < 0.6 * base["per_image_mean"]["absrel"], (got, base)
    assert got["absrel"] < 0.8 * base["mean_map"]["absrel"], (got, base)
    assert got["delta1"] > base["per_image_mean"]["delta1"] + 0.1, (got, base)


def test_depth_takes_sim_episodes_as_they_are_decoded():
    env = sim.make_env("spatial", 0, robot="panda", image_size=64, seed=5, max_steps=6)
    ep = sim.record_episode(env, 5, labels=True)
    env.close()
    frames = sim.decode_rgb(ep).permute(0, 1, 4, 2, 3).float() / 255       # (T,V,3,H,W)
    dep = sim.decode_depth(ep)                                              # (T,V,H,W) metres
    net = depth.DepthNet()
    opt = torch.optim.AdamW(net.parameters(), 1e-3)
    loss = depth.train_step(net, opt, frames, dep)
    assert torch.isfinite(torch.tensor(loss))
    feats, rel = net.eval()(frames)
    assert feats.shape == (*frames.shape[:2], 16, 8, 8) and rel.shape == (*frames.shape[:2], 1, 64, 64)
    assert depth.depth_metrics(3 * dep + 1, dep, dep > 0)["absrel"] < 1e-5


def test_depth_anything_backend_tiny_config():
    transformers = pytest.importorskip("transformers")
    backbone = transformers.Dinov2Config(image_size=28, patch_size=14, hidden_size=32, num_hidden_layers=2,
                                         num_attention_heads=2, intermediate_size=64,
                                         out_features=["stage1", "stage2"], reshape_hidden_states=False)
    cfg = transformers.DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32,
                                           neck_hidden_sizes=[16, 32], reassemble_factors=[2, 1],
                                           fusion_hidden_size=16, head_hidden_size=8)
    net = depth.DepthAnythingBackend(cfg, feat_hw=8).eval()
    with torch.no_grad():
        feats, rel = net(torch.rand(2, 2, 3, 64, 64))
    assert feats.shape == (2, 2, 16, 8, 8) and rel.shape == (2, 2, 1, 64, 64)
    assert torch.isfinite(feats).all() and torch.isfinite(rel).all()
    with pytest.raises(ValueError):
        net(torch.rand(2, 64, 64))
