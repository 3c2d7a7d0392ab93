"""Tests of sim's privileged labels: PNG storage, depth, segmentation boxes, exact point tracks."""
import math
import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import mujoco
import pytest
import torch

import sim

_LABELS_XML = """
<mujoco>
  <visual><quality shadowsize="0" offsamples="0"/></visual>
  <worldbody>
    <light pos="0 0 2" dir="0 0 -1"/>
    <geom name="table" type="plane" size="1 1 0.05" rgba="0.6 0.5 0.4 1"/>
    <geom name="spot" type="cylinder" pos="0.05 -0.05 0.001" size="0.02 0.001" rgba="1 0 1 1"/>
    <camera name="agentview" pos="0.9 0 0.9" xyaxes="0 1 0 -0.7 0 0.7" fovy="45"/>
    <body name="red" pos="0 0 0.025"><freejoint/>
      <geom name="red" type="box" size="0.025 0.025 0.025" rgba="1 0 0 1"/></body>
    <body name="blue" pos="0.1 0.15 0.03"><freejoint/>
      <geom name="blue" type="box" size="0.03 0.02 0.03" rgba="0 0 1 1"/>
      <geom name="blue_lid" type="box" pos="0 0 0.035" size="0.01 0.01 0.005" rgba="0 0 .5 1"/></body>
    <body name="puck" pos="-0.1 -0.15 0.05"><freejoint name="puck"/>
      <geom name="puck" type="cylinder" size="0.04 0.002" rgba="0 1 0 1"/>
      <geom name="puck_dot" type="cylinder" pos="0.026 0 0.0025" size="0.012 0.0005" rgba="0 .3 0 1"/></body>
    <body name="wall" pos="0.3 -0.2 0.25"><joint name="wall_y" type="slide" axis="0 1 0"/>
      <geom name="wall" type="box" size="0.01 0.06 0.1" rgba="1 1 0 1"/></body>
    <body name="hand" pos="0 0 0.5">
      <joint name="hx" type="slide" axis="1 0 0"/><joint name="hy" type="slide" axis="0 1 0"/>
      <joint name="hz" type="slide" axis="0 0 1"/><joint name="hr" type="hinge" axis="0 0 1"/>
      <geom name="palm" type="box" size="0.03 0.01 0.01" rgba="0.3 0.3 0.3 1"/>
      <camera name="eye_in_hand" pos="0 0.05 0" xyaxes="1 0 0 0 1 0" fovy="60"/>
    </body>
  </worldbody>
</mujoco>"""
_LABELS_CAMS = ["agentview", "eye_in_hand"]


@pytest.fixture(scope="module")
def _labels_env():
    model = mujoco.MjModel.from_xml_string(_LABELS_XML)
    data = mujoco.MjData(model)
    renderer = mujoco.Renderer(model, 128, 128)
    gid = lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n)  # noqa: E731
    groups = [("red cube", [gid("red")]), ("blue box", [gid("blue"), gid("blue_lid")]),
              ("puck", [gid("puck"), gid("puck_dot")]), ("wall", [gid("wall")]), ("gripper", [gid("palm")]),
              ("nothing", [])]
    yield model, data, renderer, groups, gid
    renderer.close()


def _labels_set(model, data, puck=(-0.1, -0.15, 0.05), puck_yaw=0.0, wall_y=0.0, hand=(0.0, 0.0, 0.0, 0.0)):
    """Place the puck (free joint), the wall (slide) and the hand (x, y, z, yaw joints) and run forward kinematics."""
    qpos = lambda name: model.jnt_qposadr[mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name)]  # noqa: E731
    mujoco.mj_resetData(model, data)
    a = qpos("puck")
    data.qpos[a:a + 3] = puck
    data.qpos[a + 3:a + 7] = (math.cos(puck_yaw / 2), 0, 0, math.sin(puck_yaw / 2))
    data.qpos[qpos("wall_y")] = wall_y
    for name, v in zip(("hx", "hy", "hz", "hr"), hand):
        data.qpos[qpos(name)] = v
    mujoco.mj_forward(model, data)


