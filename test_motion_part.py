"""Tests of motion.py (ICMP): shapes, sampling, augmentation, LK ground truth, training from action-free data."""
import hashlib
import os
import tempfile

import cv2
import pytest
import torch

import motion

_MOTION_COLOURS = {"red": (0.95, 0.1, 0.1), "green": (0.1, 0.85, 0.1), "blue": (0.1, 0.2, 0.95)}
_MOTION_DIRS = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "up": (0.0, -1.0), "down": (0.0, 1.0)}


def _motion_text(texts, dim=64):
    """Stand-in for ssi.text_features: hashed word vectors (deterministic, parameter-free)."""
    toks = [t.lower().split() for t in texts]
    L = max(len(t) for t in toks)
    out, mask = torch.zeros(len(texts), L, dim), torch.zeros(len(texts), L, dtype=torch.bool)
    for b, words in enumerate(toks):
        for i, w in enumerate(words):
            g = torch.Generator().manual_seed(int.from_bytes(hashlib.sha256(w.encode()).digest()[:8], "little") >> 1)
            out[b, i], mask[b, i] = torch.randn(dim, generator=g) / dim ** 0.5, True
    return out, mask


def _motion_toy_batch(B, gen, size=64, speed=1.0, wrong=False):
    """Three coloured squares; the instruction names one and a direction; only that square moves (speed px/step).

    Tracks: a 6x6 grid plus 28 points on the moving square (as ATM keeps moving tracks plus a grid). With
    wrong=True the text names another direction than the one the square takes."""
    H = 16
    frames = 0.5 + 0.05 * torch.randn(B, 3, size, size, generator=gen)
    layout = torch.zeros(B, 1, size, size)
    grid = (torch.stack(torch.meshgrid(torch.arange(6), torch.arange(6), indexing="xy"), -1).reshape(-1, 2) + 0.5) / 6
    tracks, texts = [], []
    names, dirs = list(_MOTION_COLOURS), list(_MOTION_DIRS)
    for b in range(B):
        corners = []
        while len(corners) < 3:                       # non-overlapping 10-px squares
            c = torch.randint(2, size - 12, (2,), generator=gen)
            if all((c - o).abs().max() > 12 for o in corners):
                corners.append(c)
        for (x, y), name in zip(corners, names):
            frames[b, :, y:y + 10, x:x + 10] = torch.tensor(_MOTION_COLOURS[name])[:, None, None]
        k = int(torch.randint(3, (1,), generator=gen))
        x, y = corners[k].tolist()
        end = [(x - 15 * speed, y), (x + 15 * speed, y), (x, y - 15 * speed), (x, y + 15 * speed)]
        fits = [i for i, (ex, ey) in enumerate(end) if 0 <= ex <= size - 10 and 0 <= ey <= size - 10]
        d = fits[int(torch.randint(len(fits), (1,), generator=gen))]   # the square stays in the image
        layout[b, 0, y:y + 10, x:x + 10] = 1.0
        other = (d + 1 + int(torch.randint(3, (1,), generator=gen))) % 4    # drawn always: same scenes either way
        said = other if wrong else d
        texts.append(f"move the {names[k]} block {dirs[said]}")
        on = (torch.tensor([x, y]) + 10 * torch.rand(28, 2, generator=gen)) / size
        start = torch.cat([grid, on])                                          # (N, 2)
        inside = ((start * size >= torch.tensor([x, y])) & (start * size < torch.tensor([x + 10, y + 10]))).all(1)
        step = torch.tensor(_MOTION_DIRS[dirs[d]]) * speed / size
        tracks.append(start[:, None] + inside[:, None, None] * step * torch.arange(H)[None, :, None])
    text, mask = _motion_text(texts)
    tracks = torch.stack(tracks)
    return {"frames": frames.clamp(0, 1), "layout": layout, "text": text, "text_mask": mask, "tracks": tracks,
            "vis": torch.ones(tracks.shape[:3], dtype=torch.bool)}


def _motion_pattern_video(T=6, size=64, shift=(1.3, -0.7)):
    """A smooth random texture translated by `shift` px per frame: (T, size, size, 3) uint8."""
    g = torch.Generator().manual_seed(0)
    tex = (torch.rand(1, 3, 24, 24, generator=g) * 255)
    tex = torch.nn.functional.interpolate(tex, size=(3 * size, 3 * size), mode="bicubic").clamp(0, 255)
    tex = tex[0].permute(1, 2, 0).contiguous().to(torch.uint8).numpy()
    frames = []
    for t in range(T):
        m = torch.tensor([[1.0, 0.0, size + shift[0] * t], [0.0, 1.0, size + shift[1] * t]]).numpy()
        moved = cv2.warpAffine(tex, m, (3 * size, 3 * size), flags=cv2.INTER_CUBIC)
        frames.append(torch.from_numpy(moved[size:2 * size, size:2 * size].copy()))
    return torch.stack(frames)


