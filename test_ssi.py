"""SSI-Policy tests: one file, one section per module (sim, labels, depth, layout, motion, planner, ssi,
libero_env)."""
import os

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported anywhere
import dataclasses
import fcntl
import functools
import hashlib
import importlib.util
import io
import json
import math
import random
import subprocess
import sys
import tempfile
import threading
import warnings

import cv2
import mujoco
import pytest
import torch
import torch.nn.functional as F

import depth
import layout
import libero_env
import motion
import planner
import sim
import ssi


def _hashed_text(texts, dim=64):
    """The module tests' own text stand-in (hashed word vectors, no positions), so that they test the module and
    not ssi.text_features; their learning margins were measured with these vectors."""
    words = [t.lower().split() for t in texts]
    L = max(len(w) for w in words)
    out, mask = torch.zeros(len(texts), L, dim), torch.zeros(len(texts), L, dtype=torch.bool)
    for b, ws in enumerate(words):
        for i, w in enumerate(ws):
            g = torch.Generator().manual_seed(int.from_bytes(hashlib.sha256(w.encode()).digest()[:8], "little") >> 1)
            out[b, i], mask[b, i] = torch.randn(dim, generator=g) / dim ** 0.5, True
    return out, mask


# ==============================================================================================================
# sim

# Tests of sim.py core: tasks, expert, success predicates, IK, input checks, recording.


def _sim_run_expert(env, seed):
    env.reset(seed=seed)
    while True:
        _, _, terminated, truncated, info = env.step(env.expert_action())
        if terminated or truncated:
            return info["success"]


def _sim_place(env, key, xyz, yaw=0.0):
    """Hand-place a free object and recompute contacts."""
    m, d = env.model, env.data
    adr = int(m.jnt_qposadr[m.body_jntadr[env._body[key]]])
    d.qpos[adr:adr + 7] = list(xyz) + [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    sim.mujoco.mj_forward(m, d)


def test_sim_suites_shape():
    assert list(sim.SUITES) == ["spatial", "object", "goal", "long"]
    for suite, tasks in sim.SUITES.items():
        assert len(tasks) == 10 and len({t.name for t in tasks}) == 10
        for t in tasks:
            assert t.instruction and t.objects and all(isinstance(o, str) for o in t.objects)
    assert len({t.instruction for t in sim.SUITES["spatial"]}) == 10        # ten relations
    assert {"panda", "arx5"} <= set(sim.ROBOTS) and len(sim.ROBOTS) >= 7


def test_sim_initial_states_jitter_around_the_task_layout():
    # LIBERO's init regions: every seed puts each object within ±init_jitter of its task's nominal layout
    env = sim.make_env("spatial", 0, "panda", render=False)
    env.reset(seed=0)
    keys = sorted(env._nominal)
    nominal = torch.tensor([env._nominal[k][:2] for k in keys])
    dev = []
    for s in range(8):
        env.reset(seed=s)
        dev.append((torch.stack([env._pos(k)[:2] for k in keys]).float() - nominal).abs())
    dev, j = torch.stack(dev), sim.CFG.init_jitter
    assert dev.max() < j + 0.01 and dev.mean() > j / 5                     # (+ settling, 'on' objects ±5 mm)
    goal = [sim.make_env("goal", i, "panda", render=False) for i in (0, 7)]
    for e in goal:
        e.reset(seed=3)
    assert goal[0]._nominal == goal[1]._nominal                             # LIBERO-goal: one scene, ten goals
    wide = sim.make_env("spatial", 0, "panda", render=False, cfg=dataclasses.replace(sim.CFG, init_jitter=None))
    xy = []
    for s in range(8):
        wide.reset(seed=s)
        xy.append(wide._pos("plate")[:2])
    assert torch.stack(xy).std(0).max() > 0.04                              # anywhere on the table


@pytest.mark.parametrize("suite", list(sim.SUITES))
def test_sim_expert_solves_every_task_panda(suite):
    for i in range(10):
        env = sim.make_env(suite, i, "panda", render=False)
        assert _sim_run_expert(env, seed=1000 + i), f"{suite}/{env.task.name}"


def test_sim_expert_arx5_and_other_arms():
    cases = [("arx5", "spatial", 3), ("arx5", "object", 5), ("arx5", "goal", 6), ("arx5", "long", 0),
             ("ur5", "goal", 1), ("hand", "goal", 0)]
    for robot, suite, i in cases:
        assert _sim_run_expert(sim.make_env(suite, i, robot, render=False), seed=7), (robot, suite, i)


def test_sim_expert_grips_a_bowl_on_its_plus_y_wall_whatever_its_yaw():
    """The bowl's opposite wall segments are equally near the y axis: a tie broken by the yaw's last bits (a cube
    dropped in) made the grasp side a coin toss no planner could see (long's cube_bowl_bowl_plate: 4 of 10
    demonstrations on the -y wall). The expert now takes the segment facing +y at every yaw."""
    import math
    import mujoco
    env = sim.make_env("long", 5, "panda", render=False)
    env.reset(seed=0)
    adr = int(env.model.jnt_qposadr[env.model.body_jntadr[env._body["bowl"]]])
    for yaw in (0.0, 1e-9, -1e-9, 0.3, -0.3, 0.39, -0.39, math.pi / 4, 2.0, -2.0, math.pi):
        env.data.qpos[adr + 3:adr + 7] = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
        mujoco.mj_forward(env.model, env.data)
        _, g, _ = env._grasp_yaw_point("bowl")
        off = g[:2] - env._pos("bowl")[:2]
        assert off[1] > 0.06 and abs(float(off[0])) < 0.03, (yaw, off)


def test_sim_predicates_hand_placed():
    env = sim.make_env("goal", 1, "panda", render=False)
    env.reset(seed=0)
    plate, bowl = env._pos("plate"), env._pos("bowl")
    top = float(plate[2]) + sim.PLATE_H + sim.CUBE_H
    _sim_place(env, "red_cube", (float(plate[0]), float(plate[1]), top))
    assert env.success()                                                     # on the plate
    _sim_place(env, "red_cube", (float(plate[0]) + 0.045, float(plate[1]), top))
    assert not env.success()                                                 # 4.5 cm off centre
    _sim_place(env, "red_cube", (float(plate[0]), float(plate[1]), top + 0.05))
    assert not env.success()                                                 # above but not touching
    env2 = sim.make_env("goal", 2, "panda", render=False)                    # green cube in the bowl
    env2.reset(seed=0)
    b = env2._pos("bowl")
    _sim_place(env2, "green_cube", (float(b[0]), float(b[1]), float(b[2]) - sim.BOWL_H + 0.008 + sim.CUBE_H))
    assert env2.success()
    _sim_place(env2, "green_cube", (float(b[0]), float(b[1]) - 0.12, sim.CUBE_H))
    assert not env2.success()
    env3 = sim.make_env("goal", 0, "panda", render=False)                    # open the drawer
    env3.reset(seed=0)
    assert not env3.success()
    env3.data.qpos[env3._drawer_adr] = 0.15
    sim.mujoco.mj_forward(env3.model, env3.data)
    assert env3.success() and not env3._holds(("closed",), set())
    env4 = sim.make_env("goal", 4, "panda", render=False)                    # push the plate to the front
    env4.reset(seed=0)
    assert not env4.success()
    _sim_place(env4, "plate", (0.40, -0.15, sim.PLATE_H))
    assert env4.success()


def test_sim_ik_reaches_targets():
    env = sim.make_env("spatial", 0, "panda", render=False)
    env.reset(seed=0)
    p0, R0 = env._tool_pose()
    q = torch.tensor(env.data.qpos[env._qadr].tolist(), dtype=torch.float64)
    target, R_t = p0 + torch.tensor([0.06, -0.05, -0.08], dtype=torch.float64), sim._exp(
        torch.tensor([0.0, 0.0, 0.4], dtype=torch.float64)) @ R0
    for _ in range(30):
        q = env._ik(q, target, R_t, 1)
    p, R = env._tool_pose(env._scratch)
    assert float((p - target).norm()) < 1e-3 and float(sim._log(R_t @ R.T).norm()) < 1e-3
    # closed loop through the action interface: within 5 mm after a few steps
    goal = p0 + torch.tensor([0.08, 0.1, -0.1], dtype=torch.float64)
    for _ in range(12):
        p, _ = env._tool_pose()
        a = torch.zeros(7)
        a[:3] = ((goal - p) / 0.05).clamp(-1, 1).float()
        env.step(a)
    assert float((env._tool_pose()[0] - goal).norm()) < 0.005
    # full actions move up to 5 cm per step (the servos lag a little: the delta is from the measured pose)
    env.reset(seed=0)
    p0, _ = env._tool_pose()
    for a in [[0, 0, -1, 0, 0, 0, -1]] * 3 + [[0, 0, 0, 0, 0, 0, -1]] * 2:
        env.step(a)
    p = env._tool_pose()[0]
    assert 0.08 < float(p0[2] - p[2]) < 0.15 and float((p - p0)[:2].norm()) < 0.01


def test_sim_bad_inputs_one_line():
    for kwargs, bad in [(dict(suite="nope", task=0), "nope"), (dict(suite="goal", task=99), "99"),
                        (dict(suite="goal", task="fly"), "fly"), (dict(suite="goal", task=0, robot="r2d2"), "r2d2"),
                        (dict(suite="goal", task=0, cameras=["top"]), "top")]:
        with pytest.raises(ValueError) as e:
            sim.make_env(**kwargs)
        msg = str(e.value)
        assert bad in msg and "\n" not in msg and "valid" in msg
    env = sim.make_env("goal", 1, "panda", render=False)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step([0.0] * 6)
    with pytest.raises(ValueError):
        env.step([float("nan"), 0, 0, 0, 0, 0, 0])
    # out-of-range entries are clipped: 5 acts like 1
    env.reset(seed=3)
    env.step([5, 0, 0, 0, 0, 0, -9])
    p_big = env._tool_pose()[0]
    env.reset(seed=3)
    env.step([1, 0, 0, 0, 0, 0, -1])
    assert float((env._tool_pose()[0] - p_big).norm()) < 1e-6


def test_sim_observation_and_recording():
    env = sim.make_env("object", 2, "panda", image_size=64)
    obs, info = env.reset(seed=5)
    assert obs["rgb"].shape == (2, 64, 64, 3) and obs["rgb"].dtype == torch.uint8
    assert obs["proprio"].shape == (sim.PROPRIO_DIM,) and obs["proprio"].dtype == torch.float32
    assert obs["rgb"].float().std() > 5 and not info["success"]
    ep = sim.record_episode(env, seed=5)
    T = len(ep["rgb"])
    assert ep["success"] and 30 < T < sim.STEP_LIMITS["object"]
    assert ep["proprio"].shape == (T, sim.PROPRIO_DIM) and ep["actions"].shape == (T, 7)
    assert ep["actions"].abs().max() <= 1 and ep["objects"] == env.task.objects
    frames = sim.decode_rgb(ep)
    assert frames.shape == (T, 2, 64, 64, 3)
    obs, _ = env.reset(seed=5)
    assert torch.equal(frames[0], obs["rgb"])           # lossless and deterministic per seed
    # frames are rendered when read, of the state they were observed in: the recorded actions replayed with no
    # frame read until the end give the recording's frames (which read each at its step)
    kept = [env.reset(seed=5)[0]]
    for a in ep["actions"][:-1]:
        kept.append(env.step(a)[0])
    assert "rgb" in kept[3] and sorted({**kept[3]}) == ["instruction", "proprio", "rgb"]
    assert all(torch.equal(f, o["rgb"]) for f, o in zip(frames, kept))
    groups = env.label_groups()
    assert groups[-1][0] == "gripper" and all(ids for _, ids in groups)
    assert [g for g, _ in groups][:-1] == [o.phrase for o in env.task.scene]
    env.close()
    # the same robot-independent proprio layout on a 6-DoF arm: joints padded with zeros
    env = sim.make_env("object", 2, "arx5", render=False)
    obs, _ = env.reset(seed=5)
    assert obs["proprio"].shape == (sim.PROPRIO_DIM,) and obs["proprio"][-1] == 0


def test_sim_record_with_labels():
    env = sim.make_env("goal", 0, "panda", image_size=48)     # open the drawer: a short episode
    ep = sim.record_episode(env, seed=2, labels=True)
    T, lab = len(ep["rgb"]), ep["labels"]
    names = [g for g, _ in env.label_groups()]
    assert ep["success"] and lab["box_names"] == names and "drawer" in names
    assert lab["boxes"].shape == (T, 2, len(names), 4) and lab["box_valid"].shape == (T, 2, len(names))
    assert sim.decode_depth(ep).shape == (T, 2, 48, 48) and sim.decode_seg(ep).shape == (T, 2, 48, 48)
    assert lab["body_xpos"].shape == (T, env.model.nbody, 3)
    # the privileged state: every movable object's pose where the labels put its body, and the drawer's opening
    movable = [o.key for o in env.task.scene if o.kind != "cabinet"]
    assert ep["state"].shape == (T, sim.STATE_DIM) and len(movable) <= sim.STATE_OBJECTS
    for i, key in enumerate(movable):
        b = env._body[key]
        assert torch.allclose(ep["state"][:, 9 * i:9 * i + 3], lab["body_xpos"][:, b], atol=1e-5)
        assert torch.allclose(ep["state"][:, 9 * i + 3:9 * i + 6], lab["body_xmat"][:, b, :, 0], atol=1e-5)
    assert ep["state"][:, 9 * len(movable):-1].abs().max() == 0                # padding
    assert ep["state"][0, -1] < 0.01 and ep["state"][-1, -1] > 0.1   # the drawer, closed, then open but for the last step


def test_sim_gym_env_passes_check_env_and_runs_the_expert():
    gymnasium = pytest.importorskip("gymnasium")
    from gymnasium.utils.env_checker import check_env
    env = sim.gym_env("spatial", 0, image_size=64)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped)
        assert not caught, [str(w.message) for w in caught]

        spaces = gymnasium.spaces
        assert env.action_space == spaces.Box(-1.0, 1.0, (7,), "float32")
        assert isinstance(env.observation_space, spaces.Dict)
        assert set(env.observation_space.spaces) == {"rgb", "proprio"}
        assert env.observation_space["rgb"].shape == (2, 64, 64, 3)
        assert env.observation_space["proprio"].shape == (sim.PROPRIO_DIM,)

        obs, info = env.reset(seed=0)
        assert obs in env.observation_space
        assert info["is_success"] is False and info["instruction"] == sim.SUITES["spatial"][0].instruction
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype.name == "uint8"
        assert torch.equal(torch.from_numpy(frame), torch.from_numpy(obs["rgb"][0]))   # the agentview frame

        a = env.unwrapped.expert_action()
        assert a.shape == (7,) and a.dtype.name == "float32" and a in env.action_space
        for t in range(sim.STEP_LIMITS["spatial"]):   # the scripted expert solves it (61 steps from seed 0)
            obs, reward, terminated, truncated, info = env.step(env.unwrapped.expert_action())
            assert obs in env.observation_space
            assert isinstance(info["is_success"], bool) and info["is_success"] == info["success"]
            assert isinstance(reward, float) and isinstance(terminated, bool) and isinstance(truncated, bool)
            if terminated or truncated:
                break
        assert info["is_success"] and terminated and reward == 1.0

        # the spec rebuilds the same env through gymnasium.make (with its wrappers)
        again = gymnasium.make(env.spec)
        try:
            obs2, _ = again.reset(seed=0)
            obs0, _ = env.reset(seed=0)
            assert torch.equal(torch.from_numpy(obs2["proprio"]), torch.from_numpy(obs0["proprio"]))
        finally:
            again.close()
    finally:
        env.close()


def test_sim_gym_env_bad_arguments():
    pytest.importorskip("gymnasium")
    with pytest.raises(ValueError, match="render_mode"):
        sim.gym_env("spatial", 0, render_mode="human")
    with pytest.raises(ValueError, match="camera"):
        sim.gym_env("spatial", 0, cameras=[])
    with pytest.raises(ValueError, match="spatial task"):
        sim.gym_env("spatial", 99)


def test_sim_unstable_state_ends_episode_with_warning():
    env = sim.make_env("goal", 1, "panda", render=False)
    env.reset(seed=0)
    env.data.qvel[:] = float("nan")                          # a blown-up state
    with pytest.warns(UserWarning, match="unstable"):
        _, reward, terminated, truncated, info = env.step([0, 0, 0, 0, 0, 0, -1])
    assert terminated and not truncated and info["unstable"] and not info["success"] and reward == 0


# ==============================================================================================================
# labels

# Tests of sim's privileged labels: PNG storage, depth, segmentation boxes, exact point tracks.


os.environ.setdefault("MUJOCO_GL", "egl")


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


def test_sim_replanned_expert_resumes_in_the_phase_it_finds():
    """replan_expert at any step of a demonstration (approach, descent, grasp, transport, place) finishes the task
    about as fast as the uninterrupted expert: it neither starts the pick over nor backtracks."""
    env = sim.make_env("spatial", 0, render=False)
    env.reset(seed=11)
    n = sum(1 for _ in iter(lambda: env.step(env.expert_action())[2:4] == (False, False), False)) + 1
    for cut in range(0, n - 5, 9):
        env.reset(seed=11)
        for t in range(200):
            if t == cut:
                env.replan_expert(seed=2)
            _, _, terminated, truncated, info = env.step(env.expert_action())
            if terminated or truncated:
                break
        assert info["success"] and t + 1 <= n + 8, (cut, t + 1, n)
    with pytest.raises(ValueError, match="reset"):
        sim.make_env("spatial", 0, render=False).replan_expert()


def test_sim_expert_tracks_follow_the_demonstration_and_leave_the_env_as_it_was():
    """The oracle's tracks (the expert's look ahead) agree with the demonstration's own future from the same state,
    and the env steps on afterwards as if no look ahead had been made."""
    env = sim.make_env("spatial", 0)
    ep = sim.record_episode(env, 4, labels=True)
    g = torch.Generator().manual_seed(0)
    for t0 in (10, 40):
        twin, other = sim.make_env("spatial", 0), sim.make_env("spatial", 0, render=False)
        for e in (twin, other):
            e.reset(seed=4)
            for a in ep["actions"][:t0]:
                e.step(a)
        lab = sim.frame_labels(twin.model, twin.data, twin.renderer, twin.cameras, twin.label_groups())
        q = torch.rand(2, 64, 2, generator=g) * 128
        tracks = twin.expert_tracks(lab, q, 16)
        assert tracks.shape == (2, 16, 64, 2) and torch.allclose(tracks[:, 0], q, atol=1e-3)
        ref = [sim.episode_tracks(ep, t0, v, q[v], 16)[0] for v in range(2)]
        assert float((tracks[0] - ref[0]).norm(dim=-1).mean()) < 0.5                # agentview: a fixed camera
        err, moved = (tracks[1] - ref[1]).norm(dim=-1).median(), (ref[1][-1] - ref[1][0]).norm(dim=-1).median()
        assert float(err) < 0.1 * float(moved), (t0, float(err), float(moved))     # eye-in-hand moves with the arm
        for a in ep["actions"][t0:t0 + 5]:
            twin.step(a)
            other.step(a)
        assert torch.equal(twin.proprio(), other.proprio()) and torch.equal(twin.state(), other.state())
        twin.close()