def _labels_episode(env, states):
    model, data, renderer, groups, _ = env
    steps = []
    for s in states:
        _labels_set(model, data, **s)
        steps.append(sim.frame_labels(model, data, renderer, _LABELS_CAMS, groups)
                     | sim.pose_labels(model, data, _LABELS_CAMS))
    return {"labels": sim.stack_labels(steps, model, _LABELS_CAMS, groups)}, steps


def _labels_centroid(seg, geoms):
    """Mean pixel centre (x, y) of the pixels showing any of geoms, and their count."""
    mask = torch.zeros_like(seg, dtype=torch.bool)
    for g in geoms:
        mask |= seg == g
    i, j = torch.nonzero(mask, as_tuple=True)
    return torch.stack([j.float().mean() + 0.5, i.float().mean() + 0.5]), int(mask.sum())


def test_labels_png_round_trip():
    g = torch.Generator().manual_seed(0)
    rgb = torch.randint(0, 256, (37, 53, 3), generator=g, dtype=torch.uint8)
    assert torch.equal(sim.decode_png(sim.encode_png(rgb)), rgb)
    depth = torch.randint(0, 65536, (37, 53), generator=g, dtype=torch.int32).to(torch.uint16)
    back = sim.decode_png(sim.encode_png(depth))
    assert back.dtype == torch.uint16 and torch.equal(back.int(), depth.int())
    red = torch.zeros(4, 4, 3, dtype=torch.uint8)
    red[..., 0] = 255  # the file itself is RGB: an ordinary PNG reader (cv2 gives BGR) sees red
    assert cv2.imdecode(sim.encode_png(red).numpy(), cv2.IMREAD_UNCHANGED)[0, 0].tolist() == [0, 0, 255]
    with pytest.raises(ValueError):
        sim.encode_png(torch.zeros(4, 4, 3))