def test_motion_shapes_and_normalisation():
    cfg = motion.MotionConfig.cpu()
    model = motion.TrackTransformer(cfg)
    g = torch.Generator().manual_seed(0)
    b = _motion_toy_batch(3, g)
    pts = motion.sample_points(b["layout"], 20, generator=g)
    assert pts.shape == (3, 20, 2) and bool(((pts >= 0) & (pts <= 1)).all())
    tr = model.predict(b["frames"], b["text"], b["text_mask"], b["layout"], pts)
    assert tr.shape == (3, 20, cfg.horizon, 2)
    assert torch.equal(tr[:, :, 0], pts)
    out = model(b["frames"], b["text"], b["text_mask"], b["layout"], pts, mask_ratio=0.5)
    assert out["masked"].sum(1).tolist() == [out["masked"].shape[1] // 2] * 3
    _, parts = motion.track_loss(out, out["tracks"].detach(), torch.ones(3, 20, cfg.horizon, dtype=torch.bool), cfg)
    assert parts["track"] == 0 and parts["recon"] > 0
    px = torch.tensor([[0.0, 0.0], [63.5, 10.25], [128.0, 96.0]])
    assert torch.allclose(motion.to_pixels(motion.to_normalised(px, (96, 128)), (96, 128)), px)
    assert torch.allclose(motion.to_normalised(px, (96, 128))[2], torch.tensor([1.0, 1.0]))
    assert motion.ade_fde(motion.still_tracks(b["tracks"]), b["tracks"], b["vis"], (64, 64))[1] > 5


def test_motion_hybrid_sampling_targets_layout():
    layout = torch.zeros(4, 1, 64, 64)
    layout[:, :, 10:20, 30:46] = 0.9                        # 160 of 4096 pixels: ~4% of uniform points land here
    layout[3] = 0.0                                          # empty map: falls back to uniform
    g = torch.Generator().manual_seed(1)
    inside = lambda p: ((p[..., 0] >= 30 / 64) & (p[..., 0] < 46 / 64) & (p[..., 1] >= 10 / 64)  # noqa: E731
                        & (p[..., 1] < 20 / 64)).float()
    hy = motion.sample_points(layout, 64, "hybrid", generator=g)
    un = motion.sample_points(layout, 64, "uniform", generator=g)
    share_hy, share_un = inside(hy[:3]).mean(), inside(un[:3]).mean()
    assert 0.45 <= share_hy <= 0.6, share_hy
    assert share_un < 0.15, share_un
    assert inside(hy[3]).mean() < 0.15
    with pytest.raises(ValueError, match="mode"):
        motion.sample_points(layout, 8, "var")


def test_motion_training_points_visible_at_start():
    tracks = torch.rand(2, 10, 16, 2)
    vis = torch.zeros(2, 10, 16, dtype=torch.bool)
    vis[0, 3, 0] = vis[1, 7] = True
    tr, v = motion.sample_training_points(tracks, vis, 32, torch.Generator().manual_seed(0))
    assert tr.shape == (2, 32, 16, 2) and v.shape == (2, 32, 16)
    assert torch.equal(tr[0], tracks[0, 3].expand(32, 16, 2)) and bool(v[1].all())


def test_motion_shift_keeps_dot_under_track():
    cfg = motion.MotionConfig.cpu()
    cfg.jitter, cfg.aug_prob = 0.0, 1.0
    g = torch.Generator().manual_seed(3)
    frames = torch.zeros(16, 3, 64, 48)                      # non-square: x and y offsets must not mix
    dots = torch.tensor([[5, 40], [30, 7], [44, 60], [0, 0]]).repeat(4, 1)  # (x, y) pixel per sample
    for b, (x, y) in enumerate(dots.tolist()):
        frames[b, :, y, x] = 1.0
    tracks = motion.to_normalised(dots.float() + 0.5, (64, 48))[:, None, None].expand(16, 1, 16, 2)
    f2, _, t2 = motion.augment(frames, torch.zeros(16, 1, 64, 48), tracks, cfg, g)
    moved = False
    for b in range(16):
        if dots[b].tolist() == [0, 0]:
            continue                                          # a corner dot is smeared by replicate padding
        x, y = motion.to_pixels(t2[b, 0, 0], (64, 48)).tolist()
        assert 0 <= x < 48 and 0 <= y < 64
        assert f2[b, 0, int(y), int(x)] == 1.0, (b, x, y)
        moved |= (int(x), int(y)) != tuple(dots[b].tolist())
    assert moved


def test_motion_lk_recovers_pattern_motion():
    frames = _motion_pattern_video()
    q = torch.tensor([[20.5, 20.5], [32.0, 32.0], [44.5, 40.5], [30.5, 45.5]])
    tracks, vis = motion.lk_tracks(frames, q)
    true = q[None] + torch.tensor([1.3, -0.7]) * torch.arange(6.0)[:, None, None]
    assert bool(vis.all())
    assert (tracks - true).norm(dim=-1).max() < 0.5
    auto, vis_auto = motion.lk_tracks(frames)                # no query: moving points (+5 px) and the grids
    assert auto.shape[1] >= 2 * 49 and vis_auto.shape == auto.shape[:2]


def test_motion_video_tracks_and_bad_input():
    frames = _motion_pattern_video(T=20, shift=(1.0, 0.5))
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "clip.avi")
        w = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 10, (64, 64))
        for f in frames:
            w.write(cv2.cvtColor(f.numpy(), cv2.COLOR_RGB2BGR))
        w.release()
        out = motion.video_tracks(path, size=None)
        assert out["tracks"].shape[0] == 20 and out["image_size"] == (64, 64)
        moved = out["tracks"][-1] - out["tracks"][0]
        assert out["vis"][-1].any() and (moved[out["vis"][-1]].mean(0) - torch.tensor([19.0, 9.5])).norm() < 1.5
        bad = os.path.join(d, "not_a_video.mp4")
        open(bad, "w").write("hello")
        for p in (bad, os.path.join(d, "missing.mp4")):
            with pytest.raises(ValueError, match="cannot read") as e:
                motion.video_tracks(p)
            assert "\n" not in str(e.value)
    model = motion.TrackTransformer(motion.MotionConfig.cpu())
    b = _motion_toy_batch(2, torch.Generator().manual_seed(0))
    args = [b["frames"], b["text"], b["text_mask"], b["layout"], torch.rand(2, 4, 2)]
    for i, bad_value, word in [(4, torch.rand(2, 0, 2), "points"), (0, torch.rand(2, 64, 64, 3), "frames"),
                               (0, torch.rand(3, 64, 64), "frames"), (3, torch.rand(2, 64, 64), "layout")]:
        with pytest.raises(ValueError, match=word) as e:
            model.predict(*(args[:i] + [bad_value] + args[i + 1:]))
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="points"):
        motion.sample_points(b["layout"], 0)
    with pytest.raises(ValueError, match="frames"):
        motion.lk_tracks(torch.zeros(4, 32, 32))