# ==============================================================================================================
# depth

# Tests of depth.py: shapes, input checks, the invariance of the loss, a short training that beats the trivial
# baselines on held-out scenes, and the optional Depth Anything backend on a tiny random config.


os.environ.setdefault("MUJOCO_GL", "egl")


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


# ==============================================================================================================
# layout

# Tests of layout.py (LGOL): a short training on synthetic scenes beats a fixed-prior baseline, the phrase
# decides what is found, layout_map is exact, augmentations stay in the image, bad inputs fail in one line, and the
# Grounding DINO backend runs on a tiny random model (when transformers is installed).


_LAYOUT_COLOURS = {"red": (0.85, 0.12, 0.1), "green": (0.1, 0.7, 0.2), "blue": (0.15, 0.25, 0.9),
                   "yellow": (0.9, 0.85, 0.1)}


_LAYOUT_PHRASES = [f"{c} {s}" for c in _LAYOUT_COLOURS for s in ("cube", "can")]


_LAYOUT_VOCAB = _LAYOUT_PHRASES + ["gripper"]


def _layout_scenes(n, size, seed):
    """n textured frames with 2-4 non-overlapping cubes (squares) / cans (discs), often two of the same phrase, and
    usually a grey two-finger gripper. Returns frames (n,3,size,size) and a target table over _LAYOUT_VOCAB:
    boxes (n,P,4,4), valid (n,P,4) — up to 4 instances of each phrase."""
    g = torch.Generator().manual_seed(seed)
    ys, xs = torch.meshgrid(torch.arange(size) + 0.5, torch.arange(size) + 0.5, indexing="ij")
    frames = []
    boxes, valid = torch.zeros(n, len(_LAYOUT_VOCAB), 4, 4), torch.zeros(n, len(_LAYOUT_VOCAB), 4, dtype=torch.bool)
    ri = lambda lo, hi: int(torch.randint(lo, hi, (1,), generator=g))  # noqa: E731
    for i in range(n):
        tex = F.interpolate(torch.rand(1, 3, 6, 6, generator=g), size=(size, size), mode="bilinear")[0]
        img = (torch.rand(3, 1, 1, generator=g) * 0.5 + 0.25 + 0.25 * (tex - 0.5)).clamp(0, 1)
        img = img + 0.05 * torch.randn(3, size, size, generator=g)
        objs = []
        for o in range(ri(2, 5)):
            ph = objs[0][0] if objs and torch.rand(1, generator=g) < 0.35 else _LAYOUT_PHRASES[ri(0, 8)]
            s = ri(size // 16 + 3, size // 6 + 3)
            x0, y0 = ri(0, size - s), ri(0, size - s)
            box = (x0, y0, x0 + s, y0 + s)
            if all(b[2] + 2 <= box[0] or b[0] >= box[2] + 2 or b[3] + 2 <= box[1] or b[1] >= box[3] + 2
                   for _, b in objs):
                objs.append((ph, box))
        if torch.rand(1, generator=g) < 0.8:
            w = ri(size // 8, size // 4)
            x0, y0 = ri(0, size - w), ri(0, size - w)
            objs.append(("gripper", (x0, y0, x0 + w, y0 + w)))
        for ph, (x0, y0, x1, y1) in objs:
            inside = (xs >= x0) & (xs < x1) & (ys >= y0) & (ys < y1)
            if ph == "gripper":  # palm on top, two fingers down
                f = (x1 - x0) / 4
                m = inside & ((ys < y0 + 0.35 * (y1 - y0)) | (xs < x0 + f) | (xs >= x1 - f))
                col = torch.tensor([0.3, 0.3, 0.32])
            else:
                colour, shape = ph.split()
                col = torch.tensor(_LAYOUT_COLOURS[colour])
                r = (x1 - x0) / 2
                m = inside if shape == "cube" else ((xs - x0 - r) ** 2 + (ys - y0 - r) ** 2 < r * r)
            shade = 0.85 + 0.3 * (ys - y0) / (y1 - y0)
            img = torch.where(m, (col[:, None, None] * shade).clamp(0, 1), img)
            p = _LAYOUT_VOCAB.index(ph)
            k = int(valid[i, p].sum())
            boxes[i, p, k], valid[i, p, k] = torch.tensor([x0, y0, x1, y1], dtype=torch.float32), True
        frames.append(img.clamp(0, 1))
    return torch.stack(frames), boxes, valid


def _layout_rows(valid):
    """(frame, phrase) index pairs of the phrases present in each frame: what a caller would query."""
    f, p = valid.any(-1).nonzero(as_tuple=True)
    return f, p


@pytest.fixture(scope="module")
def _layout_trained():
    """Trains on 200 synthetic 64² frames, 8 frames × all 9 phrases a step (absent phrases are negatives)."""
    torch.manual_seed(0)
    frames, boxes, valid = _layout_scenes(200, 64, seed=0)
    text, mask = _hashed_text(_LAYOUT_VOCAB)
    model = layout.Localiser(layout.LayoutConfig(image_size=64))
    opt = torch.optim.AdamW(model.parameters(), lr=4e-3, weight_decay=1e-4)
    g = torch.Generator().manual_seed(0)
    P = len(_LAYOUT_VOCAB)
    for _ in range(130):
        f = torch.randint(0, len(frames), (8,), generator=g)
        layout.train_step(model, opt, frames[f], text.expand(8, -1, -1, -1), mask.expand(8, -1, -1),
                          boxes[f], valid[f])
    return model.eval(), boxes[valid]


def test_layout_training_beats_prior_box(_layout_trained):
    model, train_boxes = _layout_trained
    frames, boxes, valid = _layout_scenes(60, 64, seed=1)
    f, p = _layout_rows(valid)
    text, mask = _hashed_text(_LAYOUT_VOCAB)
    pred, scores = model.detect(frames[f], text[p], mask[p], max_boxes=8)
    got = layout.box_metrics(pred, scores, boxes[f, p], valid[f, p])
    # Trivial baseline: the mean training box, once per row, fully confident.
    prior = train_boxes.mean(0).expand(len(f), 1, 4)
    base = layout.box_metrics(prior, torch.ones(len(f), 1), boxes[f, p], valid[f, p])
    # measured: recall 0.86, precision 0.90 (model seeds 1, 2: 0.79 / 0.82, 0.49 / 0.78) vs 0.005 / 0.006
    assert got["recall"] >= base["recall"] + 0.35, (got, base)
    assert got["precision"] >= base["precision"] + 0.5, (got, base)


def test_layout_phrase_decides_what_is_found(_layout_trained):
    model, _ = _layout_trained
    frames, boxes, valid = _layout_scenes(60, 64, seed=2)
    text, mask = _hashed_text(_LAYOUT_VOCAB)
    pred, _ = model.detect(frames, text.expand(60, -1, -1, -1), mask.expand(60, -1, -1), max_boxes=8)
    top = pred[:, :, 0]                                                   # (frames, phrases, 4)
    own, other = [], []
    for i in range(len(frames)):  # pairs of distinct object phrases present in the same frame
        present = [p for p in valid[i].any(-1).nonzero().flatten().tolist() if _LAYOUT_VOCAB[p] != "gripper"]
        for p in present:
            for q in present:
                if q != p:
                    own.append(layout.box_iou(top[i, p:p + 1], boxes[i, p][valid[i, p]]).max())
                    other.append(layout.box_iou(top[i, p:p + 1], boxes[i, q][valid[i, q]]).max())
    own, other = torch.stack(own), torch.stack(other)
    assert len(own) > 30
    # the best box for a phrase lies on that phrase's object far more often than on another object of the frame
    hit_own, hit_other = (own >= 0.5).float().mean(), (other >= 0.5).float().mean()
    assert hit_own >= hit_other + 0.4 and hit_other <= 0.15, (hit_own, hit_other)


def test_layout_multi_phrase_detect_matches_rows(_layout_trained):
    model, _ = _layout_trained
    frames = _layout_scenes(2, 64, seed=3)[0]
    text, mask = _hashed_text(["red cube", "gripper", "blue can"])
    b4, s4 = model.detect(frames, text.expand(2, -1, -1, -1), mask.expand(2, -1, -1), max_boxes=5)
    assert b4.shape == (2, 3, 5, 4) and s4.shape == (2, 3, 5)
    for p in range(3):
        b, s = model.detect(frames, text[p].expand(2, -1, -1), mask[p].expand(2, -1), max_boxes=5)
        assert torch.allclose(b, b4[:, p], atol=1e-4) and torch.allclose(s, s4[:, p], atol=1e-5)
    assert (b4[..., 0::2] >= 0).all() and (b4[..., 0::2] <= 64).all() and (b4[..., 1::2] <= 64).all()


def test_layout_decode_peaks_and_box_nms():
    """Two separate peaks of one phrase are two boxes; a second peak inside the same large box is dropped."""
    model = layout.Localiser(layout.LayoutConfig())
    out = torch.full((1, 5, 8, 8), -9.0)
    out[:, 1:3] = 0.0                                    # log size 0: 4×4-pixel boxes
    out[:, 3:] = 0.0                                     # offset sigmoid(0) = 0.5: cell centres
    out[0, 0, 1, 1], out[0, 0, 1, 5] = 3.0, 2.0          # two identical objects, far apart
    boxes, scores = model.decode(out, 32, 32, max_boxes=3)
    assert scores[0, :2].tolist() == pytest.approx([torch.sigmoid(torch.tensor(3.0)).item(),
                                                    torch.sigmoid(torch.tensor(2.0)).item()])
    assert torch.allclose(boxes[0, :2], torch.tensor([[4.0, 4, 8, 8], [20, 4, 24, 8]]))
    assert scores[0, 2] < 0.01
    out[0, 1:3, 5, 5] = math.log(8)                      # a large 32×32 box centred at (22, 22) ...
    out[0, 0, 5, 5], out[0, 0, 5, 3] = 4.0, 1.0          # ... with a weaker second peak inside it
    out[0, 1:3, 5, 3] = math.log(7)
    boxes, scores = model.decode(out, 32, 32, max_boxes=4)
    kept = boxes[0][scores[0] > 0.35]
    assert len(kept) == 3 and not (layout.box_iou(kept, kept).triu(1) > 0.5).any()


def test_layout_map_exact_cover_overlap_and_threshold():
    boxes = torch.tensor([[[0.0, 0.0, 4.0, 2.0],      # integer corners: exactly 4×2 pixels
                           [2.0, 1.0, 6.0, 3.0],      # overlaps the first on pixels (1, 2..3)
                           [5.4, 5.4, 6.6, 6.6],      # centres 5.5 and 6.5 lie inside: pixels (5..6, 5..6)
                           [0.0, 6.0, 8.0, 8.0]]])    # below the threshold: vanishes
    scores = torch.tensor([[0.5, 0.8, 0.9, 0.34]])
    m = layout.layout_map(boxes, scores, 8, 8)
    assert m.shape == (1, 1, 8, 8)
    want = torch.zeros(8, 8)
    want[0:2, 0:4] = 0.5
    want[1:3, 2:6] = 0.8
    want[5:7, 5:7] = 0.9
    assert torch.equal(m[0, 0], want)
    # leading dims, K = 0, and a threshold that keeps everything
    assert layout.layout_map(boxes.expand(3, 2, 4, 4), scores.expand(3, 2, 4), 8, 8).shape == (3, 2, 1, 8, 8)
    assert layout.layout_map(torch.zeros(2, 0, 4), torch.zeros(2, 0), 5, 7).abs().sum() == 0
    assert layout.layout_map(boxes, scores, 8, 8, threshold=0.0)[0, 0, 7, 0] == pytest.approx(0.34)


def test_layout_augment_boxes_stay_inside_and_probabilities_act():
    g = torch.Generator().manual_seed(0)
    x0y0 = torch.rand(500, 6, 2, generator=g) * 100
    boxes = torch.cat([x0y0, x0y0 + 4 + torch.rand(500, 6, 2, generator=g) * 60], -1).clamp(max=128)
    scores = torch.rand(500, 6, generator=g)
    b, s = layout.augment_boxes(boxes, scores, 128, 96, generator=g, p_translate=1, p_scale=1, p_insert=1)
    assert (b[..., 0] >= 0).all() and (b[..., 2] <= 96).all() and (b[..., 1] >= 0).all() and (b[..., 3] <= 128).all()
    assert (b[..., 2:] >= b[..., :2]).all()
    assert not torch.allclose(b, boxes)
    same = layout.augment_boxes(boxes, scores, 128, 128, p_translate=0, p_scale=0, p_delete=0, p_insert=0)
    assert torch.equal(same[0], boxes) and torch.equal(same[1], scores)
    _, gone = layout.augment_boxes(boxes, scores, 128, 128, p_delete=1, p_insert=0)
    assert gone.abs().sum() == 0
    bi, si = layout.augment_boxes(boxes, torch.zeros(500, 6), 128, 128, p_translate=0, p_scale=0, p_insert=1)
    assert ((si > 0.35).sum(-1) == 1).all()  # exactly one inserted box per row, above the threshold
    assert ((bi[..., 2:] - bi[..., :2]).prod(-1)[si > 0] > 0).all()
    with pytest.raises(ValueError, match="p_delete"):
        layout.augment_boxes(boxes, scores, 128, 128, p_delete=1.5)


def test_layout_group_boxes_and_metrics():
    names = ["red cube", "plate", "red cube", "gripper"]
    boxes = torch.arange(2 * 4 * 4, dtype=torch.float32).view(2, 4, 4)
    valid = torch.tensor([[True, True, False, True], [True, False, True, True]])
    phrases, gb, gv = layout.group_boxes(boxes, valid, names)
    assert phrases == ["red cube", "plate", "gripper"] and gb.shape == (2, 3, 2, 4) and gv.shape == (2, 3, 2)
    assert torch.equal(gb[1, 0], boxes[1, [0, 2]]) and gv[0, 0].tolist() == [True, False]
    assert gv[:, 1, 1].tolist() == [False, False] and gb[:, 1, 1].abs().sum() == 0
    vocab = ["blue can", "gripper", "plate", "red cube"]
    phrases, vb, vv = layout.group_boxes(boxes, valid, names, vocab=vocab)
    assert phrases == vocab and vb.shape == (2, 4, 2, 4) and not vv[:, 0].any()  # absent phrase: a negative
    assert torch.equal(vb[:, 3], gb[:, 0]) and torch.equal(vv[:, 2], gv[:, 1])
    with pytest.raises(ValueError, match="missing"):
        layout.group_boxes(boxes, valid, names, vocab=["plate"])
    gt = torch.tensor([[[0.0, 0, 10, 10], [20, 20, 30, 30]]])
    pred = torch.tensor([[[20.0, 20, 30, 31], [0, 0, 10, 10], [0, 0, 11, 10], [50, 50, 60, 60]]])
    m = layout.box_metrics(pred, torch.tensor([[0.9, 0.8, 0.7, 0.2]]), gt, torch.tensor([[True, True]]))
    assert (m["tp"], m["n_pred"], m["n_gt"]) == (2, 3, 2)  # the duplicate of box 0 is a false positive
    assert m["recall"] == 1.0 and m["precision"] == pytest.approx(2 / 3)


def test_layout_bad_inputs_raise_one_line():
    model = layout.Localiser(layout.LayoutConfig()).eval()
    text, mask = torch.randn(2, 3, 64), torch.ones(2, 3, dtype=torch.bool)
    frames = torch.rand(2, 3, 32, 32)
    cases = [((frames * 255).byte(), text, mask, "dtype"), (frames[:, :2], text, mask, "frames"),
             (frames[0], text, mask, "frames"), (frames, text[:0], mask[:0], "text"),
             (frames, text, torch.zeros(2, 3, dtype=torch.bool), "empty phrase"),
             (frames, torch.randn(2, 3, 32), mask, "text"), (frames, text, mask[:, :2], "mask")]
    for f, t, m, word in cases:
        with pytest.raises(ValueError, match=word) as e:
            model.detect(f, t, m)
        assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="empty phrase"):
        model.detect(frames[:0], text[:0], mask[:0])
    with pytest.raises(ValueError, match="scores"):
        layout.layout_map(torch.zeros(1, 3, 4), torch.zeros(1, 2), 8, 8)
    with pytest.raises(ValueError, match="gt_boxes"):
        model.loss(frames, text, mask, torch.zeros(2, 2, 4), torch.zeros(2, 3, dtype=torch.bool))


def test_layout_train_step_one_phrase_a_row_and_negatives():
    """The (B,L,D) form ssi.py's loop uses: a finite loss, and all-False rows (negatives) are fine."""
    torch.manual_seed(0)
    model = layout.Localiser(layout.LayoutConfig(image_size=32))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    text, mask = _hashed_text(["red cube", "gripper", "blue can"])
    boxes = torch.tensor([[[4.0, 4, 12, 12], [0, 0, 0, 0]]] * 3)
    valid = torch.tensor([[True, False], [False, False], [True, True]])
    losses = [layout.train_step(model, opt, torch.rand(3, 3, 32, 32), text, mask, boxes, valid) for _ in range(2)]
    assert all(torch.isfinite(torch.tensor(losses))) and model.training


def test_layout_bench_reports_what_it_ran_and_restores_the_threads():
    old = torch.get_num_threads()
    r = layout.bench(image_size=64, phrases=2, reps=3, threads=1)
    assert (r["phrases"], r["threads"], r["image_size"]) == (2, 1, 64) and torch.get_num_threads() == old
    assert r["ms_min"] <= r["ms_per_frame"]   # the least disturbed repeat and the median


def test_layout_grounding_dino_backend_tiny():
    transformers = pytest.importorskip("transformers")
    words = ["[PAD]", "[UNK]", "[CLS]", "[SEP]", "[MASK]", ".", "red", "blue", "cube", "gripper"]
    tok = transformers.BertTokenizerFast(vocab={w: i for i, w in enumerate(words)})
    cfg = transformers.GroundingDinoConfig(
        backbone_config=transformers.SwinConfig(image_size=64, patch_size=4, embed_dim=8, depths=[1, 1],
                                                num_heads=[1, 1], window_size=4, out_features=["stage1", "stage2"]),
        text_config=transformers.BertConfig(vocab_size=len(words), hidden_size=16, num_hidden_layers=1,
                                            num_attention_heads=1, intermediate_size=16, max_position_embeddings=32),
        num_queries=10, encoder_layers=1, decoder_layers=2, d_model=32, encoder_ffn_dim=32, decoder_ffn_dim=32,
        encoder_attention_heads=2, decoder_attention_heads=2, num_feature_levels=2, encoder_n_points=1,
        decoder_n_points=1, max_text_len=32)
    torch.manual_seed(0)
    backend = layout.GroundingDinoBackend(transformers.GroundingDinoForObjectDetection(cfg), tok, resize=64)
    boxes, scores = backend.detect(torch.rand(2, 3, 48, 64), ["red cube", "gripper"], max_boxes=12)
    assert boxes.shape == (2, 12, 4) and scores.shape == (2, 12)  # 10 queries, padded to 12
    assert (scores[:, :10] > 0).all() and (scores[:, 10:] == 0).all() and (scores[:, :-1] >= scores[:, 1:]).all()
    assert (boxes[..., 0::2] <= 64).all() and (boxes[..., 1::2] <= 48).all() and (boxes >= 0).all()
    assert layout.layout_map(boxes, scores, 48, 64).shape == (2, 1, 48, 64)
    with pytest.raises(ValueError, match="phrases"):
        backend.detect(torch.rand(2, 3, 48, 64), ["red cube", ""])


# ==============================================================================================================
# motion

# Tests of motion.py (ICMP): shapes, sampling, augmentation, LK ground truth, training from action-free data.


_MOTION_COLOURS = {"red": (0.95, 0.1, 0.1), "green": (0.1, 0.85, 0.1), "blue": (0.1, 0.2, 0.95)}


_MOTION_DIRS = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "up": (0.0, -1.0), "down": (0.0, 1.0)}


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
    text, mask = _hashed_text(texts)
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
    text, mask = _hashed_text([episode["instruction"]] * n)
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