def test_labels_boxes_depth_agree_with_segmentation_and_geometry(_labels_env):
    model, data, renderer, groups, gid = _labels_env
    _labels_set(model, data)
    renderer.update_scene(data, camera="agentview")
    rgb_before = renderer.render().copy()
    fl = sim.frame_labels(model, data, renderer, _LABELS_CAMS, groups)
    renderer.update_scene(data, camera="agentview")
    rgb_after = renderer.render()
    assert rgb_after.shape == (128, 128, 3) and (rgb_after == rgb_before).all()  # renderer is back in RGB mode
    V, K = len(_LABELS_CAMS), len(groups)
    assert fl["depth"].shape == (V, 128, 128) and fl["seg"].dtype == torch.int64 and fl["boxes"].shape == (V, K, 4)
    # against renderer's own depth and segmentation modes
    for v, cam in enumerate(_LABELS_CAMS):
        renderer.update_scene(data, camera=cam)
        renderer.enable_depth_rendering()
        ref_depth = torch.from_numpy(renderer.render())
        renderer.enable_segmentation_rendering()
        s = torch.from_numpy(renderer.render()).long()
        renderer.disable_segmentation_rendering()
        near = ref_depth < 5  # the far plane is only float-precise to ~1 cm
        assert (fl["depth"][v] - ref_depth)[near].abs().max() < 1e-4
        assert torch.equal(fl["seg"][v], torch.where(s[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM), s[..., 0], -1))
    # boxes = pixel extent of the union of the group's geoms
    for v in range(V):
        for k, (_, geoms) in enumerate(groups):
            mask = torch.isin(fl["seg"][v], torch.tensor(geoms, dtype=torch.long))
            assert bool(fl["box_valid"][v, k]) == (int(mask.sum()) >= sim.BOX_MIN_PIXELS)
            if mask.any():
                i, j = torch.nonzero(mask, as_tuple=True)
                expect = [j.min().item(), i.min().item(), j.max().item() + 1, i.max().item() + 1]
                assert fl["boxes"][v, k].tolist() == expect
    assert not fl["box_valid"][:, -1].any() and not fl["box_valid"][1, 3]  # empty group; wall not seen by the hand
    # a box projected from the red cube's corners (convex, fully visible) matches its segmentation box within 1 px
    pl = sim.pose_labels(model, data, _LABELS_CAMS)
    corners = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * 0.025
    corners = corners + torch.tensor([0.0, 0.0, 0.025])
    for v in range(V):
        xy, _ = sim.project_points(corners, pl["cam_xpos"][v], pl["cam_xmat"][v],
                                   float(model.cam_fovy[v]), 128, 128)
        proj = torch.cat([xy.amin(0), xy.amax(0)])
        assert (proj - fl["boxes"][v, 0]).abs().max() <= 1.0, (v, proj, fl["boxes"][v, 0])
    # the same on a non-square image (fovy is the vertical field of view; pixels stay square)
    wide = mujoco.Renderer(model, 72, 120)
    fw = sim.frame_labels(model, data, wide, _LABELS_CAMS, groups)
    wide.close()
    for v in range(V):
        xy, _ = sim.project_points(corners, pl["cam_xpos"][v], pl["cam_xmat"][v], float(model.cam_fovy[v]), 72, 120)
        assert (torch.cat([xy.amin(0), xy.amax(0)]) - fw["boxes"][v, 0]).abs().max() <= 1.0
    # depth + unprojection land every pixel of the red cube on its surface (cube centre (0, 0, 0.025), half 0.025)
    for v in range(V):
        top = torch.nonzero(fl["seg"][v] == gid("red"))
        xy = top.flip(-1).float() + 0.5
        world = sim.unproject_pixels(xy, fl["depth"][v][top[:, 0], top[:, 1]], pl["cam_xpos"][v], pl["cam_xmat"][v],
                                     float(model.cam_fovy[v]), 128, 128)
        rel = (world - torch.tensor([0.0, 0.0, 0.025])).abs()
        assert len(top) > 20 and (rel.amax(-1) - 0.025).abs().max() < 1e-3


def test_labels_track_follows_moving_object(_labels_env, tmp_path):
    model, data, renderer, groups, gid = _labels_env
    T = 12
    states = [dict(puck=(-0.1 + 0.012 * t, -0.15 + 0.02 * t, 0.05 + 0.005 * t), puck_yaw=0.15 * t,
                   hand=(0.01 * t, -0.01 * t, -0.005 * t, 0.03 * t)) for t in range(T)]
    ep, steps = _labels_episode(_labels_env, states)
    torch.save(ep, tmp_path / "ep.pt")  # episodes load with weights_only
    ep = torch.load(tmp_path / "ep.pt", weights_only=True)
    lab = ep["labels"]
    puck_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "puck")
    fovy = lab["cam_fovy"]
    errors, exact = [], []
    # the puck's top-face centre (translation) and its off-centre dot (translation + the body's turn), both views:
    # the track against the projection of the true body-fixed point (exact) and against the rendered marker's
    # centroid (independent of the projection code; biased by a few tenths of a pixel by perspective and pixels)
    for view in range(2):
        for local, geoms in (((0.0, 0.0, 0.002), [gid("puck"), gid("puck_dot")]), ((0.026, 0.0, 0.003), [gid("puck_dot")])):
            world = lab["body_xpos"][:, puck_body] + lab["body_xmat"][:, puck_body] @ torch.tensor(local)
            truth, _ = sim.project_points(world.unsqueeze(1), lab["cam_xpos"][:, view], lab["cam_xmat"][:, view],
                                          float(fovy[view]), 128, 128)
            tracks, vis = sim.episode_tracks(ep, 0, view, truth[0], horizon=T + 3)
            assert tracks.shape == (T + 3, 1, 2) and vis.shape == (T + 3, 1) and vis.all()
            assert torch.equal(tracks[T - 1], tracks[T + 2])  # clamped to the last frame
            exact.append((tracks[:T, 0] - truth[:, 0]).norm(dim=-1))
            errors.append(torch.stack([(tracks[t, 0] - _labels_centroid(steps[t]["seg"][view], geoms)[0]).norm()
                                       for t in range(T)]))
    exact, errors = torch.stack(exact), torch.stack(errors)
    print("track vs true projection px: max %.4f; vs rendered centroid px: mean %.3f max %.3f"
          % (exact.max(), errors.mean(), errors.max()))
    assert exact.max() < 0.05 and errors.max() < 1.0, (exact, errors)