def test_motion_action_free_data_path():
    """An episode-like record without actions: frames -> LK tracks -> windows -> a training step."""
    frames = _motion_pattern_video(T=20, shift=(0.8, 0.4))
    episode = {"frames": frames, "instruction": "slide the texture right", "actions": torch.zeros(20, 7)}
    del episode["actions"]
    tracks, vis = motion.lk_tracks(episode["frames"])
    win = motion.make_windows(episode["frames"], tracks, vis, horizon=16, stride=4)
    n = win["frames"].shape[0]
    assert win["tracks"].shape == (n, tracks.shape[1], 16, 2) and win["vis"].shape == (n, tracks.shape[1], 16)
    text, mask = _motion_text([episode["instruction"]] * n)
    batch = {**win, "layout": torch.zeros(n, 1, 64, 64), "text": text, "text_mask": mask}
    model = motion.TrackTransformer(motion.MotionConfig.cpu())
    assert isinstance(motion.train_step(model, motion.make_optimizer(model), batch), float)


def test_motion_short_training_beats_still_and_reads_the_instruction():
    torch.manual_seed(0)
    model = motion.TrackTransformer(motion.MotionConfig.cpu())
    opt = motion.make_optimizer(model)
    g = torch.Generator().manual_seed(0)
    for _ in range(80):
        motion.train_step(model, opt, _motion_toy_batch(16, g), g)
    ade = {}
    for wrong in (False, True):
        test = _motion_toy_batch(64, torch.Generator().manual_seed(123), wrong=wrong)   # same scenes and motion
        pred = model.predict(test["frames"], test["text"], test["text_mask"], test["layout"], test["tracks"][:, :, 0])
        ade[wrong] = motion.ade_fde(pred, test["tracks"], test["vis"], (64, 64))[0]
    still = motion.ade_fde(motion.still_tracks(test["tracks"]), test["tracks"], test["vis"], (64, 64))[0]
    assert ade[False] < 0.5 * still, (ade, still)
    assert ade[True] > 2 * ade[False], (ade, still)        # the direction comes from the words alone