# ==============================================================================================================
# planner

# Tests of planner.py (the Diffusion Action Planner) on synthetic tensors.


def _planner_small(**kw) -> planner.PlannerConfig:
    """A cheap shape with every modality on, for the shape and error tests."""
    base = dict(image_size=32, depth_size=8, layout_size=8, depth_channels=8, grid=4, n_points=4, track_horizon=16,
                width=32, heads=4, layers=1, mlp_ratio=2, feat_dim=16, rgb_base=8, down_dims=(16, 32),
                step_embed_dim=16, proprio_dim=5, text_dim=8)
    return planner.PlannerConfig.cpu(**{**base, **kw})


def _planner_obs(cfg, B, rgb_hw=40, dhw=6):
    """Inputs at sizes other than the config's, to exercise the resizing."""
    To, V = cfg.n_obs_steps, cfg.views
    obs = {"rgb": torch.rand(B, To, V, 3, rgb_hw, rgb_hw), "depth": torch.randn(B, To, V, cfg.depth_channels, dhw, dhw),
           "layout": torch.rand(B, To, V, 1, 16, 16), "tracks": torch.rand(B, To, V, cfg.n_points, cfg.track_horizon, 2),
           "proprio": torch.randn(B, To, cfg.proprio_dim)}
    if cfg.text_dim:
        obs["text"] = torch.randn(B, To, cfg.text_dim)
    return obs


# ------------------------------------------------------------------------------------------------- shapes, variants
@pytest.mark.parametrize("variant", sorted(planner.VARIANTS))
def test_planner_shapes_every_variant(variant):
    torch.manual_seed(0)
    cfg = _planner_small(**planner.VARIANTS[variant])
    model = planner.DAP(cfg)
    obs = {k: v for k, v in _planner_obs(cfg, 3).items() if k in model.expected_shapes()}
    s = model.encode(obs)
    assert s.shape == (3, cfg.n_obs_steps * (cfg.width + cfg.width + cfg.proprio_dim))   # CLS ‖ instruction ‖ proprio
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
    assert set(dp.expected_shapes()) == {"rgb", "text", "proprio"}
    assert count(planner.DAP(_planner_small(text_dim=0)), "text_mlp") == 0 < count(full, "text_mlp")


def test_planner_presets():
    paper, cpu = planner.PlannerConfig.paper(), planner.PlannerConfig.cpu(proprio_dim=17)
    assert (paper.image_size, paper.grid, paper.width, paper.layers, paper.num_train_steps) == (128, 8, 128, 7, 100)
    assert (cpu.views, cpu.n_obs_steps, cpu.horizon, cpu.n_action_steps, cpu.action_dim) == (2, 2, 16, 12, 7)
    assert cpu.proprio_dim == 17 and cpu.ema_power == 0.75 and cpu.ema_max == 0.9999
    assert paper.bf16 and not cpu.bf16 and "bf16" not in paper.arch()   # a training choice: weights load either way
    with pytest.raises(ValueError, match="unknown PlannerConfig field"):
        planner.PlannerConfig.cpu(widht=3)
    with pytest.raises(ValueError, match="at least one"):
        planner.PlannerConfig.cpu(use_rgb=False, use_depth=False, use_layout=False, use_tracks=False)


@pytest.mark.parametrize("cin,cout,k,stride,pad", [(512, 32, 5, 1, 2), (1024, 64, 3, 2, 1), (2048, 7, 1, 1, 0),
                                                     (7, 48, 5, 1, 2)])
def test_planner_conv1d_as_a_product_equals_torch_conv1d(cin, cout, k, stride, pad):
    """The U-Net's im2col convolution gives nn.Conv1d's outputs and gradients with the same weights."""
    torch.manual_seed(0)
    ref, mine = torch.nn.Conv1d(cin, cout, k, stride, pad), planner._Conv1d(cin, cout, k, stride, pad)
    mine.load_state_dict(ref.state_dict())
    x = torch.randn(3, cin, 16, requires_grad=True)
    y_ref, y = ref(x), mine(x)
    assert y.shape == y_ref.shape and torch.allclose(y, y_ref, atol=1e-5)
    g_ref = torch.autograd.grad(y_ref.square().sum(), [x, ref.weight, ref.bias])
    g = torch.autograd.grad(y.square().sum(), [x, mine.weight, mine.bias])
    assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(g, g_ref))


# ------------------------------------------------------------------------------------------------------- scheduler
def test_planner_mish_equals_torch_mish_in_value_and_gradient():
    x = torch.cat([torch.linspace(-60, 60, 241), torch.randn(1000) * 4]).double().requires_grad_()
    w = torch.randn_like(x)
    (planner.Mish()(x) * w).sum().backward()
    ours, x.grad = x.grad, None
    (F.mish(x) * w).sum().backward()
    assert torch.allclose(ours, x.grad, atol=1e-10)
    with torch.no_grad():   # the path sampling and traces take
        assert torch.allclose(planner.Mish()(x), F.mish(x), atol=1e-10)


def test_planner_spatial_softmax_finds_a_bright_spot_between_cells():
    S = 16
    ys, xs = torch.meshgrid(torch.arange(S).float(), torch.arange(S).float(), indexing="ij")
    spot = torch.exp(-((xs - 10.5) ** 2 + (ys - 3.0) ** 2))[None, None]    # peak between two columns, one row
    head = planner.SpatialSoftmax(1, 1)
    with torch.no_grad():
        head.proj.weight.fill_(50.0), head.proj.bias.zero_()
        xy = head(spot)[0, 0]
    step = 2 / (S - 1)   # [-1, 1] over the cell centres
    assert torch.allclose(xy, torch.tensor([-1 + 10.5 * step, -1 + 3.0 * step]), atol=0.02)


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
def _planner_toy_data(n, g, horizon=8, action_dim=2, via="tracks"):
    """The condition is the direction the tracked points move (right, left, down) — or, via="text", one of three
    fixed instruction vectors while the points stand still, or via="state", one of three privileged state vectors
    and no tracks; its chunk is a fixed smooth curve, and for condition 2
    one of two mirrored curves at random (bimodal). Actions in real units (~0.05)."""
    k = torch.linspace(0, 1, horizon)[:, None]
    d = torch.arange(action_dim)[None].float()
    curve = lambda phase, amp: amp * torch.sin(2 * math.pi * (k * 0.7 + d * 0.13 + phase))  # noqa: E731
    modes = torch.stack([curve(0.0, 0.05), curve(0.5, 0.05), curve(0.25, 0.04), -curve(0.25, 0.04)])
    cond = torch.randint(0, 3, (n,), generator=g)
    which = torch.where(cond == 2, 2 + torch.randint(0, 2, (n,), generator=g), cond)
    actions = modes[which] + 0.002 * torch.randn(n, horizon, action_dim, generator=g)
    start = torch.rand(n, 1, 1, 4, 1, 2, generator=g) * 0.5 + 0.25
    step = torch.tensor([[0.2, 0.0], [-0.2, 0.0], [0.0, 0.2]])[cond].view(n, 1, 1, 1, 1, 2) * (via == "tracks")
    tracks = (start + step * torch.linspace(0, 1, 16).view(1, 1, 1, 1, 16, 1)).expand(n, 2, 1, 4, 16, 2)
    obs = {"tracks": tracks.contiguous()} if via != "state" else {}
    if via == "state":
        g3 = torch.Generator().manual_seed(4)
        obs["state"] = (torch.rand(3, 12, generator=g3)[cond] + 0.01 * torch.randn(n, 12, generator=g3))[:, None] \
            .expand(n, 2, 12).contiguous()
    if via == "text":
        # three instruction vectors 98% alike, as the suites' instructions (they share most of their words)
        g3 = torch.Generator().manual_seed(3)
        vec = torch.randn(16, generator=g3) + 0.02 * torch.randn(3, 16, generator=g3)
        obs["text"] = vec[cond][:, None].expand(n, 2, 16)
    return obs, actions, cond, modes


@pytest.mark.parametrize("via,bf16", [("tracks", False), ("text", False), ("state", False), ("state", True)])
def test_planner_learns_conditional_and_bimodal_chunks(via, bf16):
    if bf16 and not planner.bf16_supported():
        pytest.skip("this CPU has no bf16 matrix units (bf16 training falls back to float32)")
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    cfg = planner.PlannerConfig.cpu(views=1, use_rgb=False, use_depth=False, use_layout=False,
                                    use_tracks=via != "state", n_points=4, horizon=8, n_action_steps=4, action_dim=2,
                                    proprio_dim=0, width=64, heads=4, layers=1, mlp_ratio=2, down_dims=(32, 64),
                                    step_embed_dim=32, lr=3e-3, warmup=20, text_dim=16 if via == "text" else 0,
                                    state_dim=12 if via == "state" else 0, bf16=bf16)
    model = planner.DAP(cfg)
    obs, actions, _, _ = _planner_toy_data(2048, g, via=via)
    model.set_normalizer(actions, text=obs["text"][:, 0] if via == "text" else None,
                         state=obs["state"][:, 0] if via == "state" else None)
    steps = 250
    opt, sched = planner.make_optimizer(model, total_steps=steps)
    losses = []
    for _ in range(steps):
        idx = torch.randint(0, 2048, (128,), generator=g)
        losses.append(planner.train_step(model, None, opt, sched, {k: v[idx] for k, v in obs.items()}, actions[idx]))
    first, last = sum(losses[:10]) / 10, sum(losses[-30:]) / 30
    assert last < 0.3 * first, (first, last)

    n = 150
    test_obs, _, cond, modes = _planner_toy_data(n, torch.Generator().manual_seed(7), via=via)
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


def test_planner_bf16_training_step_autocasts_the_forward_and_keeps_float32_weights():
    if not planner.bf16_supported():
        pytest.skip("this CPU has no bf16 matrix units")
    g = torch.Generator().manual_seed(0)
    obs, actions, _, _ = _planner_toy_data(64, g, via="tracks")
    losses, dtypes = {}, {}
    for bf16 in (False, True):
        torch.manual_seed(0)
        cfg = planner.PlannerConfig.cpu(views=1, use_rgb=False, use_depth=False, use_layout=False, n_points=4,
                                        horizon=8, n_action_steps=4, action_dim=2, proprio_dim=0, text_dim=0,
                                        down_dims=(32, 64), bf16=bf16)
        model = planner.DAP(cfg)
        model.set_normalizer(actions)
        seen = set()
        model.unet.final.register_forward_hook(lambda m, i, o: seen.add(o.dtype))
        opt, sched = planner.make_optimizer(model, total_steps=10)
        torch.manual_seed(1)
        losses[bf16] = planner.train_step(model, None, opt, sched, obs, actions)
        dtypes[bf16] = seen | {p.dtype for p in model.parameters()} | {p.grad.dtype for p in model.parameters()}
    assert dtypes == {False: {torch.float32}, True: {torch.bfloat16, torch.float32}}
    assert losses[True] != losses[False] and abs(losses[True] - losses[False]) < 0.05 * losses[False], losses


# ------------------------------------------------------------------------------------------------------- bad input
def test_planner_traced_sampling_matches_the_module_after_weight_updates():
    torch.manual_seed(0)
    cfg = _planner_small()
    model, other = planner.DAP(cfg).eval(), planner.DAP(cfg)
    obs = _planner_obs(cfg, 2)

    def eager():
        s = model.encode(obs)
        x_T = torch.randn((2, cfg.horizon, cfg.action_dim), generator=torch.Generator().manual_seed(5))
        with torch.no_grad():
            x0 = model.scheduler.sample(lambda x, t: model.unet(x, t, s), x_T, 8, "ddim")
        return model.unnormalize_actions(x0)
    for _ in range(2):   # the second pass runs the traces made by the first, after new weights and normalisers
        got = model.predict_action(obs, 8, "ddim", torch.Generator().manual_seed(5))
        assert torch.allclose(got, eager(), atol=1e-5)
        model.load_state_dict(other.state_dict())
        model.set_normalizer(torch.rand(10, 7) * 3, obs["proprio"].flatten(0, 1) * 5, obs["text"].flatten(0, 1) + 1)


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
        model.set_normalizer(torch.rand(10, 7), torch.rand(10, 4), torch.rand(10, 8))
    with pytest.raises(ValueError, match="text"):
        model.set_normalizer(torch.rand(10, 7), torch.rand(10, 5))


def test_planner_state_dict_roundtrip_and_foreign_refused():
    cfg = _planner_small()
    model = planner.DAP(cfg)
    model.set_normalizer(torch.rand(50, 7) * 3, torch.rand(50, 5), torch.rand(50, 8))
    buf = io.BytesIO()
    torch.save(model.state_dict(), buf)
    buf.seek(0)
    sd = torch.load(buf, weights_only=True)
    other = planner.DAP(cfg)
    other.load_state_dict(sd)
    assert torch.equal(other.action_scale, model.action_scale)          # the normaliser travels with the weights
    assert torch.equal(other.proprio_offset, model.proprio_offset) and torch.equal(other.text_scale, model.text_scale)
    obs = _planner_obs(cfg, 2)
    g = lambda: torch.Generator().manual_seed(5)   # noqa: E731
    assert torch.allclose(model.predict_action(obs, 4, generator=g()), other.predict_action(obs, 4, generator=g()))
    with pytest.raises(ValueError, match=r"another config: width 32 \(file\) vs 64 \(model\)"):
        planner.DAP(_planner_small(width=64)).load_state_dict(sd)
    with pytest.raises(ValueError, match="use_rgb True .file. vs False .model."):
        planner.DAP(_planner_small(use_rgb=False)).load_state_dict(sd)
    with pytest.raises(ValueError, match="not a planner.DAP state_dict"):
        model.load_state_dict({k: v for k, v in sd.items() if k != "_extra_state"})
    # training-only fields may differ (the normaliser's fit travels in its buffers)
    planner.DAP(_planner_small(lr=1.0, n_action_steps=4, start_span=0.02)).load_state_dict(sd)


def test_planner_normalizer_maps_to_unit_range():
    model = planner.DAP(_planner_small())
    a = torch.rand(100, 16, 7) * torch.tensor([0.1, 0.1, 0.1, 0.5, 0.5, 0.5, 2.0]) - 0.05
    a[..., 5] = 0.3                                                                  # a constant dimension
    model.set_normalizer(a, torch.randn(100, 5), torch.randn(10, 8))
    n = model.normalize_actions(a)
    assert n[..., :5].min() == pytest.approx(-1, abs=1e-5) and n[..., :5].max() == pytest.approx(1, abs=1e-5)
    assert torch.allclose(n[..., 5], torch.zeros(()))                                # centred, not blown up
    assert torch.allclose(model.unnormalize_actions(n), a, atol=1e-6)


def test_planner_normalizer_bounds_the_gain_of_narrow_observation_dimensions():
    cfg = _planner_small(state_dim=3, obs_min_span=0.2)
    s = torch.stack([torch.rand(50) * 0.3, 1 - torch.rand(50) * 2e-4, torch.rand(50) * 0.02 + 0.5], -1)  # a can's cos(yaw)
    fit = (torch.rand(50, 7), torch.rand(50, cfg.proprio_dim), torch.rand(10, cfg.text_dim), s)
    plain = planner.DAP(_planner_small(state_dim=3))   # the image planners' default: plain min-max
    plain.set_normalizer(*fit)
    assert (s * plain.state_scale + plain.state_offset).abs().max() == pytest.approx(1, abs=1e-4)
    assert plain.state_scale[1] > 1000
    model = planner.DAP(cfg)
    model.set_normalizer(*fit)
    n = s * model.state_scale + model.state_offset
    assert n[:, 0].min() == pytest.approx(-1, abs=1e-5) and n[:, 0].max() == pytest.approx(1, abs=1e-5)  # wide: min-max
    assert model.state_scale[1:].tolist() == pytest.approx([2 / cfg.obs_min_span] * 2)   # narrow: the floor's gain
    assert n[:, 1:].abs().max() < 0.2 and n[:, 1:].std(0).min() > 0   # centred, still ordered
    tipped = torch.tensor([0.1, -1.0, 0.5]) * model.state_scale + model.state_offset   # cos(yaw) 1 -> -1
    assert tipped.abs().max() <= 2 * 2 / cfg.obs_min_span + 1e-4


