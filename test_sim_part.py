"""Tests of sim.py core: tasks, expert, success predicates, IK, input checks, recording."""
import math

import pytest
import torch

import sim  # sets MUJOCO_GL=egl before mujoco loads: use sim.mujoco, never import mujoco first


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
    # spatial tasks differ only by the relation in the instruction
    assert len({t.instruction for t in sim.SUITES["spatial"]}) == 10
    assert {"panda", "arx5"} <= set(sim.ROBOTS) and len(sim.ROBOTS) >= 7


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


def test_sim_unstable_state_ends_episode_with_warning():
    env = sim.make_env("goal", 1, "panda", render=False)
    env.reset(seed=0)
    env.data.qvel[:] = float("nan")                          # a blown-up state
    with pytest.warns(UserWarning, match="unstable"):
        _, reward, terminated, truncated, info = env.step([0, 0, 0, 0, 0, 0, -1])
    assert terminated and not truncated and info["unstable"] and not info["success"] and reward == 0