def test_labels_eye_in_hand_static_and_occlusion(_labels_env):
    model, data, renderer, groups, gid = _labels_env
    T = 10
    # the hand moves and turns above a static spot; the wall slides across the agentview's line of sight to the cube
    states = [dict(hand=(0.008 * t, 0.006 * t, 0.01 * t, -0.05 * t), wall_y=0.05 * t) for t in range(T)]
    ep, steps = _labels_episode(_labels_env, states)
    q, _ = _labels_centroid(steps[0]["seg"][1], [gid("spot")])
    tracks, vis = sim.episode_tracks(ep, 0, 1, q.view(1, 2), horizon=T)
    err = torch.stack([(tracks[t, 0] - _labels_centroid(steps[t]["seg"][1], [gid("spot")])[0]).norm() for t in range(T)])
    assert vis.all() and err.max() < 1.0, err
    # agentview: the red cube's centre pixel is hidden exactly while the wall covers it
    q, _ = _labels_centroid(steps[0]["seg"][0], [gid("red")])
    tracks, vis = sim.episode_tracks(ep, 0, 0, q.view(1, 2), horizon=T)
    i, j = int(q[1]), int(q[0])
    covered = torch.tensor([int(s["seg"][0][i, j]) == gid("wall") for s in steps])
    assert covered.any() and (~covered).sum() >= 2 and torch.equal(vis[:, 0], ~covered)
    # a grid of table points seen by the moving hand camera: visible exactly where the table is seen at the
    # projected pixel (no false occlusion from the depth test on a slanted view), invisible outside the image
    ys, xs = torch.meshgrid(torch.arange(4, 128, 8) + 0.3, torch.arange(4, 128, 8) + 0.7, indexing="ij")
    grid = torch.stack([xs.flatten(), ys.flatten()], -1)
    seg0 = steps[0]["seg"][1]
    grid = grid[seg0[grid[:, 1].long(), grid[:, 0].long()] == gid("table")]
    tracks, vis = sim.episode_tracks(ep, 0, 1, grid, horizon=T)
    for t in range(T):
        xy = tracks[t]
        inside = (xy >= 0).all(-1) & (xy < 128).all(-1)
        assert not vis[t][~inside].any()
        seen = steps[t]["seg"][1][xy[inside, 1].long(), xy[inside, 0].long()] == gid("table")
        assert (vis[t][inside] == seen).float().mean() > 0.97
    assert (~vis[-1]).any()  # some points left the image as the hand moved


def test_labels_bad_input(_labels_env):
    model, data, renderer, groups, _ = _labels_env
    with pytest.raises(ValueError, match="unknown camera"):
        sim.frame_labels(model, data, renderer, ["nope"], groups)
    with pytest.raises(ValueError, match="geom ids"):
        sim.frame_labels(model, data, renderer, _LABELS_CAMS, [("x", [model.ngeom])])
    ep, _ = _labels_episode(_labels_env, [{}])
    with pytest.raises(ValueError, match="t0"):
        sim.episode_tracks(ep, 1, 0, torch.zeros(1, 2))
    with pytest.raises(ValueError, match="query_xy"):
        sim.episode_tracks(ep, 0, 0, torch.zeros(3))
    assert sim.decode_depth(ep).shape == (1, 2, 128, 128) and sim.decode_seg(ep).min() >= -1