def test_planner_fit_state_to_starts_spreads_each_tasks_start_configurations_over_the_unit_range():
    """The object positions refitted on the episodes' first states: the ±1.5 cm spread within a task's starts
    spans two units, as [-1, 1] does, where the every-step fit, spanning the object's travel, and the suite-wide fit,
    spanning where each task puts the object, leave it a tenth of that; the floor bounds the gain of a position that
    hardly varies between starts, and the other dimensions keep set_normalizer's fit."""
    cfg = _planner_small(state_dim=4, obs_min_span=0.2, start_span=0.02)
    g = torch.Generator().manual_seed(0)
    task = torch.arange(20) // 10                                                 # two tasks, ten episodes each
    start = torch.stack([0.4 + 0.2 * task + 0.03 * torch.rand(20, generator=g),    # the object 20 cm apart
                         torch.full((20,), 0.1) + 1e-3 * torch.rand(20, generator=g),
                         torch.rand(20, generator=g), torch.rand(20, generator=g)], -1)
    steps = torch.cat([start, start + torch.tensor([0.3, 0.0, 0.5, 0.5])])          # the object carried 30 cm
    model = planner.DAP(cfg)
    model.set_normalizer(torch.rand(40, 7), torch.rand(40, cfg.proprio_dim), torch.rand(40, cfg.text_dim), steps)
    before = (model.state_scale.clone(), model.state_offset.clone())
    assert (start[:10, 0] * before[0][0] + before[1][0]).std() < 0.1
    model.fit_state_to_starts(start, [0, 1], task)
    n = start * model.state_scale + model.state_offset
    reach = torch.stack([n[task == t, 0].max() - n[task == t, 0].min() for t in (0, 1)])
    assert reach.mean() == pytest.approx(2, abs=1e-4) and reach.min() > 1.5       # each task's spread: two units
    assert n[:, 0].max() + n[:, 0].min() == pytest.approx(0, abs=1e-4)             # centred on all the starts
    assert model.state_scale[1] == pytest.approx(2 / 0.02) and n[:, 1].abs().max() < 0.1   # floored, centred
    assert torch.equal(model.state_scale[2:], before[0][2:]) and torch.equal(model.state_offset[2:], before[1][2:])
    suite = planner.DAP(_planner_small(state_dim=4, obs_min_span=0.2, start_span=0.02, start_fit="suite"))
    suite.set_normalizer(torch.rand(40, 7), torch.rand(40, cfg.proprio_dim), torch.rand(40, cfg.text_dim), steps)
    suite.fit_state_to_starts(start, [0, 1])                                       # no task needed
    m = start * suite.state_scale + suite.state_offset
    assert m[:, 0].min() == pytest.approx(-1, abs=1e-5) and m[:, 0].max() == pytest.approx(1, abs=1e-5)
    assert (m[:10, 0].max() - m[:10, 0].min()) < 0.4                               # one task's spread: a fifth
    with pytest.raises(ValueError, match=r"start expected \(E, 4\)"):
        model.fit_state_to_starts(start[:, :3], [0], task)
    with pytest.raises(ValueError, match="needs task"):
        model.fit_state_to_starts(start, [0])
    with pytest.raises(ValueError, match="start_span is 0"):
        planner.DAP(_planner_small(state_dim=4)).fit_state_to_starts(start, [0], task)
    with pytest.raises(ValueError, match="start_fit 'box' must be one of"):
        _planner_small(start_fit="box")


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
    cfg = _planner_small(**planner.VARIANTS["dp"], n_action_steps=8, text_dim=0)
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
    fewer = planner.Policy(spy, num_steps=4, n_action_steps=3)   # an eval-time override: replans every 3 actions
    out = [fewer.act(step(i)) for i in range(7)]
    assert len(spy.seen) == 6 and [a[0].item() for a in out[:4]] == [401, 402, 403, 501]
    with pytest.raises(ValueError, match=r"n_action_steps 16: expected 1\.\.15"):
        planner.Policy(spy, n_action_steps=16)
    with pytest.raises(ValueError, match=r"obs\['rgb'\]: expected shape \(2, 3, H, W\)"):
        pol.act({"rgb": torch.rand(2, 3, 8), "proprio": torch.rand(5)})
    with pytest.raises(ValueError, match=r"obs\['proprio'\]: expected shape \(1, 5\)"):   # a batch of one env
        planner.Policy(spy).act({"rgb": torch.rand(1, 2, 3, 8, 8), "proprio": torch.rand(5)})


def test_planner_policy_batch_rows_act_as_their_envs_alone():
    """B envs in lockstep, one plan call for all: each row's actions are what its env's own Policy gives — DDIM
    deterministically, DDPM from the row's own generator — and rows dropped by keep() leave the others unchanged."""
    torch.manual_seed(0)
    cfg = _planner_small(n_action_steps=3)
    model = planner.DAP(cfg)
    steps = [{k: v[:, 0] for k, v in _planner_obs(cfg, 3, rgb_hw=32, dhw=8).items()} for _ in range(8)]
    seeds = (5, 6, 7)
    for method in ("ddim", "ddpm"):
        batch = planner.Policy(model, 4, method, [torch.Generator().manual_seed(s) for s in seeds])
        acts = [batch.act(s) for s in steps[:4]]
        batch.keep(torch.tensor([True, False, True]))                  # env 1 ended after four steps
        acts += [torch.stack([a[0], torch.full_like(a[0], float("nan")), a[1]]) for a in
                 (batch.act({k: v[[0, 2]] for k, v in s.items()}) for s in steps[4:])]
        acts = torch.stack(acts)                                       # (8, 3, 7)
        for r, seed in enumerate(seeds):
            one = planner.Policy(model, 4, method, torch.Generator().manual_seed(seed))
            alone = torch.stack([one.act({k: v[r] for k, v in s.items()}) for s in steps[:4 if r == 1 else 8]])
            assert torch.allclose(acts[:len(alone), r], alone, atol=1e-5), (method, r)
        assert not torch.allclose(acts[:, 0], acts[:, 2])              # the rows' own inputs and noise


def test_planner_policy_resolves_lazy_steps_only_for_plans():
    cfg = _planner_small(**planner.VARIANTS["dp"], n_action_steps=8, text_dim=0)
    spy = _PlannerSpy(cfg)
    pol = planner.Policy(spy, num_steps=4)
    calls = []

    def lazy(i):
        def f():
            calls.append(i)
            return {"rgb": torch.full((2, 3, 8, 8), float(i)), "proprio": torch.full((5,), float(i))}
        return f
    out, resolved_by = [], []
    for i in range(17):
        out.append(pol.act(lazy(i)))
        resolved_by.append(list(calls))
    assert calls == [0, 7, 8, 15, 16]            # plans at steps 0, 8, 16 read steps (0, 0), (7, 8), (15, 16)
    assert resolved_by[7] == [0, 7] and resolved_by[6] == [0]    # step 7 perceived as it arrives, not at the plan
    assert spy.seen[1]["rgb"][0, 0].eq(7).all() and spy.seen[1]["rgb"][0, 1].eq(8).all()
    assert [a[0].item() for a in out[8:16]] == [200 + 1 + j for j in range(8)]


def test_planner_policy_runs_real_model():
    torch.manual_seed(0)
    cfg = _planner_small()
    pol = planner.Policy(planner.DAP(cfg), num_steps=2, generator=torch.Generator().manual_seed(0))
    obs = {k: v[0, 0] for k, v in _planner_obs(cfg, 1).items()}
    plans = []
    predict = pol.model.predict_action
    pol.model.predict_action = lambda *a, **k: plans.append(1) or predict(*a, **k)
    acts = torch.stack([pol.act(obs) for _ in range(9)])
    assert acts.shape == (9, 7) and torch.isfinite(acts).all()
    assert len(plans) == -(-9 // cfg.n_action_steps)   # one plan per n_action_steps actions, queued in between


def test_planner_bench_keys():
    r = planner.bench(_planner_small(), batch=4, repeats=1)
    assert set(r) >= {"params", "train_samples_per_s", "chunk_ms_ddim16", "chunk_ms_ddpm100", "threads"}
    assert r["params"] == sum(p.numel() for p in planner.DAP(_planner_small()).parameters())
    assert r["threads"] == torch.get_num_threads()


def test_bench_eval_spreads_its_rollouts_over_worker_processes():
    steps, seconds = ssi.eval_steps(1, 1, 1)
    assert steps == sim.make_env("spatial", 1, render=False).max_steps and seconds > 0   # random weights: the limit
    assert ssi.eval_steps_per_s(1, 2, episodes=2) > 0


def test_bench_json_names_the_machine_it_measured(capsys):
    n = torch.get_num_threads()
    try:
        assert ssi.main(["bench", "--perception", "--threads", "1"]) == 0
    finally:
        torch.set_num_threads(n)
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert f"cores, {torch.backends.cpu.get_cpu_capability()}, torch" in last["machine"] and last["threads"] == 1
    assert all(last[k] > 0 for k in ("depth_ms", "layout_ms", "motion_ms"))


# ==============================================================================================================
# ssi

ROOT = os.path.dirname(os.path.abspath(__file__))


TINY = ["--suite", "goal", "--tasks", "2", "--demos", "2", "--videos", "2", "--perception-steps", "20"]


def _cli(args, cwd, timeout=600, module=("ssi.py",), threads=2):
    env = {**os.environ, "OMP_NUM_THREADS": str(threads), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, *[os.path.join(ROOT, m) if m.endswith(".py") else m for m in module],
                           *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def _ssi_tiny_run(tmp_path_factory):
    """The issue's tiny end-to-end run through the CLI: train (all stages) then eval."""
    cwd = tmp_path_factory.mktemp("e2e")
    r = _cli(["train", *TINY, "--steps", "20", "--out", "runs/tiny"], cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    return cwd


def test_ssi_composer_runs_traced_modules_that_match_them_and_follow_new_weights():
    torch.manual_seed(0)
    cfgs = ssi.module_configs(ssi.TrainConfig())
    nets = depth.DepthNet(cfgs["depth"]), layout.Localiser(cfgs["layout"]), motion.TrackTransformer(cfgs["motion"])
    composer = ssi.PerceptionComposer(*nets, n_points=8, boxes_per_phrase=3)
    frames = torch.rand(2, 2, 3, 128, 128)
    phrases = [["red cube", "bowl"], ["plate"]]
    instructions = ["put the red cube in the bowl", "push the plate"]

    def eager():
        tok, msk = ssi.text_features([p for r in (("red cube", "bowl"), ("plate", "plate")) for p in r])
        boxes, scores = nets[1].detect(frames.flatten(0, 1), tok.view(2, 2, *tok.shape[1:]).repeat_interleave(2, 0),
                                       msk.view(2, 2, -1).repeat_interleave(2, 0), max_boxes=3)
        itok, imsk = ssi.text_features(instructions)
        lmap = layout.layout_map(boxes.reshape(2, 2, 6, 4), scores.reshape(2, 2, 6), 128, 128)
        pts = motion.sample_points(lmap.flatten(0, 1), 8, "hybrid", generator=torch.Generator().manual_seed(1))
        tracks = nets[2].predict(frames.flatten(0, 1), itok.repeat_interleave(2, 0), imsk.repeat_interleave(2, 0),
                                 lmap.flatten(0, 1), pts)
        return nets[0](frames)[0], boxes.reshape(2, 2, 6, 4), lmap, tracks.reshape(2, 2, 8, -1, 2)
    for _ in range(2):   # the second pass runs the first pass's traces, after new weights
        out = composer(frames, instructions, phrases, generator=torch.Generator().manual_seed(1))
        want = eager()
        for got, ref in zip((out["depth"], out["boxes"], out["layout"], out["tracks"]), want):
            assert got.shape == ref.shape and torch.allclose(got, ref, atol=1e-5)
        for net in nets:
            net.load_state_dict({k: v + 0.01 * torch.randn_like(v) if v.is_floating_point() else v
                                 for k, v in net.state_dict().items()})


def test_ssi_text_features_deterministic_and_word_sensitive():
    a, ma = ssi.text_features(["put the red cube on the plate", "open the drawer"])
    b, _ = ssi.text_features(["put the red cube on the plate", "open the drawer"])
    assert torch.equal(a, b) and a.shape == (2, 7, ssi.TEXT_DIM)
    assert ma.tolist() == [[True] * 7, [True] * 3 + [False] * 4]
    c, _ = ssi.text_features(["put the blue cube on the plate"])
    d = (a[0] - c[0]).norm(dim=-1)
    assert d[2] > 0.5 and float(d[[0, 1, 3, 4, 5, 6]].max()) == 0.0   # only the changed word moves
    with pytest.raises(ValueError, match="non-empty"):
        ssi.text_features([""])


def test_ssi_eval_seeds_never_overlap_demo_seeds():
    demo = {ssi.demo_seed(k, i, s) for k in range(10) for i in range(1000) for s in range(3)}
    ev = {ssi.eval_seed(k, i, s) for k in range(10) for i in range(1000) for s in range(3)}
    assert len(demo) == len(ev) == 30000 and not demo & ev



def test_ssi_recollected_demonstrations_get_a_new_perception_folder(tmp_path):
    tc, tasks = ssi.TrainConfig(suite="goal", demos=1, videos=1, held_out=1), [0, 1]
    data = tmp_path / "goal_panda"
    data.mkdir()
    for k in tasks:
        for i in range(3):
            (data / f"{sim.SUITES['goal'][k].name}-{i}.pt").write_bytes(b"x" * 10)
    first = ssi.perception_dir(tc, tasks, str(tmp_path))
    assert ssi.perception_dir(tc, tasks, str(tmp_path)) == first
    (data / f"{sim.SUITES['goal'][1].name}-2.pt").write_bytes(b"x" * 11)   # not one perception reads
    assert ssi.perception_dir(tc, tasks, str(tmp_path)) == first
    (data / f"{sim.SUITES['goal'][1].name}-1.pt").write_bytes(b"x" * 11)   # re-collected
    assert ssi.perception_dir(tc, tasks, str(tmp_path)) != first


def test_ssi_perception_videos_from_other_embodiments_are_measured_on_the_target_robot(tmp_path):
    """The paper's cross-embodiment protocol (§IV-C): perception learns from videos of the robots --video-robots
    names, shared evenly; the planner's demonstrations and perception's held-out test videos stay the target's."""
    tasks, name = [0, 1], [t.name for t in sim.SUITES["spatial"][:2]]
    for robot, n in (("panda", 15), ("arx5", 4), ("hand", 4)):
        (tmp_path / f"spatial_{robot}").mkdir()
        for k in tasks:
            for i in range(n):
                (tmp_path / f"spatial_{robot}" / f"{name[k]}-{i}.pt").write_bytes(b"x")

    def files(**kw):
        tc = ssi.TrainConfig(demos=3, held_out=2, **kw)
        train, test = ssi.perception_files(tc, tasks, str(tmp_path))
        assert test == [(str(tmp_path / "spatial_panda" / f"{name[k]}-{i}.pt"), k) for k in tasks for i in (3, 4)]
        return {(os.path.basename(os.path.dirname(p)), int(p.rsplit("-", 1)[1][:-3]), k) for p, k in train}, tc
    own, tc_own = files(videos=3)                                           # the target's own: its demonstrations
    assert own == {("spatial_panda", i, k) for i in range(3) for k in tasks}
    zero, tc_zero = files(videos=6, video_robots="arx5,hand")               # zero-shot: none of the target's
    assert zero == {(f"spatial_{r}", i, k) for r in ("arx5", "hand") for i in range(3) for k in tasks}
    few, tc_few = files(videos=7, video_robots="arx5,hand,panda")           # the remainder goes to the first
    assert few == {("spatial_arx5", i, k) for i in range(3) for k in tasks} | \
        {(f"spatial_{r}", i, k) for r in ("hand", "panda") for i in range(2) for k in tasks}
    full, tc_full = files(videos=8)                                         # the target's, skipping its test videos
    assert full == {("spatial_panda", i, k) for i in (0, 1, 2, 5, 6, 7, 8, 9) for k in tasks}
    assert ssi.episodes_needed(tc_zero) == {"panda": 5, "arx5": 3, "hand": 3}
    assert ssi.episodes_needed(tc_full) == {"panda": 10}
    assert ssi.episodes_needed(ssi.TrainConfig(variant="dp", videos=50, video_robots="ur5")) == {"panda": 10}
    dirs = [ssi.perception_dir(tc, tasks, str(tmp_path)) for tc in (tc_own, tc_zero, tc_few, tc_full)]
    assert len(set(dirs)) == 4 and os.path.basename(dirs[1]).startswith("spatial-arx5+hand-")
    names = [ssi.perception_name(tc) for tc in (ssi.TrainConfig(), tc_zero, tc_full)]
    assert names[0] == "depth500-layout750-motion3500" and names[1].endswith("-videos:arx5×3,hand×3")
    assert names[2].endswith("-videos:panda×8")
    with pytest.raises(ValueError, match=r"spatial_arx5 holds 4 .* --robot arx5 --labels --episodes 5"):
        ssi.perception_files(ssi.TrainConfig(videos=5, video_robots="arx5"), tasks, str(tmp_path))
    with pytest.raises(ValueError, match=r"spatial_ur5 holds 0 .* --robot ur5 --episodes 1$"):  # no labels read
        ssi.demo_files(str(tmp_path), "spatial", "ur5", tasks, 1, labels=False)


def test_ssi_train_collects_and_learns_from_other_embodiments_videos(tmp_path):
    base = [*TINY, "--video-robots", "arx5,hand", "--out", "runs/x"]
    r = _cli(["train", *base, "--stage", "collect"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "expert success: 8/8" in r.stdout and "expert success (arx5 videos): 2/2" in r.stdout
    assert len(os.listdir(tmp_path / "data" / "goal_hand")) == 2   # one video per task each, of their own layouts
    r = _cli(["train", *base, "--stage", "depth"], tmp_path)
    assert r.returncode == 0, r.stderr[-3000:]
    folders = os.listdir(tmp_path / "runs" / "_perception")
    assert len(folders) == 1 and folders[0].startswith("goal-arx5+hand-")
    assert os.path.exists(tmp_path / "runs" / "_perception" / folders[0] / "depth.pt")


def test_ssi_collect_gives_each_robot_layouts_of_its_own(tmp_path):
    kept, tried = ssi.collect("spatial", "arx5", [0], 1, str(tmp_path))
    seed = ssi.demo_seed(0, 0, ssi.robot_seed("arx5"))
    assert (kept, tried) == (1, 1) and ssi.robot_seed("panda") == 0 < seed
    ep = torch.load(tmp_path / f"{sim.SUITES['spatial'][0].name}-{seed}.pt", weights_only=True)
    assert ep["robot"] == "arx5" and ep["seed"] == seed


@pytest.mark.parametrize("args, needle", [
    (["collect", "--suite", "nope"], "'nope'"),
    (["collect", "--episodes", "-3"], "'-3'"),
    (["train", "--variant", "bad"], "'bad'"),
    (["collect", "--robot", "r2d2"], "'r2d2'"),
    (["eval", "--run", "runs/missing"], "runs/missing"),
    (["eval", "--run", "runs/missing", "--sampler", "euler9"], "'euler9'"),
    (["train", "--unet", "64-x"], "'64-x'"),
    (["train", "--unet", "60-120"], "(60, 120)"),
    (["train", "--grid", "3"], "grid 3"),
    (["train", "--shift", "-3"], "'-3'"),
    (["train", "--lr", "0"], "'0'"),
    (["train", "--start-span", "-1"], "'-1'"),
    (["train", "--start-span", "0.02"], "--variant state"),
    (["train", "--start-fit", "suite"], "--variant state"),
    (["train", "--variant", "state", "--start-fit", "box"], "'box'"),
    (["train", "--video-robots", "ur5,r2d2"], "'r2d2'"),
    (["train", "--video-robots", "ur5,ur5"], "'ur5,ur5'"),
])
def test_ssi_cli_bad_input_is_one_line_exit_2(args, needle, tmp_path):
    r = _cli(args, tmp_path, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_ssi_train_into_a_file_is_one_line_exit_2_and_keeps_the_file(tmp_path):
    (tmp_path / "taken").write_text("mine")
    r = _cli(["train", "--out", "taken"], tmp_path, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and "taken" in r.stderr
    assert (tmp_path / "taken").read_text() == "mine"


def test_ssi_bad_choice_names_valid_choices(tmp_path):
    r = _cli(["collect", "--suite", "nope"], tmp_path, timeout=120)
    assert all(s in r.stderr for s in sim.SUITES)


def _one_line_error(r, *needles):
    """Exit code 2 and one line of stderr naming the needles (robosuite's import warnings aside, under LIBERO)."""
    lines = [line for line in r.stderr.strip().splitlines() if not line.startswith("[robosuite WARNING]")]
    return r.returncode == 2 and len(lines) == 1 and all(n in lines[0] for n in needles) and "Traceback" not in r.stderr


def test_ssi_libero_suites_are_choices_with_home_budgets_and_the_oracle_is_refused_there(tmp_path):
    # the choices come from libero_env's constants: no LIBERO needed to list them
    for cmd in ("collect", "train", "protocol"):
        for suite in libero_env.SUITES:
            assert ssi.build_parser().parse_args([cmd, "--suite", suite]).suite == suite
    # each LIBERO suite's perception budgets are those of the home suite it stands for
    for suite, home in (("libero_spatial", "spatial"), ("libero_object", "object"), ("libero_goal", "goal"),
                        ("libero_10", "long")):
        tc = ssi.TrainConfig(suite=suite)
        assert (tc.layout_steps, tc.motion_steps) == (ssi.LAYOUT_STEPS[home], ssi.MOTION_STEPS[home])
    assert ssi.learns_perception(ssi.TrainConfig(suite="libero_goal", variant="atm"))
    state = ssi.module_configs(ssi.TrainConfig(suite="libero_10", variant="state"))["planner"]
    assert state.state_dim == libero_env.STATE_DIM != sim.STATE_DIM
    r = _cli(["train", "--suite", "libero_spatial", "--variant", "oracle"], tmp_path, timeout=120)
    assert _one_line_error(r, "--variant oracle", "valid on LIBERO suites: ssi, dp, atm"), r.stderr
    assert "oracle," not in r.stderr and not os.path.exists(tmp_path / "data")


def _libero_file(path, task, T=(3, 4), size=8):
    """A LIBERO demonstration file built the way LIBERO's create_dataset.py writes one, with made-up numbers: the
    hand turned a half turn about x (the grip site pointing down), frames whose rows are numbered, upside down."""
    h5py = pytest.importorskip("h5py")
    g = torch.Generator().manual_seed(0)
    with h5py.File(path, "w") as f:
        data = f.create_group("data")
        data.attrs["problem_info"] = json.dumps({"language_instruction": task.wording, "problem_name": "p"})
        data.attrs["env_args"], data.attrs["num_demos"], data.attrs["total"] = json.dumps({"type": 1}), len(T), sum(T)
        for i, n in enumerate(T):
            d = data.create_group(f"demo_{i}")
            rows = torch.arange(size, dtype=torch.uint8).view(1, size, 1, 1).expand(n, size, size, 3)
            d["obs/agentview_rgb"] = rows.flip(1).contiguous().numpy()                 # upside down
            d["obs/eye_in_hand_rgb"] = (rows + 100).flip(1).contiguous().numpy()
            d["obs/ee_pos"] = torch.rand(n, 3, generator=g, dtype=torch.float64).numpy()
            d["obs/ee_ori"] = torch.tensor([[math.pi, 0.0, 0.0]] * n, dtype=torch.float64).numpy()
            d["obs/gripper_states"] = torch.tensor([[0.03, -0.01]] * n, dtype=torch.float64).numpy()
            d["obs/joint_states"] = torch.rand(n, 7, generator=g, dtype=torch.float64).numpy()
            d["actions"] = (torch.rand(n, 7, generator=g, dtype=torch.float64) * 2 - 1).numpy()
            d["states"] = torch.rand(n, 12, generator=g, dtype=torch.float64).numpy()
            d["rewards"] = d["dones"] = torch.tensor([0] * (n - 1) + [1], dtype=torch.uint8).numpy()
            d.attrs["num_samples"] = n


def test_ssi_hdf5_reads_libero_files_and_writes_them_back(tmp_path):
    """LIBERO's HDF5 demonstrations (made-up ones, no LIBERO needed) become sim.record_episode's episode dicts:
    frames upright, the 17-number proprio (the grip site's rotation from the hand's axis-angle, the finger gap),
    actions as stored; write_hdf5 writes them back in LIBERO's layout and reading that gives the same episodes."""
    h5py = pytest.importorskip("h5py")
    task = libero_env.LiberoTask("pick_bowl", "pick up the black bowl and place it on the plate",
                                 ["black bowl", "plate"], [["on", "bowl_1", "plate_1"]], 0, "pick_up_the_bowl",
                                 str(tmp_path / "task.bddl"), "Pick the akita black bowl", "libero_p")
    (tmp_path / "task.bddl").write_text("(define (problem libero_p))")
    path = str(tmp_path / "official" / "pick_up_the_bowl_demo.hdf5")
    os.makedirs(os.path.dirname(path))
    _libero_file(path, task)
    assert ssi.hdf5_demos(path) == ["demo_0", "demo_1"]
    eps = ssi.read_hdf5(path, task, "libero_spatial")
    with h5py.File(path) as f:
        raw = {k: torch.from_numpy(f["data/demo_1"][k][()]) for k in ("actions", "obs/ee_pos", "obs/joint_states")}
    ep = eps[1]
    assert [len(e["actions"]) for e in eps] == [3, 4] and ep["success"] and ep["instruction"] == task.instruction
    assert ep["cameras"] == ["agentview", "eye_in_hand"] and ep["image_size"] == 8 and ep["task"] == "pick_bowl"
    rgb = sim.decode_rgb(ep)
    assert rgb.shape == (4, 2, 8, 8, 3) and rgb[0, 0, :, 0, 0].tolist() == list(range(8))    # upright: row 0 on top
    assert rgb[0, 1, :, 0, 0].tolist() == list(range(100, 108))
    assert torch.equal(ep["actions"], raw["actions"].float()) and ep["proprio"].shape == (4, libero_env.PROPRIO_DIM)
    assert torch.allclose(ep["proprio"][:, :3], raw["obs/ee_pos"].float())
    down = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])              # the grip site, down
    assert torch.allclose(ep["proprio"][:, 3:9], torch.cat([down[:, 0], down[:, 1]]).expand(4, 6), atol=1e-6)
    assert torch.allclose(ep["proprio"][:, 9], torch.tensor(0.04)) and "state" not in ep and "seed" not in ep
    assert torch.allclose(ep["proprio"][:, 10:], raw["obs/joint_states"].float())
    # write -> read: the same episodes, in LIBERO's layout (frames upside down again, LIBERO's attributes)
    out = str(tmp_path / "ours" / "pick_up_the_bowl_demo.hdf5")
    assert ssi.write_hdf5(out, iter(eps), task) == 2 and not [f for f in os.listdir(tmp_path / "ours") if "tmp" in f]
    back = ssi.read_hdf5(out, task, "libero_spatial")
    for a, b in zip(eps, back):
        assert torch.equal(sim.decode_rgb(a), sim.decode_rgb(b)) and torch.equal(a["actions"], b["actions"])
        assert torch.allclose(a["proprio"], b["proprio"], atol=1e-6)
        assert torch.equal(a["extra"]["states"], b["extra"]["states"])
        assert {k: v for k, v in a.items() if k not in ("rgb", "proprio", "actions", "extra")} == \
            {k: v for k, v in b.items() if k not in ("rgb", "proprio", "actions", "extra")}
    with h5py.File(out) as f, h5py.File(path) as g:
        data = f["data"]
        assert json.loads(data.attrs["problem_info"])["language_instruction"] == task.wording
        assert data.attrs["num_demos"] == 2 and data.attrs["total"] == 7 and data.attrs["bddl_file_content"]
        assert json.loads(data.attrs["env_args"])["env_kwargs"]["camera_heights"] == 8
        assert data["demo_1"].attrs["num_samples"] == 4 and data["demo_1/dones"][()].tolist() == [0, 0, 0, 1]
        for k in ("obs/agentview_rgb", "obs/eye_in_hand_rgb", "obs/gripper_states", "states"):
            assert torch.equal(torch.from_numpy(data["demo_1"][k][()]), torch.from_numpy(g["data/demo_1"][k][()]))
        assert torch.allclose(torch.from_numpy(data["demo_1/obs/ee_ori"][()]),
                              torch.from_numpy(g["data/demo_1/obs/ee_ori"][()]), atol=1e-6)
        assert torch.equal(torch.from_numpy(data["demo_1"].attrs["init_state"]), back[1]["extra"]["states"][0])
    assert ssi.demo_ref(f"{out}#demo_1") == (out, "demo_1") and ssi.demo_ref("x.pt") == ("x.pt", None)


def test_ssi_hdf5_bad_input_is_one_line(tmp_path, monkeypatch, capsys):
    for argv, needles in ((["collect", "--suite", "spatial", "--format", "hdf5"], ("--format hdf5", "libero_spatial")),
                          (["train", "--suite", "libero_spatial", "--variant", "state", "--hdf5", "d"],
                           ("--variant state", "privileged object state", "valid with --hdf5: dp")),
                          (["train", "--suite", "goal", "--variant", "dp", "--hdf5", "d"],
                           ("--hdf5", "libero_spatial"))):
        assert ssi.main(argv + ["--out", str(tmp_path / "out")]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and all(n in err[0] for n in needles), err
    (tmp_path / "bad.hdf5").write_bytes(b"not hdf5")
    if importlib.util.find_spec("h5py"):
        with pytest.raises(ValueError, match="bad.hdf5 cannot be read as an HDF5 file"):
            ssi.hdf5_demos(str(tmp_path / "bad.hdf5"))
    monkeypatch.setitem(sys.modules, "h5py", None)                                      # h5py not installed
    with pytest.raises(ValueError, match="need h5py: pip install h5py"):
        ssi.hdf5_demos(str(tmp_path / "bad.hdf5"))


def test_ssi_eval_on_another_suite_than_a_perturbation_of_the_runs_is_refused(tmp_path):
    for variant in ("dp", "replay"):
        tc = ssi.TrainConfig(suite="spatial", variant=variant)
        ssi.save_config(str(tmp_path / variant), tc, ssi.module_configs(tc))
        r = _cli(["eval", "--run", variant, "--suite", "libero_spatial_lan"], tmp_path, timeout=120)
        assert _one_line_error(r, "--suite libero_spatial_lan", "valid: spatial"), r.stderr


def test_ssi_output_into_a_closed_pipe_stops_quietly():
    # `ssi.py table | head -1`: the reader is gone before the table is written
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    p = subprocess.Popen([sys.executable, os.path.join(ROOT, "ssi.py"), "table"], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    p.stdout.close()
    err = p.stderr.read()
    assert p.wait(timeout=120) == 1 and "Traceback" not in err and "BrokenPipeError" not in err, err


def test_ssi_end_to_end_train_and_eval(_ssi_tiny_run):
    run = _ssi_tiny_run / "runs" / "tiny"
    for f in ("config.json", "depth.pt", "layout.pt", "motion.pt", "planner.pt", "log.jsonl", "loss.png"):
        assert (run / f).exists(), f
    cfg = json.loads((run / "config.json").read_text())
    assert {"train", "depth", "layout", "motion", "planner", "commit"} <= set(cfg)
    r = _cli(["eval", "--run", "runs/tiny", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| **mean** |" in r.stdout and "2 rollouts; standard error of the mean ±" in r.stdout
    res = json.loads((run / "eval-0.json").read_text())
    assert len(res["tasks"]) == 2 and 0.0 <= res["mean"] <= 1.0 and res["episodes"] == 1
    assert res["setting"]["sampler"] == ssi.TrainConfig().sampler == "ddpm16"
    # LeRobot's eval_info.json: one entry per task, the same successes
    info = json.loads((run / "eval_info.json").read_text())
    assert [t["task_id"] for t in info["per_task"]] == [0, 1] and info["per_group"]["goal"]["n_episodes"] == 2
    assert info["overall"]["pc_success"] == 100 * res["mean"] and info["overall"]["n_episodes"] == 2
    assert [t["metrics"]["successes"] for t in info["per_task"]] == [[w == "1"] for w in res["rollouts"].values()]
    assert all(sum(kinds.values()) == 1 for kinds in res["outcomes"].values()) and "failed: lifted nothing" in r.stdout
    assert {t: w.count("1") / len(w) for t, w in res["rollouts"].items()} == res["tasks"]
    r = _cli(["compare", "runs/tiny", "runs/tiny"], _ssi_tiny_run)   # the same rollouts: no difference, no error
    assert r.returncode == 0 and "| all | 2 |" in r.stdout and "| +0.0 | ±0.0 |" in r.stdout, r.stderr[-3000:]
    assert any(f.startswith("goal-ssi-0-") for f in os.listdir(_ssi_tiny_run / "results"))
    # fewer actions executed per chunk: its own eval file and result cell; the default eval's files are kept
    r = _cli(["eval", "--run", "runs/tiny", "--episodes", "1", "--action-steps", "4"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    four = json.loads((run / "eval-0-a4.json").read_text())
    assert four["setting"]["action_steps"] == 4
    assert json.loads((run / "eval-0.json").read_text())["setting"]["action_steps"] == 12   # the cpu preset's
    assert os.path.exists(ssi.result_path(four, str(_ssi_tiny_run / "results"))) and \
        ssi.result_path(four) != ssi.result_path(res)
    r = _cli(["eval", "--run", "runs/tiny", "--episodes", "1", "--action-steps", "16"], _ssi_tiny_run)
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "--action-steps" in lines[0] and "16" in lines[0]


def test_ssi_show_draws_each_embodiments_frame_with_the_runs_ssi(_ssi_tiny_run):
    r = _cli(["show", "--run", "runs/tiny", "--robots", "panda", "hand", "--step", "3", "--out", "emb.png"],
             _ssi_tiny_run)
    assert r.returncode == 0 and "panda, hand on goal task 0" in r.stdout, r.stderr[-3000:]
    img = torch.from_numpy(cv2.imread(str(_ssi_tiny_run / "emb.png"))).float()
    assert img.shape == (256, 512, 3)                 # two 128² frames drawn at twice their size, side by side
    assert (img[:, :256] - img[:, 256:]).abs().mean() > 1   # the arm and the hand differ
    r = _cli(["show", "--run", "runs/tiny", "--task", "10", "--out", "x.png"], _ssi_tiny_run)
    assert _one_line_error(r, "--task 10", "0-9") and not (_ssi_tiny_run / "x.png").exists()
    r = _cli(["show", "--run", "runs/tiny", "--robots", "panda", "ur6", "--out", "x.png"], _ssi_tiny_run)
    assert _one_line_error(r, "--robots ur6", "kinova") and not (_ssi_tiny_run / "x.png").exists()


def test_ssi_eval_outcomes_do_not_depend_on_the_batch_or_the_workers(_ssi_tiny_run):
    """Rollouts stepped in lockstep, one planner call for all of them, end as they do one at a time, and the tasks
    spread over two processes as in this one: each rollout draws its diffusion noise and query points from its own
    generators."""
    run = str(_ssi_tiny_run / "runs" / "tiny")
    one, two = (ssi.evaluate(run, 2, 5, torch.device("cpu"), batch=b, workers=b) for b in (1, 2))
    assert list(one["rollouts"]) == list(two["rollouts"]) == [t.name for t in ssi.suite_tasks("goal")[:2]]
    assert one["rollouts"] == two["rollouts"] and one["control_steps"] == two["control_steps"]
    assert one["grasp_xy_cm_median"] == two["grasp_xy_cm_median"]


def test_ssi_ladder_replay_and_state_rungs(_ssi_tiny_run):
    """replay: the demonstrations' own actions from their own initial states succeed every time (the simulator is
    deterministic); state: a planner on privileged state trains and rolls out without a camera, and draws its
    learning curve."""
    r = _cli(["train", *TINY, "--variant", "replay", "--out", "runs/replay"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    r = _cli(["eval", "--run", "runs/replay", "--episodes", "5"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((_ssi_tiny_run / "runs" / "replay" / "eval-0.json").read_text())
    assert res["episodes"] == 2 and res["mean"] == 1.0, res["rollouts"]        # the 2 demonstrations per task
    r = _cli(["train", *TINY, "--variant", "state", "--steps", "20", "--curve-every", "10", "--curve-episodes", "1",
              "--out", "runs/state"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    run = _ssi_tiny_run / "runs" / "state"
    assert not (run / "depth.pt").exists()                                     # no perception
    curve = [json.loads(x) for x in (run / "log.jsonl").read_text().splitlines() if '"curve"' in x]
    assert [c["step"] for c in curve] == [10, 20] and (run / "success.png").exists()
    assert cv2.imread(str(run / "success.png")).shape == (220, 360, 3)
    r = _cli(["eval", "--run", "runs/state", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((run / "eval-0.json").read_text())
    assert res["setting"]["variant"] == "state" and sum(sum(k.values()) for k in res["outcomes"].values()) == 2
    assert res["setting"]["start_span"] == 0.02                                # the state variant's default


def test_ssi_ladder_oracle_rung(_ssi_tiny_run):
    """oracle: the full planner on an SSI from the simulator's labels — true depth in one channel, true boxes, exact
    tracks (in rollouts: the expert's look ahead) — trains and rolls out without any perception module."""
    r = _cli(["train", *TINY, "--variant", "oracle", "--steps", "20", "--out", "runs/oracle"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    run = _ssi_tiny_run / "runs" / "oracle"
    assert not (run / "depth.pt").exists() and not (run / "motion.pt").exists()
    cache = [p for p in (_ssi_tiny_run / "runs" / "_perception").rglob("ssi*-oracle-*.pt")]
    c = torch.load(cache[0], weights_only=True)
    assert c["depth"].shape[2:] == (1, 16, 16) and 0.01 < float(c["depth"].float().min()) < 5   # metres
    assert c["tracks"].shape[2:] == (8, 16, 2) and float(c["scores"].sum(-1).mean()) > 1.5    # object(s) + gripper
    r = _cli(["eval", "--run", "runs/oracle", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((run / "eval-0.json").read_text())
    assert res["setting"]["variant"] == "oracle" and res["setting"]["perception"] == "oracle"
    assert sum(sum(k.values()) for k in res["outcomes"].values()) == 2
    # the composer's dict, from the envs' labels
    env = sim.make_env("goal", 1)
    env.reset(seed=0)
    ssi_ = ssi.OracleComposer(8, 16, 16).from_envs([env], [torch.Generator().manual_seed(0)])
    assert ssi_["depth"].shape == (1, 2, 1, 16, 16) and ssi_["tracks"].shape == (1, 2, 8, 16, 2)
    assert int(ssi_["scores"].sum()) == 2 * 3                     # red cube, plate and gripper in both views


def test_ssi_train_points_sets_the_tracked_points_in_the_cache_the_planner_and_the_result(_ssi_tiny_run):
    r = _cli(["train", *TINY, "--variant", "oracle", "--steps", "5", "--points", "4", "--out", "runs/oracle-p4"],
             _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    tc, cfgs = ssi.load_config(str(_ssi_tiny_run / "runs" / "oracle-p4"))
    assert cfgs["planner"].n_points == 4 != ssi.preset_planner("cpu").n_points
    # a cache of its own: one built for 8 points must not be read as 4
    cache = [p for p in (_ssi_tiny_run / "runs" / "_perception").rglob("ssi*-oracle-*-p4-*.pt")]
    assert len(cache) == 1 and torch.load(cache[0], weights_only=True)["tracks"].shape[2:] == (4, 16, 2)
    setting = ssi.result_setting(tc, cfgs["planner"])
    assert setting["points"] == 4 and ssi.setting_tags(setting)["points"] == "4 track points"
    assert "points" not in ssi.setting_tags(ssi.default_setting("goal", "oracle"))
    r = _cli(["train", *TINY, "--variant", "dp", "--points", "4", "--out", "runs/dp-p4"], _ssi_tiny_run)
    assert _one_line_error(r, "--points 4", "--variant dp", "oracle"), r.stderr
    assert not (_ssi_tiny_run / "runs" / "dp-p4").exists()


def test_ssi_train_proprio_sets_what_the_planner_reads_in_training_rollouts_and_the_result(_ssi_tiny_run):
    r = _cli(["train", *TINY, "--variant", "state", "--steps", "5", "--proprio", "gripper", "--out",
              "runs/state-gripper"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    tc, cfgs = ssi.load_config(str(_ssi_tiny_run / "runs" / "state-gripper"))
    pcfg = cfgs["planner"]
    assert tc.proprio == "gripper" and pcfg.proprio_dim == 1
    # what it reads of the proprio is the gripper opening alone, the same in training samples and in rollouts
    proprio = torch.rand(3, 2, sim.PROPRIO_DIM)
    moved = proprio.clone()
    moved[..., :9] += 0.1
    moved[..., 10:] -= 0.2
    for p in (proprio, moved):
        obs = ssi.planner_obs(None, None, None, None, None, p, torch.zeros(3, 2, pcfg.text_dim), pcfg, 0,
                              torch.zeros(3, 2, pcfg.state_dim), "gripper")
        assert torch.equal(obs["proprio"], proprio[..., 9:10])
    none = ssi.planner_obs(None, None, None, None, None, proprio, torch.zeros(3, 2, pcfg.text_dim),
                           ssi.module_configs(ssi.TrainConfig(variant="state", proprio="none"))["planner"], 0,
                           torch.zeros(3, 2, pcfg.state_dim), "none")
    assert "proprio" not in none
    r = _cli(["eval", "--run", "runs/state-gripper", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    setting = ssi.result_setting(tc, pcfg)
    assert setting["proprio"] == "gripper" and ssi.setting_tags(setting)["proprio"] == "gripper-only proprio"
    assert (_ssi_tiny_run / ssi.result_path({"setting": setting, "seed": 0, "eval_seed": 0})).exists()
    assert "proprio" not in ssi.setting_tags(ssi.default_setting("goal", "state"))
    r = _cli(["train", *TINY, "--variant", "replay", "--proprio", "none", "--out", "runs/replay-none"], _ssi_tiny_run)
    assert _one_line_error(r, "--proprio none", "--variant replay", "dp"), r.stderr
    assert not (_ssi_tiny_run / "runs" / "replay-none").exists()


def test_ssi_hybrid_sampling_queries_more_moving_points(_ssi_tiny_run):
    files = ssi.demo_files(str(_ssi_tiny_run / "data"), "goal", "panda", [0, 1], 3)
    share = ssi.sampling_figures(files, ssi.TrainConfig(suite="goal"), stride=4)
    # agentview is a fixed camera: a uniform point moves only if it lands on the arm or what it carries
    assert share["moving_share_agentview_hybrid"] > 1.5 * share["moving_share_agentview_uniform"] + 0.02, share


def test_ssi_track_targets_stay_bounded_and_a_diverged_stage_stops(_ssi_tiny_run, tmp_path):
    files = ssi.demo_files(str(_ssi_tiny_run / "data"), "goal", "panda", [0], 3)   # open the drawer
    g = torch.Generator().manual_seed(0)
    far = 0.0
    for path, _ in files:   # the eye-in-hand camera passes close to the cabinet: some points project far away
        ep = ssi.load_labelled(path)
        for t0 in range(0, len(ep["labels"]["depth"]), 2):
            tr, _ = sim.episode_tracks(ep, t0, 1, torch.rand(64, 2, generator=g) * ep["image_size"], 16)
            far = max(far, float(tr.abs().max()) / ep["image_size"])
    assert far > 3
    w = ssi.track_windows(files, ssi.TrainConfig(suite="goal"))
    assert bool(torch.isfinite(w["tracks"]).all()) and -1 <= float(w["tracks"].min()) <= float(w["tracks"].max()) <= 2
    net = torch.nn.Linear(1, 1)
    opt = torch.optim.SGD(net.parameters(), lr=0.1)

    def step(i):
        opt.step()
        return float("nan") if i == 2 else 1.0
    with pytest.raises(ValueError, match="motion training diverged: loss nan at step 2"):
        ssi.fit("motion", opt, 5, step, ssi.RunLog(str(tmp_path / "log.jsonl")))

def test_ssi_resume_continues_where_it_stopped(_ssi_tiny_run):
    import shutil
    run = _ssi_tiny_run / "runs" / "tiny-resumed"   # a copy: the shared run stays as other tests expect it
    shutil.copytree(_ssi_tiny_run / "runs" / "tiny", run)
    before = ssi.load_file(str(run / "checkpoint.pt"))
    assert before["step"] == 20
    cfg = json.loads((run / "config.json").read_text())
    (run / "config.json").write_text(json.dumps({**cfg, "commit": "0started"}))   # as if trained at an older commit
    r = _cli(["train", "--out", "runs/tiny-resumed", "--resume", "--steps", "30"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["commit"] == "0started" and cfg["resumed_at"] == [ssi.git_commit()]
    after = ssi.load_file(str(run / "checkpoint.pt"))
    assert after["step"] == 30 and after["ema_updates"] == before["ema_updates"] + 10
    steps = [row["step"] for row in ssi.RunLog(str(run / "log.jsonl")).rows() if row.get("stage") == "planner"]
    assert steps == [0, 19, 29]              # logged every 50 steps and at the end; nothing was redone


def test_ssi_resumed_planner_matches_an_uninterrupted_one_bit_for_bit(_ssi_tiny_run, tmp_path, monkeypatch):
    # the checkpoint holds every random stream training draws from (batches, augmentations, diffusion noise and
    # timesteps), so a run stopped between checkpoints and resumed ends with the weights it would have had
    import glob
    tc, cfgs = ssi.load_config(str(_ssi_tiny_run / "runs" / "tiny"))
    tc.steps, tc.batch, tc.checkpoint_every = 6, 8, 3
    cache = ssi.load_file(glob.glob(str(_ssi_tiny_run / "runs" / "_perception" / "*" / "ssi*-hybrid-*.pt"))[0])

    def train(name, resume=False):
        os.makedirs(tmp_path / name, exist_ok=True)
        return ssi.train_planner(tc, cfgs["planner"], cache, str(tmp_path / name), torch.device("cpu"),
                                 ssi.RunLog(str(tmp_path / name / "log.jsonl")), resume).state_dict()

    straight = train("straight")
    step, calls = planner.train_step, []

    def stopped_after_four(*a, **k):
        calls.append(1)
        if len(calls) > 4:
            raise KeyboardInterrupt
        return step(*a, **k)
    monkeypatch.setattr(planner, "train_step", stopped_after_four)
    with pytest.raises(KeyboardInterrupt):
        train("resumed")
    assert ssi.load_file(str(tmp_path / "resumed" / "checkpoint.pt"))["step"] == 3
    monkeypatch.setattr(planner, "train_step", step)
    resumed = train("resumed", resume=True)

    def same(a, b):   # a state dict holds tensors and the normaliser's dict of them
        if isinstance(a, dict):
            return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
        return torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b
    assert same(straight, resumed)


def test_ssi_train_unet_grid_keypoints_lr_and_bf16_flags_are_stored_with_the_run_and_rebuilt(_ssi_tiny_run):
    r = _cli(["train", *TINY, "--variant", "dp", "--steps", "5", "--unet", "16-32", "--grid", "8", "--shift", "0",
              "--lr", "3e-3", "--keypoints", "4", "--bf16", "--out", "runs/tiny-u"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    run = str(_ssi_tiny_run / "runs" / "tiny-u")
    tc, cfgs = ssi.load_config(run)
    assert tc.shift == 0 != ssi.TrainConfig().shift
    assert cfgs["planner"].down_dims == (16, 32) and cfgs["planner"].grid == 8 != ssi.preset_planner("cpu").grid
    model = planner.DAP(cfgs["planner"])
    model.load_state_dict(ssi.load_file(os.path.join(run, "planner.pt")))   # as eval loads it
    assert len(model.unet.down) == 2
    assert ssi.unet_name(model.cfg.down_dims) == "16-32" != ssi.default_setting("goal", "dp")["unet"]
    assert model.cfg.keypoints == 4 and len(model.keypoint_heads) == 1   # dp: RGB only
    # bf16 autocast by default only where the step is mostly matrix products: the paper preset, the state planner
    assert cfgs["planner"].bf16 and not ssi.module_configs(ssi.TrainConfig(variant="dp"))["planner"].bf16
    assert ssi.module_configs(ssi.TrainConfig(variant="state"))["planner"].bf16
    # the normaliser's floor only for the state planner (its narrow object dimensions); image planners: plain min-max
    assert ssi.module_configs(ssi.TrainConfig(variant="state"))["planner"].obs_min_span == 0.2
    assert ssi.module_configs(ssi.TrainConfig(variant="dp"))["planner"].obs_min_span == 0
    assert ssi.module_configs(ssi.TrainConfig(variant="dp", preset="paper"))["planner"].bf16
    setting = ssi.result_setting(tc, cfgs["planner"])   # what its eval records: a row of its own
    assert setting["lr"] == 3e-3 and ssi.setting_tags(setting)["lr"] == "lr 0.003"
    assert ssi.setting_tags(setting)["keypoints"] == "4 keypoints"


def test_ssi_protocol_skips_a_cell_eval_has_measured(_ssi_tiny_run):
    # the result eval writes is the one protocol looks for: with another name protocol would train the cell again
    r = _cli(["train", *TINY, "--variant", "dp", "--steps", "5", "--out", "runs/tiny-dp"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    r = _cli(["eval", "--run", "runs/tiny-dp", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    runs = set(os.listdir(_ssi_tiny_run / "runs"))
    r = _cli(["protocol", "--suite", "goal", "--tasks", "2", "--demos", "2", "--variants", "dp", "--seeds", "0",
              "--steps", "5", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "goal dp seed 0: measured already" in r.stdout and set(os.listdir(_ssi_tiny_run / "runs")) == runs
    assert "| 2 tasks, 2 demos, 5 steps | dp |" in r.stdout
    # another learning rate is another cell: protocol trains it, at that rate
    r = _cli(["protocol", "--suite", "goal", "--tasks", "2", "--demos", "2", "--variants", "dp", "--seeds", "0",
              "--steps", "5", "--episodes", "1", "--lr", "1e-3"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "measured already" not in r.stdout and "| 2 tasks, 2 demos, 5 steps, lr 0.001 | dp |" in r.stdout
    # --points goes only to the variants that track points: dp's cell is the one measured above
    r = _cli(["protocol", "--suite", "goal", "--tasks", "2", "--demos", "2", "--variants", "dp", "--seeds", "0",
              "--steps", "5", "--episodes", "1", "--points", "4"], _ssi_tiny_run)
    assert r.returncode == 0 and "goal dp seed 0: measured already" in r.stdout, r.stderr[-3000:]


def _constant_plan_misses(env, goal, suite="spatial", **rollout_kw) -> dict:
    """How far the tool ends from `goal` (m) under a planner that always plans that one position, its chunks read
    as position targets and as deltas, one rollout each."""
    model = planner.DAP(ssi.module_configs(ssi.TrainConfig(variant="dp"))["planner"])
    chunk = torch.zeros(1, model.cfg.horizon, 7)
    chunk[..., :3], chunk[..., 6] = goal, -1.0
    model.predict_action = lambda obs, *args, **kwargs: chunk.expand(len(obs["proprio"]), -1, -1)
    miss = {}
    for actions in ("target", "delta"):
        tc = ssi.TrainConfig(suite=suite, variant="dp", actions=actions)
        ssi.rollouts([env], 0, None, model, tc, [3], "cpu", **rollout_kw)
        miss[actions] = (env.proprio()[:3] - goal).norm().item()
    return miss


def test_ssi_rollout_executes_position_targets_as_targets():
    # a planner that always plans the same position: with target actions the tool goes there and stays; read as
    # deltas, the same output keeps pushing the tool away
    env = sim.make_env("spatial", 0, max_steps=30)
    obs, _ = env.reset(seed=3)
    miss = _constant_plan_misses(env, obs["proprio"][:3] + torch.tensor([0.08, -0.06, 0.05]))
    assert miss["target"] < 0.005 < 0.05 < miss["delta"], miss


def test_ssi_rollout_executes_relative_actions_from_the_plans_tool_position():
    # a planner that always plans the same offset: each plan moves the tool by it from where that plan saw the tool,
    # and holds there until the next plan
    env = sim.make_env("spatial", 0, max_steps=24)
    obs, _ = env.reset(seed=3)
    start, offset = obs["proprio"][:3].clone(), torch.tensor([0.05, -0.04, 0.03])
    model = planner.DAP(ssi.module_configs(ssi.TrainConfig(variant="dp"))["planner"])
    chunk = torch.zeros(1, model.cfg.horizon, 7)
    chunk[..., :3], chunk[..., 6] = offset, -1.0
    model.predict_action = lambda obs, *args, **kwargs: chunk.expand(len(obs["proprio"]), -1, -1)
    ssi.rollouts([env], 0, None, model, ssi.TrainConfig(variant="dp", actions="relative"), [3], "cpu")
    assert model.cfg.n_action_steps == 12   # 24 steps: two plans
    assert (env.proprio()[:3] - (start + 2 * offset)).norm() < 0.01


def test_ssi_relative_chunks_start_at_the_newest_observed_tool_position():
    ep = sim.record_episode(sim.make_env("spatial", 0, render=False), seed=1)
    targets = ssi.target_actions(ep["actions"], ep["proprio"])
    n = len(targets)
    cache = {"actions": targets, "proprio": ep["proprio"], "text": torch.zeros(1, 4), "length": torch.tensor([n]),
             "start": torch.tensor([0]), "image_size": 32}
    pcfg = planner.PlannerConfig.cpu(state_dim=sim.STATE_DIM, use_rgb=False, use_depth=False, use_layout=False,
                                     use_tracks=False, text_dim=4, proprio_dim=sim.PROPRIO_DIM)
    idx = torch.arange(n)
    _, o, absolute = ssi.chunks(cache, idx, pcfg, ssi.TrainConfig(actions="target"))
    rel = ssi.relative_actions(absolute, cache["proprio"][o[:, -1]])
    assert torch.allclose(ssi.absolute_actions(rel, cache["proprio"][o[:, -1]]), absolute, atol=1e-6)
    # the executed first action of a relative chunk is one commanded step from the tool, the absolute target is
    # anywhere in the workspace
    first = rel[:, pcfg.n_obs_steps - 1, :3].norm(dim=-1)
    assert first.max() <= 3 ** 0.5 * sim.SimConfig.pos_scale + 1e-6 < absolute[:, pcfg.n_obs_steps - 1, :3].norm(dim=-1).min()
    fitted = ssi.training_actions(cache, pcfg, ssi.TrainConfig(actions="relative"))
    assert fitted.shape == (n, pcfg.horizon, 7) and torch.allclose(fitted, rel)


def _expert_outcome(env, seed: int):
    env.reset(seed=seed)
    outcome = ssi.Outcome(env)
    while True:
        a = env.expert_action()
        outcome.observe(env, a)
        _, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            return info["success"], outcome


def test_ssi_outcome_tells_a_grasp_from_a_miss():
    env = sim.make_env("spatial", 0, render=False)   # two red cubes: lifting the other one is its own kind
    ok, expert = _expert_outcome(env, 5)
    assert ok and expert.kind(True) == "success"
    assert expert.lifted == {"cube_t"} and expert.grasp_xy_cm < 0.5
    # the expert first grasps the drawer's handle, 3 cm from the cube here: the grasp measured is the cube's
    ok, into = _expert_outcome(sim.make_env("goal", "goal_red_cube_in_drawer", render=False), 5)
    assert ok and into.grasp_xy_cm < 0.5
    env.reset(seed=5)
    idle = ssi.Outcome(env)
    for _ in range(10):   # closes where it starts, above the table's middle
        a = torch.tensor([0, 0, 0, 0, 0, 0, 1.0])
        idle.observe(env, a)
        env.step(a)
    assert idle.kind(False) == "lifted nothing" and idle.grasp_xy_cm > 5
    idle.lifted = {"cube_d"}
    assert idle.kind(False) == "lifted another object"
    drawer = sim.make_env("goal", 0, render=False)
    drawer.reset(seed=5)
    assert ssi.Outcome(drawer).kind(False) == "no pick to check"


def test_ssi_existing_run_without_resume_is_refused(_ssi_tiny_run):
    r = _cli(["train", *TINY, "--steps", "20", "--out", "runs/tiny"], _ssi_tiny_run)
    assert r.returncode == 2 and "--resume" in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_ssi_foreign_or_truncated_weights_are_one_line_errors(_ssi_tiny_run, tmp_path):
    import shutil
    bad = tmp_path / "bad"
    shutil.copytree(_ssi_tiny_run / "runs" / "tiny", bad)
    (bad / "planner.pt").write_bytes((bad / "planner.pt").read_bytes()[:100])
    r = _cli(["eval", "--run", str(bad), "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 2 and "planner.pt" in r.stderr and "Traceback" not in r.stderr

    class Evil:
        def __reduce__(self):
            return (os.system, ("touch pwned",))
    torch.save({"config": {}, "state_dict": Evil()}, bad / "depth.pt")
    r = _cli(["eval", "--run", str(bad), "--episodes", "1"], tmp_path)
    assert r.returncode == 2 and not (tmp_path / "pwned").exists()


def test_ssi_two_processes_saving_one_file_at_once_both_land_whole(tmp_path):
    # two trainings side by side build the same shared SSI cache; each write must land whole, neither may fail
    code = ("import os, sys, time, torch, ssi\n"
            "x = torch.full((1_000_000,), float(sys.argv[1]))\n"
            "open(sys.argv[2] + '.ready' + sys.argv[1], 'w').close()\n"   # start both loops together
            "while len([f for f in os.listdir(os.path.dirname(sys.argv[2])) if '.ready' in f]) < 2: time.sleep(0.01)\n"
            "for _ in range(30): ssi.atomic_save({'x': x}, sys.argv[2])\n")
    path = str(tmp_path / "cache.pt")
    env = {**os.environ, "PYTHONPATH": os.path.dirname(os.path.abspath(__file__))}
    procs = [subprocess.Popen([sys.executable, "-c", code, str(k), path], env=env, stderr=subprocess.PIPE, text=True)
             for k in (1, 2)]
    for p in procs:
        assert p.wait(timeout=120) == 0, p.stderr.read()
    x = torch.load(path, weights_only=True)["x"]
    assert x.numel() == 1_000_000 and float(x[0]) in (1.0, 2.0) and bool((x == x[0]).all())
    assert sorted(os.listdir(tmp_path)) == ["cache.pt", "cache.pt.ready1", "cache.pt.ready2"]


def test_ssi_build_once_waits_for_the_builder_then_reuses_its_file(tmp_path):
    # a second training started beside the first must not train the same perception module or SSI cache again
    path, calls = str(tmp_path / "motion.pt"), []
    with open(path + ".lock", "a") as builder:   # another open file: flock treats it as another process
        fcntl.flock(builder, fcntl.LOCK_EX)
        t = threading.Thread(target=lambda: calls.append(ssi.build_once(path, lambda: calls.append("built again"))))
        t.start()
        t.join(0.5)
        assert t.is_alive() and calls == []
        ssi.atomic_save({"x": 1}, path)
    t.join(10)
    assert calls == [False]
    fresh = str(tmp_path / "layout.pt")
    assert ssi.build_once(fresh, lambda: ssi.atomic_save({"x": 2}, fresh)) is True
    assert ssi.load_file(fresh)["x"] == 2 and ssi.build_once(fresh, lambda: calls.append("built again")) is False
    assert calls == [False]


def test_ssi_ddp_smoke_two_gloo_processes(_ssi_tiny_run):
    r = _cli(["--nproc_per_node", "2", os.path.join(ROOT, "ssi.py"), "train", *TINY, "--stage", "planner",
              "--steps", "4", "--batch", "8", "--out", "runs/ddp"], _ssi_tiny_run,
             module=("-m", "torch.distributed.run", "--standalone"))
    assert r.returncode == 0, r.stderr[-3000:]
    ck = ssi.load_file(str(_ssi_tiny_run / "runs" / "ddp" / "checkpoint.pt"))
    assert ck["step"] == 4


def _result(seed=0, eval_seed=0, episodes=20, per_task=None, rollouts=None, finished="2026-01-01T00:00:00Z",
            **setting) -> dict:
    """A result as eval writes it: the defaults' setting of its suite and variant with `setting`'s changes."""
    st = {**ssi.default_setting(setting.get("suite", "goal"), setting.get("variant", "dp"),
                                setting.get("preset", "cpu")), **setting}
    names = [t.name for t in sim.SUITES[st["suite"]]][:st["tasks"]]
    if rollouts is not None:
        per_task = {n: w.count("1") / len(w) for n, w in rollouts.items()}
        episodes = len(next(iter(rollouts.values())))
    per_task = per_task if per_task is not None else dict.fromkeys(names, 0.5)
    return {"setting": st, "seed": seed, "eval_seed": eval_seed, "episodes": episodes, "tasks": per_task,
            "mean": sum(per_task.values()) / len(per_task), "rollouts": rollouts or {}, "finished": finished,
            "wall_s": 10.0}


def test_ssi_results_table_by_task_pools_each_task_like_its_cell(tmp_path):
    names = [t.name for t in sim.SUITES["goal"]]

    def put(seed: int, eval_seed: int, episodes: int, first: float, tasks: int = len(names)) -> None:
        per = {n: (first if i == 0 else 0.5) for i, n in enumerate(names[:tasks])}
        ssi.write_result(_result(seed, eval_seed, episodes, per, tasks=tasks), str(tmp_path))

    put(0, 0, 20, 1.0)
    put(0, 1, 10, 0.4)    # pooled with eval seed 0 by episodes: (20 × 1.0 + 10 × 0.4) / 30 = 0.8
    put(1, 0, 20, 0.0)
    put(0, 0, 20, 0.9, tasks=2)
    rows = ssi.results_table(str(tmp_path), by_task="goal").splitlines()
    assert rows[0] == "| setting | variant | " + " | ".join(n.removeprefix("goal_") for n in names) + " | mean |"
    assert rows[2] == "| defaults | dp | 40.0 | " + "50.0 | " * (len(names) - 1) + "49.0 |"
    assert rows[3] == "| 2 tasks | dp | 90.0 | 50.0 | " + "— | " * (len(names) - 2) + "70.0 |"
    # the mean column is the suite's cell of the plain table
    assert "| defaults | dp | 49.0 ± 5.7 (n=2, 500 rollouts) |" in ssi.results_table(str(tmp_path))
    assert ssi.results_table(str(tmp_path), by_task="object").startswith("no object results in ")


def test_ssi_result_files_are_named_by_their_whole_setting(tmp_path):
    """Runs that differ in any setting (here only the image shift) write two files, a re-evaluation of the same
    one replaces its file, and a row's tags name what differs from that suite's and variant's defaults."""
    plain, shifted = _result(), _result(shift=0.0)
    assert ssi.result_path(plain) != ssi.result_path(shifted)
    assert ssi.result_path(plain) == ssi.result_path(_result(finished="2027-01-01T00:00:00Z"))
    assert ssi.result_path(_result(eval_seed=1)) != ssi.result_path(plain)
    assert ssi.setting_tags(shifted["setting"]) == {"shift": "0 px image shift"}
    assert ssi.setting_tags(plain["setting"]) == {}
    # the long suite's default ICMP budget is its own: on it, a long result is a default row
    long = _result(suite="long", variant="ssi")["setting"]
    assert "motion14000" in long["perception"] and ssi.setting_tags(long) == {}
    assert ssi.setting_tags({**long, "perception": "depth1-layout1-motion1"}) == {
        "perception": "depth1-layout1-motion1 perception"}
    assert ssi.default_setting("goal", "dp")["perception"] == "none"
    # what a variant never reads tags none of its rows: replay trains nothing, state reads no image
    assert ssi.setting_tags({**ssi.default_setting("goal", "replay"), "actions": "delta", "steps": 5}) == {}
    assert ssi.setting_tags({**ssi.default_setting("goal", "state"), "shift": 0.0, "state_shift": 0.03}) == {
        "state_shift": "±3 cm state shift"}
    assert ssi.setting_tags({**ssi.default_setting("goal", "state"), "start_span": 0.05}) == {
        "start_span": "positions over the starts (≥ 5 cm)"}
    assert ssi.setting_tags({**ssi.default_setting("goal", "state"), "start_span": 0.0}) == {
        "start_span": "positions over every step"}
    assert ssi.setting_tags({**ssi.default_setting("goal", "state"), "start_fit": "suite"}) == {
        "start_fit": "start spread over the suite"}
    assert ssi.setting_tags({**ssi.default_setting("goal", "state"), "start_span": 0.0, "start_fit": "suite"}) == {
        "start_span": "positions over every step"}                                # no start spread to measure
    assert ssi.setting_tags({**ssi.default_setting("goal", "dp"), "start_span": 0.02, "start_fit": "suite"}) == {}
    for st in (plain["setting"], long):   # what default_setting says is what a run on no flag records
        tc = ssi.TrainConfig(suite=st["suite"], variant=st["variant"])
        assert ssi.result_setting(tc, ssi.module_configs(tc)["planner"]) == st


def test_ssi_results_table_marks_missing_cells(tmp_path):
    put = lambda **kw: ssi.write_result(_result(**kw), str(tmp_path))   # noqa: E731
    for variant, seed, x in (("ssi", 0, 0.9), ("ssi", 1, 0.8), ("dp", 0, 0.5)):
        put(variant=variant, seed=seed, tasks=1, rollouts={"goal_open_drawer": "1" * int(20 * x) + "0" * int(20 - 20 * x)})
    put(suite="spatial", variant="ssi", tasks=1, rollouts={"spatial_next_to_bowl": "1" * 14 + "0" * 6})
    put(variant="ssi", steps=100, tasks=1, rollouts={"goal_open_drawer": "1" * 2 + "0" * 18})
    put(variant="ssi", seed=1, eval_seed=1, tasks=1, rollouts={"goal_open_drawer": "0" * 10})   # pooled: 16 / 30
    table = ssi.results_table(str(tmp_path)).splitlines()
    assert table[0] == "| setting | variant | spatial | goal |"
    assert table[2:] == ["| 1 task | ssi | 70.0 (n=1, 20 rollouts) | 71.7 ± 25.9 (n=2, 50 rollouts) |",
                         "| 1 task | dp | — | 50.0 (n=1, 20 rollouts) |",
                         "| 1 task, 100 steps | ssi | — | 10.0 (n=1, 20 rollouts) |"]
    # all four suites: the mean of the four and the paper's average beside it
    for suite in ("object", "long"):
        put(suite=suite, variant="ssi", tasks=1, rollouts={sim.SUITES[suite][0].name: "1" * 10 + "0" * 10})
    put(suite="spatial", variant="ssi", tasks=1, steps=100, rollouts={"spatial_next_to_bowl": "0" * 20})
    table = ssi.results_table(str(tmp_path)).splitlines()
    assert table[0] == "| setting | variant | spatial | object | goal | long | mean | paper |"
    assert table[2].endswith("| 71.7 ± 25.9 (n=2, 50 rollouts) | 50.0 (n=1, 20 rollouts) | **60.4** | 80.4 |")
    assert table[3].endswith("| — | — |") and table[4].endswith("| — | — |")
    assert ssi.results_table(str(tmp_path / "none")).startswith("no results in")
    (tmp_path / "notes.json").write_text("{}")
    assert ssi.main(["table", "--results", str(tmp_path)]) == 2


def test_ssi_results_page_and_chart_from_a_headline_setting(tmp_path):
    for suite in sim.SUITES:
        for variant, x in (("ssi", 0.6), ("dp", 0.4)):
            ssi.write_result(_result(suite=suite, variant=variant, tasks=1, steps=10000,
                                     rollouts={sim.SUITES[suite][0].name: "1" * int(20 * x) + "0" * int(20 - 20 * x)}),
                             str(tmp_path))
    ssi.write_result(_result(suite="goal", variant="ssi", rollouts={"goal_open_drawer": "1"}), str(tmp_path))
    page = ssi.results_page(str(tmp_path))
    assert "Headline (1 task, 10000 steps): averaged over the four suites, ssi 60.0%, dp 40.0% — the paper: ssi " \
           "80.4, dp 54.5." in page
    assert page.count("| setting | variant |") == 2 and ssi.results_table(str(tmp_path)) in page
    ssi.draw_chart(str(tmp_path), str(tmp_path / "suites.png"))
    img = cv2.imread(str(tmp_path / "suites.png"))
    assert img.shape == (300, 120 * 6 + 60, 3) and (img != 255).any()


def test_ssi_ladder_pairs_each_rung_with_the_nearest_rung_above(tmp_path):
    t = sim.SUITES["spatial"][0].name
    for variant, won, steps, kinds in (("replay", "1111", 5000, {}), ("state", "1111", 5000, {}),
                                       ("oracle", "1100", 5000, {"lifted its object": 1, "lifted nothing": 1}),
                                       ("dp", "1000", 5000, {}), ("state", "1110", 10000, {}),
                                       ("ssi", "0110", 10000, {"lifted another object": 1})):
        r = _result(suite="spatial", variant=variant, steps=steps, rollouts={t: won})
        ssi.write_result({**r, "outcomes": {t: {"success": won.count("1"), **kinds}}}, str(tmp_path))
    rows = ssi.ladder_table(ssi.result_cells(ssi.load_results(str(tmp_path)))).splitlines()[2:]
    assert rows == ["| default (5,000 steps) | replay | 100.0 (n=1, 4 rollouts) | 0 / 0 / 0 | — |",
                    "| default (5,000 steps) | state | 100.0 (n=1, 4 rollouts) | 0 / 0 / 0 | — |",
                    "| default (5,000 steps) | oracle | 50.0 (n=1, 4 rollouts) | 1 / 0 / 1 | -50.0 ± 28.9 against state (4) |",
                    "| default (5,000 steps) | dp | 25.0 (n=1, 4 rollouts) | 0 / 0 / 0 | -25.0 ± 25.0 against oracle (4) |",
                    "| 10,000 steps | state | 75.0 (n=1, 4 rollouts) | 0 / 0 / 0 | — |",
                    "| 10,000 steps | ssi | 50.0 (n=1, 4 rollouts) | 0 / 1 / 0 | -25.0 ± 25.0 against state (4) |"]
    assert "## The ceiling ladder" in ssi.results_page(str(tmp_path))
    assert ssi.ladder_table(ssi.result_cells(ssi.load_results(str(tmp_path))), suite="goal") is None


def test_ssi_results_md_is_what_table_markdown_prints():
    """RESULTS.md is generated: regenerate it with python ssi.py table --markdown > RESULTS.md."""
    with open(os.path.join(ROOT, "RESULTS.md")) as f:
        assert f.read() == ssi.results_page(os.path.join(ROOT, "results"))


def test_ssi_compare_pairs_rollouts_by_initial_state(tmp_path, capsys):
    def evaluation(run, seed, rollouts, suite="goal"):
        os.makedirs(tmp_path / run, exist_ok=True)
        r = _result(eval_seed=seed, suite=suite, rollouts=rollouts, tasks=len(rollouts))
        (tmp_path / run / f"eval-{seed}.json").write_text(json.dumps(r))

    evaluation("a", 0, {"t1": "1100", "t2": "1010"})
    evaluation("b", 0, {"t1": "1000", "t2": "0110"})
    p = ssi.paired_difference(*ssi.evaluations(str(tmp_path / "a")).values(),
                              *ssi.evaluations(str(tmp_path / "b")).values())
    # d = (0, 1, 0, 0, 1, -1, 0, 0): mean 1/8, sample variance (5 · 0.125² + 2 · 0.875² + 1.125²) / 7 = 2.875 / 7
    assert (p["rollouts"], p["a"], p["b"], p["only_a"], p["only_b"]) == (8, 0.5, 0.375, 2, 1)
    assert abs(p["diff"] - 0.125) < 1e-12 and abs(p["paired_se"] - math.sqrt(2.875 / 7 / 8)) < 1e-12
    # outcomes that follow the initial state: pairing leaves only the disagreements in the error
    same = {"t1": "1100" * 25, "t2": "0011" * 25}
    p = ssi.paired_difference({"rollouts": same}, {"rollouts": {**same, "t2": "1011" + "0011" * 24}})
    assert p["paired_se"] < p["unpaired_se"] / 5 and (p["only_a"], p["only_b"]) == (0, 1)
    evaluation("a", 1, {"t1": "11", "t2": "00"})
    evaluation("b", 1, {"t1": "01", "t2": "00"})
    table = ssi.compare_table(str(tmp_path / "a"), str(tmp_path / "b"))
    assert "| 1 | 4 | 50.0% | 25.0% | +25.0 |" in table and "| all | 12 | 50.0% | 33.3% | +16.7 |" in table
    evaluation("c", 2, {"t1": "1"})
    evaluation("spatial", 0, {"t1": "1"}, suite="spatial")
    os.makedirs(tmp_path / "other")
    (tmp_path / "other" / "eval-0.json").write_text(json.dumps({"tasks": {"t1": 1.0}}))
    for args, needle in ((["a", "c"], "share no evaluation seed"), (["a", "other"], "not an evaluation written by"),
                         (["a", "spatial"], "different suites"), (["a", "missing"], "neither a run folder")):
        assert ssi.main(["compare", *(str(tmp_path / x) for x in args)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and needle in err[0], err


def test_ssi_compare_pools_a_result_file_with_its_cells_other_evaluation_seeds(tmp_path):
    # a fresh clone has results/ but no run folders: a result file stands for its whole cell
    def put(variant, eval_seed, won, **setting):
        return ssi.write_result(_result(2, eval_seed, variant=variant, tasks=1, rollouts={"t1": won}, **setting),
                                str(tmp_path))

    a = put("ssi", 0, "1100")
    put("ssi", 1, "1110")
    put("ssi", 1, "1111", steps=100)       # another setting
    b = put("dp", 1, "0110")
    put("dp", 0, "1000")
    assert sorted(ssi.evaluations(a)) == [0, 1] and sorted(ssi.evaluations(b)) == [0, 1]
    table = ssi.compare_table(a, b)
    assert "| 0 | 4 | 50.0% | 25.0% | +25.0 |" in table and "| 1 | 4 | 75.0% | 50.0% | +25.0 |" in table
    assert "| all | 8 | 62.5% | 37.5% | +25.0 |" in table
    # an eval JSON under another name (a run folder's eval-0.json) stays one evaluation
    other = tmp_path / "eval-0.json"
    other.write_text(open(a).read())
    assert list(ssi.evaluations(str(other))) == [0]


def test_ssi_success_table_gives_the_rollout_standard_error():
    table = ssi.success_table({"tasks": {"a": 0.4, "b": 0.6}, "mean": 0.5, "episodes": 10})
    assert table.splitlines()[-1] == "20 rollouts; standard error of the mean ±11.2 points"
    assert ssi.rollout_stderr(0.0, 80) == 0.0 and abs(ssi.rollout_stderr(0.433, 240) - 0.0320) < 1e-4


def test_ssi_target_actions_replay_the_expert_and_hold_past_the_end():
    """Position targets are the recorded deltas' exact inverse on the demonstrated path: executed through
    delta_action from the measured pose they reproduce the expert's actions and its success."""
    env = sim.make_env("spatial", 0, "panda", render=False)
    ep = sim.record_episode(env, seed=3)
    assert ep["success"]
    targets = ssi.target_actions(ep["actions"], ep["proprio"], env.cfg.pos_scale)
    assert targets[:, 3:].equal(ep["actions"][:, 3:])
    obs, _ = env.reset(seed=3)
    for t, target in enumerate(targets):
        a = ssi.delta_action(target, obs["proprio"], env.cfg.pos_scale)
        assert torch.allclose(a, ep["actions"][t], atol=1e-4), t
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    assert info["success"] and t == len(targets) - 1
    # past an episode's end a target chunk holds the last commanded position, a delta chunk holds still
    cache = {"actions": targets, "proprio": ep["proprio"], "rgb": torch.zeros(len(targets), 2, 3, 8, 8, dtype=torch.uint8),
             "text": torch.zeros(1, 4), "length": torch.tensor([len(targets)]), "start": torch.tensor([0]),
             "image_size": 128}
    pcfg = planner.PlannerConfig.cpu(use_depth=False, use_layout=False, use_tracks=False, text_dim=4, image_size=8,
                                     grid=4)
    last = torch.tensor([len(targets) - 1])
    for actions, held in (("target", targets[-1, :3]), ("delta", torch.zeros(3))):
        tc = ssi.TrainConfig(actions=actions)
        c = {**cache, "actions": targets if actions == "target" else ep["actions"]}
        _, chunk = ssi.planner_batch(c, last, pcfg, tc, torch.Generator(), "cpu", augment=False)
        assert torch.allclose(chunk[0, pcfg.n_obs_steps:, :3], held.expand(pcfg.horizon - pcfg.n_obs_steps, 3))
        assert chunk[0, pcfg.n_obs_steps:, 3:6].abs().max() == 0


# ==============================================================================================================
# libero_env

# The optional real-LIBERO backend: without LIBERO only its import and input checks run; with it (the venv of
# requirements-libero.txt) one cheap episode: task records, observation layout, lazy frames, the expert's success.


def test_libero_env_imports_without_libero_and_names_the_valid_suites():
    assert libero_env.SUITES == ("libero_spatial", "libero_object", "libero_goal", "libero_10")
    assert libero_env.PROPRIO_DIM == 17 and libero_env.STATE_DIM == 9 * libero_env.STATE_OBJECTS
    for call in (lambda: libero_env.make_env("libero_nope", 0), lambda: libero_env.tasks("libero_nope")):
        with pytest.raises(ValueError, match="unknown suite 'libero_nope'; valid: libero_spatial, libero_object"):
            call()


def test_libero_env_task_records():
    pytest.importorskip("libero")
    spatial, obj = libero_env.tasks("libero_spatial"), libero_env.tasks("spatial")
    assert spatial is obj and len(spatial) == 10 and len({t.name for t in spatial}) == 10
    assert spatial[0].name == "black_bowl_between_plate_ramekin_on_plate"
    assert spatial[0].objects == ["black bowl", "plate"]
    assert spatial[0].goal == [["on", "akita_black_bowl_1", "plate_1"]]
    assert libero_env.tasks("libero_object")[0].objects == ["alphabet soup", "basket"]
    assert {"libero_object_swap", "libero_spatial_lan"} <= set(libero_env.suites())
    # a LIBERO-PRO suite that rewords the instruction gets the new wording, one that moves objects the same words
    assert libero_env.base_suite("libero_spatial_lan") == "libero_spatial"
    assert libero_env.tasks("libero_spatial_lan")[0].instruction.startswith("lift the black bowl")
    assert [t.instruction for t in libero_env.tasks("libero_spatial_swap")] == [t.instruction for t in spatial]
    with pytest.raises(ValueError, match="unknown libero_spatial task 10; valid: 0-9"):
        libero_env.make_env("libero_spatial", 10)


def test_libero_env_observation_step_and_expert_episode():
    """Spatial task 0 from LIBERO's init state 0: the sim.py observation layout, frames rendered only when read
    (upright 2-view uint8), clipped actions and refused NaNs, and the scripted expert's success within the limit."""
    pytest.importorskip("libero")
    env = libero_env.make_env("libero_spatial", 0, image_size=64)
    try:
        obs, info = env.reset(options={"init_state": 0})
        assert set(obs) == {"rgb", "proprio", "instruction"} and not info["success"]
        assert obs["instruction"] == env.task.instruction and env.cameras == ["agentview", "eye_in_hand"]
        assert obs["proprio"].shape == (17,) and obs["proprio"].dtype == torch.float32
        assert 0.0 < float(obs["proprio"][9]) < 0.09                       # the open gripper, in metres
        assert not dict.__contains__(obs, "rgb")                           # nothing rendered yet
        rgb = obs["rgb"]
        assert rgb.shape == (2, 64, 64, 3) and rgb.dtype == torch.uint8 and rgb.float().std() > 10
        assert env.state().shape == (libero_env.STATE_DIM,) and "akita_black_bowl_1" in env.object_positions()
        with pytest.raises(ValueError, match="non-finite"):
            env.step([0, 0, float("nan"), 0, 0, 0, -1])
        obs, reward, terminated, truncated, info = env.step(torch.tensor([5.0, 0, 0, 0, 0, 0, -1]))   # clipped
        assert reward == 0.0 and not terminated and not truncated and info["is_success"] is False
        env.reset(options={"init_state": 0})
        while True:
            obs, reward, terminated, truncated, info = env.step(env.expert_action())
            if terminated or truncated:
                break
        assert info["success"] and terminated and reward == 1.0 and env._t < env.max_steps
    finally:
        env.close()


def test_libero_env_expert_opens_drawers_and_turns_on_the_stove():
    """libero_goal's fixture tasks from init state 0, physics only: the expert opens the middle drawer by its handle
    and turns the stove's knob on, each well within the limit; the drawer the bowl must go in is opened first. An
    init state gives the same rollout again after another episode (what outlives LIBERO's set_init_state is reset)."""
    pytest.importorskip("libero")
    for task, plan in ((0, ["open"]), (7, ["turnon"]), (3, ["open", "in"])):
        env = libero_env.make_env("libero_goal", task, render=False)
        try:
            ends = []
            for _ in range(2 if task == 0 else 1):
                env.reset(options={"init_state": 0})
                assert [op.kind for op in env._ops] == plan and not env.success()
                if task == 3:
                    break
                while True:
                    _, _, terminated, truncated, info = env.step(env.expert_action())
                    if terminated or truncated:
                        break
                assert info["success"] and env._t < 300, (task, env._t)
                ends.append((env._t, env.proprio()))
            if task == 0:
                assert ends[0][0] == ends[1][0] and torch.equal(ends[0][1], ends[1][1])
        finally:
            env.close()


def test_libero_env_privileged_labels_of_an_expert_episode():
    """sim.record_episode's labels on LIBERO's model and renderer: metric depth, the segmentation on the objects,
    each task object's box around its body's projection in agentview, a group per movable object and fixture, and
    an exact track of a still point of the table that stays where it is."""
    pytest.importorskip("libero")
    env = libero_env.make_env("libero_spatial", 0, image_size=64, max_steps=12)
    try:
        groups = env.label_groups()
        ep = sim.record_episode(env, 0, labels=True)
        bowl = env._raw.obj_body_id["akita_black_bowl_1"]
    finally:
        env.close()
    lab, T = ep["labels"], len(ep["actions"])
    assert T == 12 and ep["cameras"] == ["agentview", "eye_in_hand"] and env.label_cameras == ["agentview",
                                                                                                "robot0_eye_in_hand"]
    names = lab["box_names"]
    assert names == [n for n, _ in groups] and names[-1] == "gripper" and len(names) == 5 + 2 + 1
    assert names.count("black bowl") == 2 and {"plate", "ramekin", "flat stove"} <= set(names)
    assert lab["boxes"].shape == (T, 2, len(names), 4) and lab["box_valid"][:, 0].all()     # all in agentview
    depth, seg = sim.decode_depth(ep), sim.decode_seg(ep)
    assert depth.shape == seg.shape == (T, 2, 64, 64)
    assert 0.5 < float(depth[:, 0].min()) and float(depth[:, 0].max()) < 6.0                 # agentview: table, wall
    assert 0.02 < float(depth[:, 1].min()) < 0.3                                             # eye in hand: fingers
    # the task's first object: its geoms show, and its box holds its body's projection in agentview
    k = names.index(ep["objects"][0])
    member = torch.zeros(len(lab["geom_body"]) + 1, dtype=torch.bool)
    member[torch.tensor(groups[k][1]) + 1] = True
    assert int(member[seg[0, 0] + 1].sum()) >= 8
    for t in (0, T - 1):
        xy, z = sim.project_points(lab["body_xpos"][t, bowl][None], lab["cam_xpos"][t, 0], lab["cam_xmat"][t, 0],
                                   float(lab["cam_fovy"][0]), 64, 64)
        x0, y0, x1, y1 = lab["boxes"][t, 0, k].tolist()
        assert x0 <= float(xy[0, 0]) <= x1 and y0 <= float(xy[0, 1]) <= y1 and 0.5 < float(z[0]) < 3.0
    # a table pixel near the bottom of agentview: a still body, so its exact track stays put and visible
    body = lab["geom_body"][seg[0, 0, 60].clamp(min=0)]
    still = (seg[0, 0, 60] >= 0) & ((lab["body_xpos"][-1] - lab["body_xpos"][0]).norm(dim=-1)[body] < 1e-6)
    q = torch.tensor([[float(still.nonzero()[0, 0]) + 0.5, 60.5]])
    tracks, vis = sim.episode_tracks(ep, 0, 0, q, horizon=T)
    assert vis.all() and (tracks - q).abs().max() < 0.05, tracks


def test_libero_env_through_ssi_collect_train_eval(tmp_path):
    """The pipeline on LIBERO through the CLI: scripted demonstrations from seeded placements, a few dp steps, one
    rollout from LIBERO's init state 0 under the 600-step limit, its result named by the LIBERO suite; another
    suite than a LIBERO-PRO perturbation of the run's is refused."""
    pytest.importorskip("libero")
    # one thread: a rollout's small torch ops gain nothing from a second one, and lose several-fold on shared cores
    cli = functools.partial(_cli, cwd=tmp_path, threads=1)
    r = cli(["collect", "--suite", "libero_spatial", "--tasks", "1", "--episodes", "2"])
    assert r.returncode == 0 and "expert success: 2/2" in r.stdout, r.stderr[-3000:]
    name = libero_env.tasks("libero_spatial")[0].name
    ep = torch.load(tmp_path / "data" / "libero_spatial_panda" / f"{name}-0.pt", weights_only=True)
    assert ep["suite"] == "libero_spatial" and ep["state"].shape[1] == libero_env.STATE_DIM and ep["success"]
    r = cli(["train", "--suite", "libero_spatial", "--tasks", "1", "--demos", "2", "--variant", "dp", "--steps", "3",
             "--out", "runs/dp"])
    assert r.returncode == 0, r.stderr[-3000:]
    r = cli(["eval", "--run", "runs/dp", "--episodes", "1"])
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "runs" / "dp" / "eval-0.json").read_text())
    assert res["setting"]["suite"] == "libero_spatial" and list(res["rollouts"]) == [name]
    assert 0 < res["control_steps"] <= 600 and os.path.exists(ssi.result_path(res, str(tmp_path / "results")))
    r = cli(["eval", "--run", "runs/dp", "--suite", "libero_object"], timeout=120)
    assert _one_line_error(r, "--suite libero_object", "libero_spatial_lan"), r.stderr[-3000:]


def test_libero_env_ssi_variant_trains_and_evaluates_through_the_cli(tmp_path):
    """The SSI on LIBERO: labelled demonstrations at 64² (one for the planner, two held-out test videos), two steps
    of each perception module and of the planner, one rollout perceiving LIBERO's frames."""
    pytest.importorskip("libero")
    cli = functools.partial(_cli, cwd=tmp_path, threads=1)
    r = cli(["collect", "--suite", "libero_spatial", "--tasks", "1", "--episodes", "3", "--labels",
             "--image-size", "64"])
    assert r.returncode == 0 and "expert success: 3/3" in r.stdout, r.stderr[-3000:]
    r = cli(["train", "--suite", "libero_spatial", "--tasks", "1", "--demos", "1", "--videos", "1", "--variant",
             "ssi", "--steps", "2", "--perception-steps", "2", "--out", "runs/ssi"])
    assert r.returncode == 0 and "expert success: 3/3" in r.stdout, r.stderr[-3000:]
    assert all(os.path.exists(tmp_path / "runs" / "ssi" / f"{m}.pt") for m in ("depth", "layout", "motion"))
    r = cli(["eval", "--run", "runs/ssi", "--episodes", "1"])
    assert r.returncode == 0, r.stderr[-3000:]
    res = json.loads((tmp_path / "runs" / "ssi" / "eval-0.json").read_text())
    assert res["setting"]["suite"] == "libero_spatial" and 0 < res["control_steps"] <= 600
    r = cli(["show", "--run", "runs/ssi", "--step", "2", "--out", "show.png"])     # LIBERO's one embodiment
    assert r.returncode == 0 and "panda on libero_spatial task 0" in r.stdout, r.stderr[-3000:]
    assert cv2.imread(str(tmp_path / "show.png")).shape == (256, 256, 3)
    r = cli(["show", "--run", "runs/ssi", "--robots", "hand", "--out", "hand.png"])
    assert _one_line_error(r, "--robots hand", "panda"), r.stderr[-3000:]


def test_libero_env_rollout_executes_position_targets_as_targets():
    """ssi.py's position targets on LIBERO's OSC_POSE (0.05 m per unit, from the measured grip site, as sim.py's):
    a planner that always plans one position brings the tool there and holds it; read as deltas, it drifts off."""
    pytest.importorskip("libero")
    env = libero_env.make_env("libero_spatial", 0, image_size=32, max_steps=30)
    try:
        obs, _ = env.reset(options={"init_state": 0})
        miss = _constant_plan_misses(env, obs["proprio"][:3] + torch.tensor([0.08, -0.06, 0.05]), "libero_spatial",
                                     init_states=[0])
        assert miss["target"] < 0.005 < 0.05 < miss["delta"], miss
    finally:
        env.close()


def test_libero_env_hdf5_matches_robosuites_obs_and_trains(tmp_path):
    """A short LIBERO episode written as LIBERO's HDF5 file: the proprio from robosuite's own obs (robot0_eef_quat as
    create_dataset.py turns it into ee_ori) is the env's, the file reads back as the episode, and train --hdf5 runs."""
    pytest.importorskip("libero")
    pytest.importorskip("h5py")
    import robosuite.utils.transform_utils as T
    env = libero_env.make_env("libero_spatial", 0, image_size=32, max_steps=4)
    try:
        ep = sim.record_episode(env, 0, extra=type(env).robomimic_record)
        ep["model_file"] = env.model_xml()
        raw = env._raw._get_observations(force_update=True)
        o = {k: torch.from_numpy(v)[None] for k, v in raw.items()}
        ee_ori = torch.from_numpy(T.quat2axisangle(raw["robot0_eef_quat"]))[None]     # as create_dataset.py
        libero = libero_env.robomimic_proprio({"ee_pos": o["robot0_eef_pos"], "joint_states": o["robot0_joint_pos"],
                                               "ee_ori": ee_ori, "gripper_states": o["robot0_gripper_qpos"]})
        assert torch.allclose(libero[0], env.proprio(), atol=1e-5), (libero, env.proprio())
    finally:
        env.close()
    folder = str(tmp_path / "hdf5")
    path = ssi.hdf5_path(folder, env.task)
    assert path.endswith(f"/{env.task.libero_name}_demo.hdf5") and ssi.write_hdf5(path, [ep, ep], env.task) == 2
    back = ssi.read_hdf5(path, env.task, "libero_spatial")[1]
    assert torch.equal(sim.decode_rgb(back), sim.decode_rgb(ep)) and torch.equal(back["actions"], ep["actions"])
    assert torch.allclose(back["proprio"], ep["proprio"], atol=1e-6) and back["instruction"] == ep["instruction"]
    r = _cli(["train", "--suite", "libero_spatial", "--tasks", "1", "--demos", "2", "--variant", "dp", "--steps", "2",
              "--hdf5", folder, "--out", "runs/dp"], tmp_path, threads=1)
    assert r.returncode == 0 and not os.path.exists(tmp_path / "data"), r.stderr[-3000:]
