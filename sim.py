"""sim.py — the simulated benchmark that stands in for LIBERO and for the real ARX-5 arm.

The paper trains and evaluates SSI-Policy on LIBERO (a Panda arm, four suites of ten language-conditioned tasks) and
on a real ARX-5 arm. This module is a small, self-contained MuJoCo equivalent built from primitives only: a tabletop
with cubes, cans, a bowl, a plate, a basket, a box and a cabinet with a sliding drawer; a Panda-like 7-DoF arm, an
ARX-5-like 6-DoF arm, four more arms of other shapes and a floating two-finger "human hand" proxy; four suites
(spatial, object, goal, long) of ten tasks each; a scripted waypoint expert that solves every task on every
embodiment; and the recording of one demonstration in the episode format the rest of the project reads.

Control is LIBERO's (robosuite OSC_POSE, delta): an action is [dx, dy, dz, droll, dpitch, dyaw, gripper] in [-1, 1],
scaled to 0.05 m and 0.5 rad per step (rotation = world-frame axis-angle applied to the current tool orientation),
gripper -1 open / +1 close, 20 Hz (25 physics steps of 2 ms), mapped to joint targets by damped least-squares IK
on the `tool` site (the grip point of every arm). The delta is taken from the MEASURED tool pose, as in robosuite, so
a full action moves the tool ~3.5 cm in one step (the servos lag) and a zero action holds it where it is.
Out-of-range entries are CLIPPED to [-1, 1]; NaN/inf entries are REFUSED with ValueError. An unstable simulation
(NaN state or a MuJoCo warning) ends the episode as a failure (terminated, info["unstable"] = True) with a warning.

Observation: {"rgb": (V, H, W, 3) uint8 (views agentview, eye_in_hand; (0, H, W, 3) when render=False),
"proprio": (PROPRIO_DIM,) float32, "instruction": str}, an `Observation` dict that renders its frames when "rgb" is
first read (of the state it was made in), so steps whose frames nobody reads render nothing. The proprio layout is
the same for every robot so one policy can be trained across embodiments: tool position in the world frame (3), tool
orientation as the first two columns of its rotation matrix (6), gripper opening in metres (1), arm joint positions
zero-padded to 7 (7) -> PROPRIO_DIM = 17.
Privileged state (env.state(), robomimic's "low-dim" objects; the planner's `state` ceiling reads it, no policy
otherwise): per movable scene object in Task.scene order its position (3) and rotation columns 0-1 (6), zero-padded
to STATE_OBJECTS objects, then the drawer opening (1) -> STATE_DIM = 55, the same for every suite.

Suites (LIBERO's spirit): spatial (two identical red cubes, the instruction picks one by relation), object (pick the
X, place it in the basket), goal (one scene, ten goals), long (ten two-stage tasks). Success = all goal predicates:
On(a, b) = a above b, in contact, xy distance < 3 cm; In(a, container); drawer Open (> 12 cm) / Closed (< 1 cm);
plate at the front; placed objects must be released (not touching the gripper). Initial states as LIBERO: one
nominal layout per task, every object jittered ±1.5 cm (cubes ±0.15 rad) per seed (SimConfig.init_jitter).
Robots: panda (7-DoF, Franka kinematics), arx5 (6-DoF, X5 offsets, on a 16 cm pedestal, grasps tilted 0.5 rad so the
short arm reaches the whole table), ur5, xarm7, kinova, viperx, hand (a floating skin-coloured two-finger hand).

Public API
    SUITES: dict suite -> list[Task] (.name, .instruction, .objects)   ROBOTS: list[str]   PROPRIO_DIM = 17
    STATE_DIM = 55;  env.state() -> (STATE_DIM,) float32, the privileged object state
    env = make_env(suite, task, robot="panda", image_size=128, seed=0, render=True, cameras=None, max_steps=None)
    obs, info = env.reset(seed=None);  obs, reward, terminated, truncated, info = env.step(action)
    env.expert_action() -> (7,) float32;  env.success() -> bool;  env.proprio() -> (17,) float32
    env.object_positions() -> scene object key -> world xyz (3,) float64
    env.model / env.data / env.renderer (None without rendering) / env.cameras;  env.label_groups() -> [(phrase, ids)]
    env.label_cameras (the views' camera names in the model) / env.scene_option: what record_episode's labels render
    env.replan_expert(seed=0): the expert restarted from the current state;  env.expert_tracks(labels, query_xy
        (V, N, 2), horizon=16) -> (V, horizon, N, 2) px, query points carried over the expert's next steps
    record_episode(env, seed, labels=False) -> episode dict (keys: its docstring);  decode_rgb(ep) -> (T,V,H,W,3) uint8
    expert_stats(suite, robot, seeds, max_steps) -> task -> {success, mean_steps, max_steps};  expert_success(...)
    bench() -> dict(sim_steps_per_s, mj_steps_per_s)
    gym_env(suite, task, robot="panda", image_size=128, render_mode="rgb_array", max_steps=None) -> gymnasium.Env
        (optional gymnasium): Dict(rgb, proprio) observations, Box(-1, 1, (7,)) actions, info["is_success"]
    privileged labels (section at the end): encode_png, decode_png, frame_labels, pose_labels, stack_labels,
    decode_depth, decode_seg, carried_points, episode_tracks

Example
    env = make_env("object", 0, robot="arx5")
    ep = record_episode(env, seed=3)          # the scripted expert's demonstration
    frames = decode_rgb(ep)                   # (T, 2, 128, 128, 3)
"""
import math
import os
import random
import time
import warnings
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2
import mujoco
import torch


@dataclass
class SimConfig:
    cameras: tuple = ("agentview", "eye_in_hand")
    substeps: int = 25          # 2 ms physics steps per 20 Hz control step
    ramp_chunks: int = 5        # joint targets move in 5 increments per control step (jumps drop grasped objects)
    pos_scale: float = 0.05     # m per unit action
    rot_scale: float = 0.5      # rad per unit action
    ik_damping: float = 0.03
    ik_iters: int = 2
    expert_noise: float = 0.03  # std of the noise added to the expert's translation actions
    settle_steps: int = 40      # physics steps after placing the objects
    # LIBERO's initial states: each task has one nominal layout (drawn from its name) and every episode jitters each
    # object inside a small region around it (LIBERO's bddl init regions are 2-5 cm boxes, yaw mostly fixed).
    # Uniform over the table instead (init_jitter None), 10 demonstrations cannot cover the layouts: even a planner
    # on privileged object positions then fails.
    init_jitter: float | None = 0.015   # m, uniform ± per object around the nominal position
    init_yaw_jitter: float = 0.15       # rad, ± around the nominal yaw of a cube


CFG = SimConfig()
PROPRIO_DIM = 17
STATE_OBJECTS = 6                # the most movable objects of any task
STATE_DIM = 9 * STATE_OBJECTS + 1
START_POS = (0.46, 0.0, 0.32)   # every robot starts with its tool here, pointing down


def _bad(what: str, value, choices) -> ValueError:
    return ValueError(f"unknown {what} {value!r}; valid: {', '.join(str(c) for c in choices)}")


# ---------------------------------------------------------------------------------------------- rotations (torch)
def _rot_down(yaw: float) -> torch.Tensor:
    """Tool frame pointing down (z = -world z), fingers closing along world -y rotated by yaw about world z."""
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]], dtype=torch.float64)


def _exp(w: torch.Tensor) -> torch.Tensor:
    """Rotation matrix of an axis-angle vector (Rodrigues; plain floats: 3x3 torch ops cost more than they do)."""
    x, y, z = w.tolist()
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-9:
        return torch.eye(3, dtype=torch.float64)
    x, y, z = x / th, y / th, z / th
    s, c = math.sin(th), math.cos(th)
    v = 1 - c
    return torch.tensor([[c + x * x * v, x * y * v - z * s, x * z * v + y * s],
                         [y * x * v + z * s, c + y * y * v, y * z * v - x * s],
                         [z * x * v - y * s, z * y * v + x * s, c + z * z * v]], dtype=torch.float64)


def _log(R: torch.Tensor) -> torch.Tensor:
    """Axis-angle vector of a rotation matrix."""
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    cos = max(-1.0, min(1.0, (a + e + i - 1) / 2))
    th = math.acos(cos)
    v = [(h - f) / 2, (c - g) / 2, (d - b) / 2]
    if th < 1e-6:
        return torch.tensor(v, dtype=torch.float64)
    if math.pi - th < 1e-3:  # near pi the skew part vanishes; take the axis from the diagonal
        ax = [math.sqrt(max(0.0, (x + 1) / 2)) for x in (a, e, i)]
        k = max(range(3), key=lambda j: ax[j])
        row = [(a, b, c), (d, e, f), (g, h, i)][k]
        ax = [(row[j] + [(a, d, g), (b, e, h), (c, f, i)][k][j]) / (4 * ax[k]) if j != k else ax[k] for j in range(3)]
        n = math.sqrt(sum(x * x for x in ax))
        return torch.tensor([x / n * th for x in ax], dtype=torch.float64)
    return torch.tensor(v, dtype=torch.float64) * (th / math.sin(th))


def _yaw_quat(yaw: float) -> list:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def _f(v) -> str:
    return " ".join(f"{x:.5g}" for x in v)


# ---------------------------------------------------------------------------------------------- robots
@dataclass
class ArmSpec:
    """A serial arm: links[i] = (pos in parent, euler xyz in parent, joint type 'hinge'|'slide', axis, range)."""
    name: str
    links: list
    kp: list
    home: list                      # IK seed (the documented home for Panda)
    hand_pos: tuple = (0, 0, 0)     # flange -> hand frame (z = approach, y = finger closing axis)
    hand_euler: tuple = (0, 0, 0)
    tool: float = 0.1034            # hand origin -> grip point along hand z
    stroke: float = 0.04            # per finger (m)
    base: tuple = (0.0, 0.0, 0.0)
    radius: float = 0.05            # link capsule radius
    link_rgba: tuple = (0.9, 0.9, 0.9, 1)
    joint_rgba: tuple = (0.2, 0.2, 0.2, 1)
    hand_rgba: tuple = (0.25, 0.25, 0.25, 1)
    finger_rgba: tuple = (0.15, 0.15, 0.15, 1)
    palm: tuple = (0.02, 0.065, 0.02)    # palm half sizes (x, y, z) in the hand frame
    finger: tuple = (0.01, 0.009, 0.028)  # finger half sizes (x, thickness y, length z)
    visible_links: bool = True
    pitch: float = 0.0              # grasp tilt about the finger axis (rad): short arms reach further tilted


P2 = math.pi / 2
ARMS = {
    "panda": ArmSpec(
        "panda",
        links=[((0, 0, 0.333), (0, 0, 0), "hinge", (0, 0, 1), (-2.8973, 2.8973)),
               ((0, 0, 0), (-P2, 0, 0), "hinge", (0, 0, 1), (-1.7628, 1.7628)),
               ((0, -0.316, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-2.8973, 2.8973)),
               ((0.0825, 0, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-3.0718, -0.0698)),
               ((-0.0825, 0.384, 0), (-P2, 0, 0), "hinge", (0, 0, 1), (-2.8973, 2.8973)),
               ((0, 0, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-0.0175, 3.7525)),
               ((0.088, 0, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-2.8973, 2.8973))],
        kp=[4500, 4500, 3500, 3500, 2000, 2000, 2000],
        home=[0, 0, 0, -1.5708, 0, 1.5708, -0.7853],
        hand_pos=(0, 0, 0.107), hand_euler=(0, 0, -math.pi / 4), tool=0.1034, stroke=0.04, radius=0.055),
    "arx5": ArmSpec(
        "arx5",
        links=[((0, 0, 0.0603), (0, 0, 0), "hinge", (0, 0, 1), (-3.14, 2.618)),
               ((0.02, 0, 0.0402), (0, 0, 0), "hinge", (0, 1, 0), (-0.05, 3.5)),
               ((-0.264, 0, 0), (math.pi, 0, 0), "hinge", (0, 1, 0), (-0.1, 3.2)),
               ((0.245, 0, -0.056), (0, 0, 0), "hinge", (0, 1, 0), (-1.6, 1.55)),
               ((0.06575, -0.001, -0.0825), (0, 0, 0), "hinge", (0, 0, 1), (-1.57, 1.57)),
               ((0.02845, 0, 0.0825), (math.pi, 0, 0), "hinge", (1, 0, 0), (-2.0, 2.0))],
        kp=[800, 800, 600, 300, 200, 200],
        home=[0, 1.08, 1.0, -0.99, 0, 0],
        hand_euler=(0, P2, math.pi), tool=0.145, stroke=0.044, base=(0.2, 0, 0.16), radius=0.03, pitch=0.5,
        link_rgba=(0.12, 0.12, 0.13, 1), joint_rgba=(0.7, 0.7, 0.72, 1), hand_rgba=(0.6, 0.6, 0.62, 1),
        finger_rgba=(0.1, 0.1, 0.1, 1), palm=(0.025, 0.07, 0.02)),
    "ur5": ArmSpec(
        "ur5",
        links=[((0, 0, 0.163), (0, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0.138, 0), (0, P2, 0), "hinge", (0, 1, 0), (-6.28, 6.28)),
               ((0, -0.131, 0.425), (0, 0, 0), "hinge", (0, 1, 0), (-3.14, 3.14)),
               ((0, 0, 0.392), (0, P2, 0), "hinge", (0, 1, 0), (-6.28, 6.28)),
               ((0, 0.127, 0), (0, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0, 0.1), (0, 0, 0), "hinge", (0, 1, 0), (-6.28, 6.28))],
        kp=[3000, 3000, 2000, 1000, 1000, 1000],
        home=[0, -1.8, 1.8, -1.57, -1.57, 0],
        hand_pos=(0, 0.1, 0), hand_euler=(-P2, 0, 0), tool=0.13, stroke=0.0425, base=(-0.05, 0, 0), radius=0.045,
        link_rgba=(0.55, 0.65, 0.75, 1), joint_rgba=(0.15, 0.3, 0.45, 1), hand_rgba=(0.1, 0.1, 0.1, 1),
        finger_rgba=(0.3, 0.3, 0.3, 1), palm=(0.03, 0.07, 0.03), finger=(0.014, 0.008, 0.026)),
    "xarm7": ArmSpec(
        "xarm7",
        links=[((0, 0, 0.267), (0, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0, 0), (-P2, 0, 0), "hinge", (0, 0, 1), (-2.059, 2.0944)),
               ((0, -0.293, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0.0525, 0, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-3.9, -0.05)),
               ((-0.0775, 0.3425, 0), (-P2, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-0.1, 3.9)),
               ((0.076, 0, 0), (P2, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28))],
        kp=[3000, 3000, 2500, 2500, 1500, 1500, 1500],
        home=[0, 0, 0, -1.6, 0, 1.6, 0],
        hand_pos=(0, 0, 0.097), tool=0.12, stroke=0.042, base=(0.02, 0, 0), radius=0.045,
        link_rgba=(0.97, 0.97, 0.95, 1), joint_rgba=(0.05, 0.05, 0.05, 1), hand_rgba=(0.85, 0.85, 0.85, 1),
        finger_rgba=(0.05, 0.05, 0.05, 1), palm=(0.028, 0.065, 0.025), finger=(0.012, 0.01, 0.03)),
    "kinova": ArmSpec(
        "kinova",
        links=[((0, 0, 0.1564), (math.pi, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0.0054, -0.1284), (P2, 0, 0), "hinge", (0, 0, 1), (-2.41, 2.41)),
               ((0, -0.2104, -0.0064), (-P2, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0.0064, -0.2104), (P2, 0, 0), "hinge", (0, 0, 1), (-2.66, 2.66)),
               ((0, -0.2084, -0.0064), (-P2, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28)),
               ((0, 0, -0.1059), (P2, 0, 0), "hinge", (0, 0, 1), (-2.23, 2.23)),
               ((0, -0.1059, 0), (-P2, 0, 0), "hinge", (0, 0, 1), (-6.28, 6.28))],
        kp=[2500, 2500, 2000, 2000, 1200, 1200, 1200],
        home=[0, 0.26, 3.14, -2.27, 0, 0.96, 1.57],
        hand_pos=(0, 0, -0.0615), hand_euler=(math.pi, 0, 0), tool=0.13, stroke=0.04, base=(0.02, 0, 0),
        radius=0.04, link_rgba=(0.3, 0.32, 0.35, 1), joint_rgba=(0.55, 0.57, 0.6, 1),
        hand_rgba=(0.2, 0.2, 0.22, 1), finger_rgba=(0.55, 0.4, 0.2, 1), palm=(0.03, 0.07, 0.035),
        finger=(0.016, 0.008, 0.025)),
    "viperx": ArmSpec(
        "viperx",
        links=[((0, 0, 0.079), (0, 0, 0), "hinge", (0, 0, 1), (-3.14, 3.14)),
               ((0, 0, 0.04805), (0, 0, 0), "hinge", (0, 1, 0), (-1.88, 1.99)),
               ((0.05955, 0, 0.3), (0, 0, 0), "hinge", (0, 1, 0), (-2.15, 1.6)),
               ((0.2, 0, 0), (0, 0, 0), "hinge", (1, 0, 0), (-3.14, 3.14)),
               ((0.1, 0, 0), (0, 0, 0), "hinge", (0, 1, 0), (-1.75, 2.15)),
               ((0.07, 0, 0), (0, 0, 0), "hinge", (1, 0, 0), (-3.14, 3.14))],
        kp=[1500, 1500, 1000, 500, 500, 300],
        home=[0, 0.3, 0.3, 0, 1.0, 0],
        hand_euler=(0, P2, math.pi), tool=0.11, stroke=0.037, base=(0.1, 0, 0), radius=0.025,
        link_rgba=(0.08, 0.08, 0.08, 1), joint_rgba=(0.8, 0.1, 0.1, 1), hand_rgba=(0.08, 0.08, 0.08, 1),
        finger_rgba=(0.8, 0.1, 0.1, 1), palm=(0.02, 0.07, 0.02), finger=(0.01, 0.008, 0.028)),
    "hand": ArmSpec(
        "hand",
        links=[((0.46, 0, 0.5), (0, 0, 0), "slide", (1, 0, 0), (-0.4, 0.5)),
               ((0, 0, 0), (0, 0, 0), "slide", (0, 1, 0), (-0.6, 0.6)),
               ((0, 0, 0), (0, 0, 0), "slide", (0, 0, 1), (-0.55, 0.4)),
               ((0, 0, 0), (math.pi, 0, 0), "hinge", (0, 0, 1), (-3.14, 3.14)),
               ((0, 0, 0), (0, 0, 0), "hinge", (0, 1, 0), (-1.5, 1.5)),
               ((0, 0, 0), (0, 0, 0), "hinge", (1, 0, 0), (-1.5, 1.5))],
        kp=[3000, 3000, 3000, 300, 300, 300],
        home=[0, 0, -0.18, 0, 0, 0],
        tool=0.1, stroke=0.045, visible_links=False, hand_rgba=(0.93, 0.72, 0.6, 1),
        finger_rgba=(0.9, 0.68, 0.56, 1), palm=(0.03, 0.065, 0.03), finger=(0.012, 0.011, 0.034)),
}
ROBOTS = list(ARMS)


def _arm_xml(a: ArmSpec) -> tuple:
    """(worldbody snippet, actuator snippet, contact-exclude snippet) of one arm; names prefixed 'r_'."""
    body = [f'<body name="r_base" pos="{_f(a.base)}">']
    if a.visible_links:  # a pedestal down to the table
        h = (a.base[2] + 0.03) / 2
        body.append(f'<geom type="cylinder" size="{a.radius * 1.3:.4g} {h:.4g}" pos="0 0 {0.03 - h:.4g}" '
                    f'rgba="{_f(a.joint_rgba)}" contype="0" conaffinity="0"/>')
    close = ["</body>"]
    acts = []
    n = len(a.links)
    for i, (pos, euler, jtype, axis, rng) in enumerate(a.links):
        nxt = a.links[i + 1][0] if i + 1 < n else a.hand_pos
        body.append(f'<body name="r_l{i}" pos="{_f(pos)}" euler="{_f(euler)}" gravcomp="1">'
                    '<inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>'
                    f'<joint name="r_j{i}" type="{jtype}" axis="{_f(axis)}" range="{_f(rng)}" armature="0.1" '
                    'damping="1"/>')
        if a.visible_links:
            body.append(f'<geom type="sphere" size="{a.radius:.4g}" rgba="{_f(a.joint_rgba)}" contype="0" '
                        'conaffinity="0"/>')
            if sum(x * x for x in nxt) > 1e-6:
                body.append(f'<geom type="capsule" fromto="0 0 0 {_f(nxt)}" size="{a.radius * 0.85:.4g}" '
                            f'rgba="{_f(a.link_rgba)}" contype="0" conaffinity="0"/>')
        close.append("</body>")
        acts.append(f'<position name="r_a{i}" joint="r_j{i}" kp="{a.kp[i]}" kv="{a.kp[i] / 40:.4g}" '
                    f'ctrlrange="{_f(rng)}"/>')
    px, py, pz = a.palm
    fx, fy, fz = a.finger
    fz0 = a.tool + 0.012 - fz  # fingertips 12 mm beyond the grip point
    body.append(f'<body name="r_hand" pos="{_f(a.hand_pos)}" euler="{_f(a.hand_euler)}" gravcomp="1">'
                '<inertial pos="0 0 0" mass="0.5" diaginertia="0.002 0.002 0.002"/>'
                f'<geom name="r_palm" type="box" size="{px} {py} {pz}" pos="0 0 {fz0 - fz - pz:.4g}" '
                f'rgba="{_f(a.hand_rgba)}" contype="1" conaffinity="1"/>'
                f'<site name="tool" pos="0 0 {a.tool}" size="0.005" rgba="1 0 0 0"/>'
                f'<camera name="eye_in_hand" pos="{px + 0.03:.4g} 0 {fz0 - fz - 2 * pz:.4g}" '
                'xyaxes="0 -1 0 -1 0 0" fovy="75"/>')
    for side, sgn in (("l", 1), ("r", -1)):
        body.append(f'<body name="r_finger_{side}" gravcomp="1">'
                    '<inertial pos="0 0 0" mass="0.05" diaginertia="1e-5 1e-5 1e-5"/>'
                    f'<joint name="r_f{side}" type="slide" axis="0 {sgn} 0" range="0 {a.stroke}" damping="5" '
                    'armature="0.01"/>'
                    f'<geom name="r_pad_{side}" type="box" size="{fx} {fy} {fz}" pos="0 {sgn * fy:.4g} {fz0:.4g}" '
                    f'rgba="{_f(a.finger_rgba)}" friction="1.5 0.02 0.001" condim="4" contype="1" '
                    'conaffinity="1"/></body>')
        acts.append(f'<position name="r_g{side}" joint="r_f{side}" kp="1500" kv="30" ctrlrange="0 {a.stroke}" '
                    'forcerange="-30 30"/>')
    body.append("</body>")
    excl = ('<exclude body1="r_hand" body2="r_finger_l"/><exclude body1="r_hand" body2="r_finger_r"/>'
            '<exclude body1="r_finger_l" body2="r_finger_r"/>')
    return "".join(body) + "".join(reversed(close)), "".join(acts), excl


# ---------------------------------------------------------------------------------------------- scene objects
COLORS = {"red": (0.85, 0.1, 0.1, 1), "green": (0.1, 0.7, 0.2, 1), "blue": (0.1, 0.25, 0.85, 1),
          "yellow": (0.95, 0.85, 0.1, 1), "purple": (0.55, 0.2, 0.75, 1), "orange": (1.0, 0.5, 0.05, 1),
          "cyan": (0.1, 0.8, 0.85, 1), "white": (0.95, 0.95, 0.95, 1), "pink": (1.0, 0.45, 0.7, 1),
          "gray": (0.5, 0.5, 0.5, 1)}
CUBE_H, CAN_R, CAN_H = 0.02, 0.022, 0.035
PLATE_R, PLATE_H = 0.08, 0.007
BOWL_R, BOWL_WALL, BOWL_H = 0.065, 0.004, 0.022   # wall centre radius, half thickness, half height
BASKET_IN, BASKET_H = 0.075, 0.03
BOX_HALF = (0.05, 0.05, 0.025)
CAB_POS, CAB_HALF = (0.62, 0.30), (0.11, 0.10, 0.075)
DRAWER_STROKE, DRAWER_OPEN, DRAWER_CLOSED = 0.16, 0.12, 0.01
HANDLE_OFF, HANDLE_Z = 0.075, 0.07   # bar stand-off from the drawer face, bar height
DRAWER_DY = CAB_HALF[1] - 0.018     # drawer half depth: clear of the carcass back wall, so no standing contact
FOOTPRINT = {"cube": 0.03, "can": 0.03, "plate": PLATE_R, "bowl": BOWL_R + 0.01, "basket": BASKET_IN + 0.03,
             "box": 0.07, "cabinet": 0.0}


@dataclass
class Obj:
    key: str       # body name
    kind: str      # cube can plate bowl basket box cabinet
    phrase: str    # what the instruction calls it
    color: str = "white"


def _obj_xml(o: Obj) -> str:
    c = _f(COLORS.get(o.color, (0.9, 0.9, 0.9, 1)))
    g = 'contype="1" conaffinity="1" friction="1 0.01 0.001"'
    if o.kind == "cube":
        geoms = [f'<geom type="box" size="{CUBE_H} {CUBE_H} {CUBE_H}" mass="0.05" rgba="{c}" {g}/>']
    elif o.kind == "can":
        geoms = [f'<geom type="cylinder" size="{CAN_R} {CAN_H}" mass="0.06" rgba="{c}" {g}/>']
    elif o.kind == "plate":
        geoms = [f'<geom type="cylinder" size="{PLATE_R} {PLATE_H}" mass="0.2" rgba="{c}" {g}/>']
    elif o.kind == "box":
        geoms = [f'<geom type="box" size="{_f(BOX_HALF)}" mass="1.5" rgba="0.6 0.42 0.25 1" {g}/>']
    elif o.kind == "bowl":
        geoms = [f'<geom type="cylinder" size="{BOWL_R} 0.004" pos="0 0 -{BOWL_H - 0.004}" mass="0.1" rgba="{c}" {g}/>']
        half_len = BOWL_R * math.tan(math.pi / 8) + BOWL_WALL
        for k in range(8):
            a = k * math.pi / 4
            geoms.append(f'<geom type="box" size="{BOWL_WALL} {half_len:.4g} {BOWL_H - 0.002}" '
                         f'pos="{BOWL_R * math.cos(a):.4g} {BOWL_R * math.sin(a):.4g} 0.002" euler="0 0 {a:.4g}" '
                         f'mass="0.01" rgba="{c}" {g}/>')
    elif o.kind == "basket":
        w, t, h = BASKET_IN, 0.005, BASKET_H
        geoms = [f'<geom type="box" size="{w + 2 * t} {w + 2 * t} {t}" pos="0 0 {-h + t}" mass="1" rgba="{c}" {g}/>']
        for x, y, sx, sy in ((w + t, 0, t, w + 2 * t), (-w - t, 0, t, w + 2 * t),
                             (0, w + t, w, t), (0, -w - t, w, t)):
            geoms.append(f'<geom type="box" size="{sx} {sy} {h - t}" pos="{x} {y} {t}" mass="0.2" rgba="{c}" {g}/>')
    elif o.kind == "cabinet":
        return _cabinet_xml()
    else:
        raise _bad("object kind", o.kind, list(FOOTPRINT))
    return f'<body name="{o.key}"><freejoint/>{"".join(geoms)}</body>'


def _cabinet_xml() -> str:
    """A fixed carcass open at -y with a drawer sliding out towards -y (towards the table centre)."""
    (cx, cy), (hx, hy, hz), t = CAB_POS, CAB_HALF, 0.008
    wood, dr = "0.55 0.35 0.2 1", "0.7 0.5 0.3 1"
    g = 'contype="1" conaffinity="1"'
    carcass = [f'<geom type="box" size="{t} {hy} {hz}" pos="{hx - t} 0 {hz}" rgba="{wood}" {g}/>',
               f'<geom type="box" size="{t} {hy} {hz}" pos="{-hx + t} 0 {hz}" rgba="{wood}" {g}/>',
               f'<geom type="box" size="{hx} {t} {hz}" pos="0 {hy - t} {hz}" rgba="{wood}" {g}/>',
               f'<geom name="cabinet_top" type="box" size="{hx} {hy - 0.006} {t}" pos="0 0.006 {2 * hz - t}" '
               f'rgba="{wood}" {g}/>',
               f'<geom type="box" size="{hx} {hy} {t / 2}" pos="0 0 {t / 2}" rgba="{wood}" {g}/>']
    dx, dy, dh, dz0 = hx - 2 * t - 0.002, DRAWER_DY, 0.045, t + 0.002   # drawer half sizes and bottom height
    drawer = [f'<geom type="box" size="{dx} {dy} {t / 2}" pos="0 0 {dz0 + t / 2}" rgba="{dr}" {g}/>',
              f'<geom type="box" size="{t / 2} {dy} {dh}" pos="{dx - t / 2} 0 {dz0 + dh}" rgba="{dr}" {g}/>',
              f'<geom type="box" size="{t / 2} {dy} {dh}" pos="{-dx + t / 2} 0 {dz0 + dh}" rgba="{dr}" {g}/>',
              f'<geom type="box" size="{dx} {t / 2} {dh}" pos="0 {dy - t / 2} {dz0 + dh}" rgba="{dr}" {g}/>',
              f'<geom type="box" size="{dx} {t / 2} {dh}" pos="0 {-dy + t / 2} {dz0 + dh}" rgba="{dr}" {g}/>',
              f'<geom type="capsule" fromto="-0.04 {-dy - HANDLE_OFF} {HANDLE_Z} 0.04 {-dy - HANDLE_OFF} {HANDLE_Z}" '
              f'size="0.006" rgba="0.8 0.8 0.8 1" {g}/>']
    for x in (-0.035, 0.035):
        drawer.append(f'<geom type="cylinder" fromto="{x} {-dy} {HANDLE_Z} {x} {-dy - HANDLE_OFF} {HANDLE_Z}" '
                      f'size="0.005" rgba="0.8 0.8 0.8 1" {g}/>')
    return (f'<body name="cabinet" pos="{cx} {cy} 0">{"".join(carcass)}'
            f'<body name="drawer" pos="0 0 0"><inertial pos="0 0 0.05" mass="0.5" diaginertia="0.01 0.01 0.01"/>'
            f'<joint name="drawer" type="slide" axis="0 -1 0" range="0 {DRAWER_STROKE}" damping="8" '
            f'frictionloss="0.5"/>{"".join(drawer)}</body></body>')


def _camera_xyaxes(pos, target) -> str:
    f = torch.tensor(target, dtype=torch.float64) - torch.tensor(pos, dtype=torch.float64)
    f = f / f.norm()
    x = torch.linalg.cross(f, torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64))
    x = x / x.norm()
    y = torch.linalg.cross(x, f)
    return _f(x.tolist() + y.tolist())


def build_xml(objects: list, robot: str) -> str:
    """The MJCF of one scene: table, lights, agentview camera, the objects and the arm."""
    arm, acts, excl = _arm_xml(ARMS[robot])
    cam_pos, cam_target = (1.0, 0.0, 0.6), (0.5, 0.0, 0.02)
    return f"""<mujoco model="ssi_tabletop">
<compiler angle="radian" autolimits="true"/>
<option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
<visual><quality shadowsize="0" offsamples="0" numquads="1" numslices="12" numstacks="3"/><global offwidth="1024" offheight="1024"/></visual>
<worldbody>
<light directional="true" pos="0.5 0 2" dir="0 0 -1" diffuse="0.6 0.6 0.6"/>
<light pos="1.2 -0.8 1.5" dir="-0.6 0.5 -0.8" diffuse="0.3 0.3 0.3"/>
<geom name="floor" type="plane" size="3 3 1" pos="0 0 -0.75" rgba="0.35 0.35 0.38 1" contype="0" conaffinity="0"/>
<geom name="table" type="box" size="0.5 0.65 0.02" pos="0.45 0 -0.02" rgba="0.78 0.72 0.62 1"
      contype="0" conaffinity="0"/>
<!-- collisions use a plane (fewer contacts than a box); hidden, so renders draw no grid of plane quads -->
<geom name="table_top" type="plane" size="0.5 0.65 0.5" pos="0.45 0 0" rgba="0 0 0 0" group="3"
      contype="1" conaffinity="1" friction="0.7 0.01 0.001"/>
<camera name="agentview" pos="{_f(cam_pos)}" xyaxes="{_camera_xyaxes(cam_pos, cam_target)}" fovy="55"/>
{arm}
{"".join(_obj_xml(o) for o in objects)}
</worldbody>
<contact>{excl}</contact>
<actuator>{acts}</actuator>
</mujoco>"""


# ---------------------------------------------------------------------------------------------- tasks
WORKSPACE = (0.36, 0.68, -0.24, 0.24)            # x0, x1, y0, y1 where objects are placed
CAB_KEEPOUT = (0.47, 0.78, -0.06, 0.45)          # cabinet, its opened drawer and handle
PLATE_FAR = (0.56, 0.64, -0.22, -0.12)           # where the plate starts when it must be pushed to the front
FRONT_X = 0.44                                   # "front" = plate centre closer to the robot than this


@dataclass
class Task:
    name: str
    instruction: str
    objects: list                  # phrases of the task-relevant objects named in the instruction
    scene: list                    # Obj list
    goals: list                    # predicates, all must hold: ("on", a, b) ("in", a, b) ("open",) ("closed",) ("front", a)
    plan: list                     # expert ops: ("pick", a, dest, mode[, (dx, dy)]) ("open",) ("close",) ("push", a)
    fixed: dict = field(default_factory=dict)   # key -> ("on", b) | ("in", b) | ("between", b, c): initial placement
    accept: object = None          # layout -> bool: the relation that makes the instruction true (spatial)
    region: dict = field(default_factory=dict)  # key -> (x0, x1, y0, y1)
    drawer: float = 0.0            # initial drawer opening (m)
    layout_id: str = ""            # tasks with the same id share one nominal layout (LIBERO-goal); "" = the name


def _o(kind, color="", key=None, phrase=None):
    phrase = phrase or (f"{color} {kind}".strip())
    return Obj(key or phrase.replace(" ", "_"), kind, phrase, color)


def _near(a, b, lay, scene_fp):
    (ax, ay, *_), (bx, by, *_) = lay[a], lay[b]
    return math.hypot(ax - bx, ay - by) < scene_fp[a] + scene_fp[b] + 0.06


def _spatial() -> list:
    scene = [_o("plate", "white", "plate", "plate"), _o("bowl", "gray", "bowl", "bowl"),
             _o("box", "", "box", "box"), _o("can", "yellow", "can", "yellow can"),
             _o("cube", "red", "cube_t", "red cube"), _o("cube", "red", "cube_d", "red cube")]
    fp = {o.key: FOOTPRINT[o.kind] for o in scene}

    def near(landmark):
        return lambda L: _near("cube_t", landmark, L, fp) and not _near("cube_d", landmark, L, fp) and \
            math.dist(L["cube_d"][:2], L[landmark][:2]) > 0.2

    far = lambda L: math.dist(L["cube_t"][:2], L["cube_d"][:2]) > 0.15  # noqa: E731
    rel = [("next_to_bowl", "next to the bowl", {}, near("bowl")),
           ("next_to_box", "next to the box", {}, near("box")),
           ("on_box", "on the box", {"cube_t": ("on", "box")}, far),
           ("between_bowl_box", "between the bowl and the box", {"cube_t": ("between", "bowl", "box")}, far),
           ("next_to_can", "next to the yellow can", {}, near("can")),
           ("in_bowl", "in the bowl", {"cube_t": ("in", "bowl")}, far),
           ("front", "closest to the robot", {}, lambda L: L["cube_t"][0] < L["cube_d"][0] - 0.12),
           ("back", "farthest from the robot", {}, lambda L: L["cube_t"][0] > L["cube_d"][0] + 0.12),
           ("left", "on the left", {}, lambda L: L["cube_t"][1] > L["cube_d"][1] + 0.15),
           ("right", "on the right", {}, lambda L: L["cube_t"][1] < L["cube_d"][1] - 0.15)]
    return [Task(f"spatial_{n}", f"pick up the red cube {r} and place it on the plate", ["red cube", "plate"],
                 scene, [("on", "cube_t", "plate")], [("pick", "cube_t", "plate", "on")], fixed=fx, accept=acc)
            for n, r, fx, acc in rel]


OBJECT_ITEMS = [("cube", "red"), ("cube", "green"), ("cube", "blue"), ("cube", "yellow"), ("cube", "purple"),
                ("can", "orange"), ("can", "cyan"), ("can", "white"), ("can", "pink"), ("can", "gray")]


def _object() -> list:
    tasks = []
    for i, (kind, color) in enumerate(OBJECT_ITEMS):
        items = [OBJECT_ITEMS[(i + k) % 10] for k in (0, 2, 5, 7, 9)]
        scene = [_o("basket", "orange", "basket", "basket")] + [_o(k, c) for k, c in items]
        t = scene[1]
        tasks.append(Task(f"object_{color}_{kind}", f"pick up the {t.phrase} and place it in the basket",
                          [t.phrase, "basket"], scene, [("in", t.key, "basket")], [("pick", t.key, "basket", "in")]))
    return tasks


def _push_lane_clear(scene: list):
    """Layout test for push tasks: no object in the plate's path to the front nor where the fingers come down."""
    fp = {o.key: FOOTPRINT[o.kind] for o in scene}

    def ok(L):
        px, py, *_ = L["plate"]
        x0, x1 = FRONT_X - 0.04 - PLATE_R, px + PLATE_R + 0.05
        return all(not (x - fp[k] < x1 and x + fp[k] > x0 and abs(y - py) < PLATE_R + fp[k])
                   for k, (x, y, *_) in L.items() if k != "plate")
    return ok


def _goal() -> list:
    cab, plate, bowl = _o("cabinet", "", "cabinet", "cabinet"), _o("plate", "white", "plate", "plate"), \
        _o("bowl", "gray", "bowl", "bowl")
    scene = [cab, plate, bowl, _o("cube", "red"), _o("cube", "green"), _o("can", "yellow")]
    reg = {"plate": PLATE_FAR}
    spec = [("open_drawer", "open the drawer", ["drawer"], [("open",)], [("open",)]),
            ("red_cube_on_plate", "put the red cube on the plate", ["red cube", "plate"],
             [("on", "red_cube", "plate")], [("pick", "red_cube", "plate", "on")]),
            ("green_cube_in_bowl", "put the green cube in the bowl", ["green cube", "bowl"],
             [("in", "green_cube", "bowl")], [("pick", "green_cube", "bowl", "in")]),
            ("can_on_plate", "put the yellow can on the plate", ["yellow can", "plate"],
             [("on", "yellow_can", "plate")], [("pick", "yellow_can", "plate", "on")]),
            ("push_plate", "push the plate to the front", ["plate"], [("front", "plate")], [("push", "plate")]),
            ("stack_red_on_green", "stack the red cube on the green cube", ["red cube", "green cube"],
             [("on", "red_cube", "green_cube")], [("pick", "red_cube", "green_cube", "on")]),
            ("red_cube_in_drawer", "put the red cube in the drawer", ["red cube", "drawer"],
             [("in", "red_cube", "drawer")], [("open",), ("pick", "red_cube", "drawer", "in")]),
            ("bowl_on_plate", "put the bowl on the plate", ["bowl", "plate"], [("on", "bowl", "plate")],
             [("pick", "bowl", "plate", "on")]),
            ("green_cube_on_cabinet", "put the green cube on top of the cabinet", ["green cube", "cabinet"],
             [("on", "green_cube", "cabinet")], [("pick", "green_cube", "cabinet", "on")]),
            ("can_in_bowl", "put the yellow can in the bowl", ["yellow can", "bowl"],
             [("in", "yellow_can", "bowl")], [("pick", "yellow_can", "bowl", "in")])]
    # (the goal scene has no room for a clear push lane beside the cabinet: pushed objects rarely matter there)
    return [Task(f"goal_{n}", ins, objs, scene, g, p, region=reg, layout_id="goal") for n, ins, objs, g, p in spec]


def _long() -> list:
    cab, plate, bowl, basket = _o("cabinet", "", "cabinet", "cabinet"), _o("plate", "white", "plate", "plate"), \
        _o("bowl", "gray", "bowl", "bowl"), _o("basket", "orange", "basket", "basket")
    red, blue, green = _o("cube", "red"), _o("cube", "blue"), _o("cube", "green")
    ycan, gcan = _o("can", "yellow"), _o("can", "green")
    L, R = (-0.035, 0.0), (0.035, 0.0)
    spec = [("red_cube_drawer_close", "put the red cube in the drawer and close it", ["red cube", "drawer"],
             [cab, red, blue, plate], [("in", "red_cube", "drawer"), ("closed",)],
             [("pick", "red_cube", "drawer", "in"), ("close",)], 0.15, {}),
            ("two_cubes_basket", "put both the red cube and the blue cube in the basket",
             ["red cube", "blue cube", "basket"], [basket, red, blue, ycan, plate],
             [("in", "red_cube", "basket"), ("in", "blue_cube", "basket")],
             [("pick", "red_cube", "basket", "in", L), ("pick", "blue_cube", "basket", "in", R)], 0.0, {}),
            ("two_cans_basket", "put both the yellow can and the green can in the basket",
             ["yellow can", "green can", "basket"], [basket, ycan, gcan, red, bowl],
             [("in", "yellow_can", "basket"), ("in", "green_can", "basket")],
             [("pick", "yellow_can", "basket", "in", L), ("pick", "green_can", "basket", "in", R)], 0.0, {}),
            ("cube_plate_can_bowl", "put the red cube on the plate and the green can in the bowl",
             ["red cube", "plate", "green can", "bowl"], [plate, bowl, red, gcan, blue],
             [("on", "red_cube", "plate"), ("in", "green_can", "bowl")],
             [("pick", "red_cube", "plate", "on"), ("pick", "green_can", "bowl", "in")], 0.0, {}),
            ("open_drawer_can_plate", "open the drawer and put the yellow can on the plate",
             ["drawer", "yellow can", "plate"], [cab, plate, ycan, red], [("open",), ("on", "yellow_can", "plate")],
             [("open",), ("pick", "yellow_can", "plate", "on")], 0.0, {}),
            ("cube_bowl_bowl_plate", "put the blue cube in the bowl and put the bowl on the plate",
             ["blue cube", "bowl", "plate"], [plate, bowl, blue, red],
             [("in", "blue_cube", "bowl"), ("on", "bowl", "plate")],
             [("pick", "blue_cube", "bowl", "in"), ("pick", "bowl", "plate", "on")], 0.0, {}),
            ("stack_and_plate", "stack the red cube on the blue cube and put the green cube on the plate",
             ["red cube", "blue cube", "green cube", "plate"], [red, blue, green, plate, bowl],
             [("on", "red_cube", "blue_cube"), ("on", "green_cube", "plate")],
             [("pick", "red_cube", "blue_cube", "on"), ("pick", "green_cube", "plate", "on")], 0.0, {}),
            ("cube_plate_close_drawer", "put the red cube on the plate and close the drawer",
             ["red cube", "plate", "drawer"], [cab, plate, red, green], [("on", "red_cube", "plate"), ("closed",)],
             [("pick", "red_cube", "plate", "on"), ("close",)], 0.15, {}),
            ("push_plate_can", "push the plate to the front and put the yellow can on it",
             ["plate", "yellow can"], [plate, ycan, bowl, red], [("front", "plate"), ("on", "yellow_can", "plate")],
             [("push", "plate"), ("pick", "yellow_can", "plate", "on")], 0.0, {"plate": PLATE_FAR}),
            ("open_drawer_cube_in", "open the drawer and put the blue cube in it", ["drawer", "blue cube"],
             [cab, blue, red, plate], [("open",), ("in", "blue_cube", "drawer")],
             [("open",), ("pick", "blue_cube", "drawer", "in")], 0.0, {})]
    return [Task(f"long_{n}", ins, objs, sc, g, p, region=reg, drawer=d,
                 accept=_push_lane_clear(sc) if p[0][0] == "push" else None)
            for n, ins, objs, sc, g, p, d, reg in spec]


SUITES = {"spatial": _spatial(), "object": _object(), "goal": _goal(), "long": _long()}
# ~1.5x the scripted expert's longest episode per suite (expert_stats on panda and arx5): room for a policy that is
# slower than the expert
STEP_LIMITS = {"spatial": 140, "object": 110, "goal": 160, "long": 210}

HALF = {"cube": CUBE_H, "can": CAN_H, "plate": PLATE_H, "bowl": BOWL_H, "basket": BASKET_H, "box": BOX_HALF[2]}
CAMERAS = ["agentview", "eye_in_hand"]
GRIPPER_BODIES = ("r_hand", "r_finger_l", "r_finger_r")
_HOME_CACHE: dict = {}


# ---------------------------------------------------------------------------------------------- environment
class Observation(dict):
    """What reset and step return: a dict whose "rgb" frames are rendered when first read, of the state the
    observation was made in, whenever that is. Rendering both views is ~40% of a control step, and a policy reads
    frames at its plan steps only (2 of every 12 with To = 2 and 12 actions per chunk), so the other steps pay for
    none. Reading, iterating or copying (`{**obs}`) renders them; the frames are then kept."""

    def __init__(self, env: "Env", qpos: torch.Tensor | None):
        super().__init__()
        self._env, self._qpos = env, qpos

    def _lazy(self) -> bool:
        return self._qpos is not None and not dict.__contains__(self, "rgb")

    def __missing__(self, key):
        if key != "rgb" or self._qpos is None:
            raise KeyError(key)
        self["rgb"] = rgb = self._env._render(self._qpos)
        return rgb

    def __contains__(self, key) -> bool:
        return dict.__contains__(self, key) or (key == "rgb" and self._lazy())

    def __iter__(self):
        return iter(self.keys())

    def __len__(self) -> int:
        return dict.__len__(self) + self._lazy()

    def keys(self):
        return list(dict.keys(self)) + (["rgb"] if self._lazy() else [])

    def get(self, key, default=None):
        return self[key] if key in self else default

    def items(self):
        return [(k, self[k]) for k in self.keys()]

    def values(self):
        return [self[k] for k in self.keys()]

    def copy(self) -> dict:
        return dict(self.items())


class Env:
    """One task on one robot. Build with make_env(); the gym-style API is reset / step / expert_action / close."""

    def __init__(self, suite: str, task: Task, robot: str, image_size: int, seed: int, render: bool,
                 cameras: list, max_steps: int, cfg: SimConfig):
        self.suite, self.task, self.robot, self.cfg = suite, task, robot, cfg
        self.arm = ARMS[robot]
        self.image_size, self.max_steps = image_size, max_steps
        self.model = mujoco.MjModel.from_xml_string(build_xml(task.scene, robot))
        self.data = mujoco.MjData(self.model)
        self._scratch = mujoco.MjData(self.model)   # IK evaluates candidate joint targets here
        self.cameras = list(cameras) if render else []
        # what the labels of a step render (record_episode): the views' cameras as the model names them, and the
        # renderer's geom groups (None: its default); libero_env's envs name both otherwise
        self.label_cameras, self.scene_option = self.cameras, None
        self.renderer = mujoco.Renderer(self.model, image_size, image_size) if render else None
        m = self.model
        self._n = len(self.arm.links)
        jid = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"r_j{i}") for i in range(self._n)]
        self._qadr = [int(m.jnt_qposadr[j]) for j in jid]
        self._dadr = [int(m.jnt_dofadr[j]) for j in jid]
        self._lo = torch.tensor([m.jnt_range[j][0] for j in jid], dtype=torch.float64)
        self._hi = torch.tensor([m.jnt_range[j][1] for j in jid], dtype=torch.float64)
        self._fadr = [int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, f"r_f{s}")]) for s in "lr"]
        self._site = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, "tool")
        self._body = {mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(m.nbody)}
        self._objs = {o.key: o for o in task.scene}
        self._gripper_ids = {self._body[b] for b in GRIPPER_BODIES}
        self._drawer_adr = (int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "drawer")])
                            if "drawer" in self._body else None)
        self._jacp = torch.zeros(3, m.nv, dtype=torch.float64)
        self._jacr = torch.zeros(3, m.nv, dtype=torch.float64)
        self._home = _HOME_CACHE.get(robot)
        if self._home is None:
            self._home = _HOME_CACHE[robot] = self._solve_home()
        self._rng = random.Random(seed)
        self._view = None   # the MjData that lazy frames are rendered from (Observation)
        self._nominal = None
        self._t, self._expert = 0, None

    # ---------------------------------------------------------------- kinematics
    def grip_frame(self, yaw: float) -> torch.Tensor:
        """The expert's tool orientation: pointing down, turned by yaw, tilted by the arm's grasp pitch."""
        c, s = math.cos(self.arm.pitch), math.sin(self.arm.pitch)
        return _rot_down(yaw) @ torch.tensor([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]], dtype=torch.float64)

    def _tool_pose(self, d=None) -> tuple:
        d = self.data if d is None else d
        return (torch.tensor(d.site_xpos[self._site].tolist(), dtype=torch.float64),
                torch.tensor(d.site_xmat[self._site].tolist(), dtype=torch.float64).view(3, 3))

    def _ik(self, q: torch.Tensor, p_t: torch.Tensor, R_t: torch.Tensor, iters: int) -> torch.Tensor:
        """Damped least-squares IK with a null-space pull towards home (redundant arms otherwise drift)."""
        m, s = self.model, self._scratch
        lam2 = self.cfg.ik_damping ** 2
        for _ in range(iters):
            s.qpos[self._qadr] = q.tolist()
            mujoco.mj_kinematics(m, s)
            mujoco.mj_comPos(m, s)
            mujoco.mj_jacSite(m, s, self._jacp.numpy(), self._jacr.numpy(), self._site)
            p, R = self._tool_pose(s)
            e = torch.cat([p_t - p, _log(R_t @ R.T)])
            J = torch.cat([self._jacp[:, self._dadr], self._jacr[:, self._dadr]])
            JJ = J @ J.T + lam2 * torch.eye(6, dtype=torch.float64)
            dq = J.T @ torch.linalg.solve(JJ, e)
            if self._n > 6:
                pinv = J.T @ torch.linalg.inv(JJ)
                dq = dq + (torch.eye(self._n, dtype=torch.float64) - pinv @ J) @ (0.1 * (self._home - q))
            q = torch.minimum(torch.maximum(q + dq, self._lo), self._hi)
        return q

    def _solve_home(self) -> torch.Tensor:
        """Joint positions that put the tool at START_POS pointing down, from the arm's documented home."""
        s, q = self._scratch, torch.tensor(self.arm.home, dtype=torch.float64)
        self._home = q.clone()
        mujoco.mj_resetData(self.model, s)
        p_t, R_t = torch.tensor(START_POS, dtype=torch.float64), self.grip_frame(0.0)
        for _ in range(300):
            q = self._ik(q, p_t, R_t, 1)
        p, R = self._tool_pose(s)
        err = float((p - p_t).norm()) + float(_log(R_t @ R.T).norm())
        if err > 1e-3:
            raise RuntimeError(f"home IK for {self.robot} did not converge (error {err:.4f})")
        return q

    # ---------------------------------------------------------------- episode
    def reset(self, seed: int = None) -> tuple:
        """New random layout (from seed, else the env's own stream) -> (obs, info)."""
        if seed is not None:  # per task, so the same seed gives a different layout in every task
            self._rng = random.Random(f"{self.task.name}/{seed}")
        rng, m, d = self._rng, self.model, self.data
        mujoco.mj_resetData(m, d)
        q = self._home + torch.tensor([rng.uniform(-0.02, 0.02) for _ in range(self._n)], dtype=torch.float64)
        q = torch.minimum(torch.maximum(q, self._lo), self._hi)
        d.qpos[self._qadr] = q.tolist()
        d.qpos[self._fadr] = [self.arm.stroke] * 2
        self._ctrl = torch.cat([q, torch.full((2,), self.arm.stroke, dtype=torch.float64)])
        d.ctrl[:] = self._ctrl.tolist()
        for key, (x, y, z, yaw) in self._layout(rng).items():
            adr = int(m.jnt_qposadr[m.body_jntadr[self._body[key]]])
            d.qpos[adr:adr + 7] = [x, y, z] + _yaw_quat(yaw)
        if self._drawer_adr is not None:
            d.qpos[self._drawer_adr] = self.task.drawer
        mujoco.mj_forward(m, d)
        mujoco.mj_step(m, d, nstep=self.cfg.settle_steps)
        self._warn0 = int(d.warning.number.sum())
        self._t = 0
        self._z0 = {o.key: float(self._pos(o.key)[2]) for o in self.task.scene}
        self._expert = self._expert_plan(random.Random(rng.random()))
        return self._obs(), {"success": False, "task": self.task.name, "instruction": self.task.instruction}

    def _layout(self, rng) -> dict:
        """Object poses (x, y, z, yaw) of one episode: the task's nominal layout jittered (SimConfig.init_jitter)."""
        j = self.cfg.init_jitter
        if j is None:
            return self._sample_layout(rng)
        if self._nominal is None:   # spaced by an extra jitter so that most jittered draws stay collision-free
            self._nominal = self._sample_layout(random.Random(f"{self.task.layout_id or self.task.name}/nominal"),
                                               spacing=j)
        return self._sample_layout(rng, self._nominal)

    def _sample_layout(self, rng, nominal: dict | None = None, spacing: float = 0.0) -> dict:
        """Random non-overlapping object poses (x, y, z, yaw) satisfying the task's placement relations: anywhere in
        each object's region, or within ±init_jitter of a nominal layout."""
        t, cfg = self.task, self.cfg
        movable = sorted((o for o in t.scene if o.kind != "cabinet"), key=lambda o: -FOOTPRINT[o.kind])
        cab = any(o.kind == "cabinet" for o in t.scene)
        fp = {o.key: FOOTPRINT[o.kind] for o in movable}

        def free(k, x, y, L, skip=()):
            if cab and CAB_KEEPOUT[0] - fp[k] < x < CAB_KEEPOUT[1] and CAB_KEEPOUT[2] - fp[k] < y < CAB_KEEPOUT[3]:
                return False
            return all(math.hypot(x - v[0], y - v[1]) > fp[k] + fp[j] + 0.03 + spacing
                       for j, v in L.items() if j not in skip)

        def yaw_of(key):
            if nominal is None:
                return rng.uniform(-math.pi / 4, math.pi / 4)
            return nominal[key][3] + rng.uniform(-cfg.init_yaw_jitter, cfg.init_yaw_jitter)

        for _ in range(1000):
            L = {}
            for o in movable:
                if o.key in t.fixed:
                    continue
                x0, x1, y0, y1 = t.region.get(o.key, WORKSPACE)
                if nominal is not None:
                    nx, ny, j = nominal[o.key][0], nominal[o.key][1], cfg.init_jitter
                    x0, x1, y0, y1 = max(x0, nx - j), min(x1, nx + j), max(y0, ny - j), min(y1, ny + j)
                for _ in range(50):
                    x, y = rng.uniform(x0, x1), rng.uniform(y0, y1)
                    if free(o.key, x, y, L):
                        L[o.key] = (x, y, HALF[o.kind], yaw_of(o.key) if o.kind == "cube" else 0.0)
                        break
                else:
                    break
            else:
                ok = True
                for k, rel in t.fixed.items():
                    kind, yaw = self._objs[k].kind, yaw_of(k)
                    if rel[0] == "between":
                        (bx, by, *_), (cx, cy, *_) = L[rel[1]], L[rel[2]]
                        x, y = (bx + cx) / 2, (by + cy) / 2
                        ok = ok and free(k, x, y, L, skip=rel[1:]) and all(
                            math.hypot(x - L[j][0], y - L[j][1]) > fp[k] + fp[j] + 0.005 for j in rel[1:])
                        L[k] = (x, y, HALF[kind], yaw)
                    else:
                        bx, by, bz, _ = L[rel[1]]
                        base = bz + HALF["box"] if rel[0] == "on" else bz - BOWL_H + 0.008
                        L[k] = (bx + rng.uniform(-0.005, 0.005), by + rng.uniform(-0.005, 0.005),
                                base + HALF[kind] + 0.001, yaw)
                if ok and (t.accept is None or t.accept(L)):
                    return L
        if nominal is not None:   # the nominal layout itself satisfies every relation
            return nominal
        raise RuntimeError(f"could not sample a layout for {t.name}")

    def step(self, action) -> tuple:
        """action (7,) in [-1, 1] (clipped; NaN refused) -> (obs, reward 1/0, terminated on success or instability,
        truncated at max_steps, info with "success")."""
        a = torch.as_tensor(action, dtype=torch.float64).flatten()
        if a.numel() != 7:
            raise ValueError(f"action must have 7 entries (dx, dy, dz, droll, dpitch, dyaw, gripper), "
                             f"got shape {tuple(torch.as_tensor(action).shape)}")
        if not bool(torch.isfinite(a).all()):
            raise ValueError(f"action has non-finite entries: {a.tolist()}")
        a = a.clamp(-1.0, 1.0)
        cfg, m, d = self.cfg, self.model, self.data
        p, R = self._tool_pose()
        q = torch.tensor(d.qpos[self._qadr].tolist(), dtype=torch.float64)
        q_t = self._ik(q, p + a[:3] * cfg.pos_scale, _exp(a[3:6] * cfg.rot_scale) @ R, cfg.ik_iters)
        g = self.arm.stroke * (1 - float(a[6])) / 2
        target = torch.cat([q_t, torch.tensor([g, g], dtype=torch.float64)])
        prev, n = self._ctrl, cfg.ramp_chunks
        for k in range(1, n + 1):
            d.ctrl[:] = (prev + (target - prev) * (k / n)).tolist()
            mujoco.mj_step(m, d, nstep=cfg.substeps // n)
        self._ctrl = target
        self._t += 1
        info = {"success": False, "task": self.task.name}
        unstable = (not bool(torch.isfinite(torch.as_tensor(d.qpos.tolist())).all())
                    or int(d.warning.number.sum()) > self._warn0)
        if unstable:
            warnings.warn(f"unstable simulation in {self.task.name} at step {self._t}; episode ends as a failure")
            info["unstable"] = True
            terminated = True
        else:
            info["success"] = terminated = self.success()
        truncated = not terminated and self._t >= self.max_steps
        return self._obs(), float(terminated and info["success"]), terminated, truncated, info

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None

    # ---------------------------------------------------------------- observations
    def _obs(self) -> "Observation":
        obs = Observation(self, torch.tensor(self.data.qpos.tolist(), dtype=torch.float64) if self.cameras else None)
        obs.update(proprio=self.proprio(), instruction=self.task.instruction)
        if not self.cameras:
            obs["rgb"] = torch.empty((0, self.image_size, self.image_size, 3), dtype=torch.uint8)
        return obs

    def _render(self, qpos: torch.Tensor) -> torch.Tensor:
        """(V, H, W, 3) uint8 frames of the state with joint positions qpos (rendering reads positions only)."""
        if self.renderer is None:
            raise ValueError("the frames of an observation cannot be rendered after its env was closed")
        if self._view is None:
            self._view = mujoco.MjData(self.model)
        m, v = self.model, self._view
        v.qpos[:] = qpos.tolist()
        mujoco.mj_kinematics(m, v)
        mujoco.mj_comPos(m, v)
        mujoco.mj_camlight(m, v)
        rgb = torch.empty((len(self.cameras), self.image_size, self.image_size, 3), dtype=torch.uint8)
        for i, cam in enumerate(self.cameras):
            self.renderer.update_scene(v, camera=cam)
            self.renderer.render(out=rgb[i].numpy())
        return rgb

    def proprio(self) -> torch.Tensor:
        """(PROPRIO_DIM,) = tool xyz (3), rotation columns 0-1 (6), gripper opening m (1), joints padded to 7."""
        p, R = self._tool_pose()
        d = self.data
        joints = torch.zeros(7, dtype=torch.float64)
        joints[:self._n] = torch.tensor(d.qpos[self._qadr].tolist(), dtype=torch.float64)
        grip = torch.tensor([float(d.qpos[self._fadr[0]] + d.qpos[self._fadr[1]])], dtype=torch.float64)
        return torch.cat([p, R[:, 0], R[:, 1], grip, joints]).float()

    def state(self) -> torch.Tensor:
        """(STATE_DIM,) privileged state: each movable object's position and rotation columns 0-1 (Task.scene
        order, zero-padded to STATE_OBJECTS), then the drawer opening in metres (0 without a cabinet)."""
        out = torch.zeros(STATE_DIM, dtype=torch.float64)
        keys = [o.key for o in self.task.scene if o.kind != "cabinet"]
        for i, key in enumerate(keys):
            b = self._body[key]
            R = torch.tensor(self.data.xmat[b].tolist(), dtype=torch.float64).view(3, 3)
            out[9 * i:9 * i + 9] = torch.cat([self._pos(key), R[:, 0], R[:, 1]])
        if self._drawer_adr is not None:
            out[-1] = self._drawer_q()
        return out.float()

    def expert_tracks(self, labels: dict, query_xy: torch.Tensor, horizon: int = 16, seed: int = 0) -> torch.Tensor:
        """The oracle rung's point tracks: query pixels (V, N, 2) of the current frame in each camera (labels: its
        frame_labels), carried over the next horizon - 1 steps of the scripted expert restarted from here
        (replan_expert(seed)) -> (V, horizon, N, 2) float32 pixel coords. What a perfect ICMP would predict: the
        tracks of the demonstrations are the expert's future too. The env is left as it was: physics, controller,
        step count and its own expert."""
        if not self.cameras:
            raise ValueError("expert_tracks needs an env made with render=True")
        m = self.model
        if getattr(self, "_backup", None) is None:
            self._backup = mujoco.MjData(m)
        mujoco.mj_copyData(self._backup, m, self.data)
        saved = self._ctrl, self._t, self._expert
        poses = [pose_labels(m, self.data, self.cameras)]
        try:
            self.replan_expert(seed)
            with warnings.catch_warnings():   # a look ahead that goes unstable is only a look ahead
                warnings.simplefilter("ignore")
                for _ in range(horizon - 1):
                    self.step(next(self._expert))
                    poses.append(pose_labels(m, self.data, self.cameras))
        finally:
            mujoco.mj_copyData(self.data, m, self._backup)
            self._ctrl, self._t, self._expert = saved
        pose = {k: torch.stack([p[k] for p in poses]) for k in poses[0]}
        geom_body = torch.tensor(m.geom_bodyid, dtype=torch.long)
        fovy = m.cam_fovy[_camera_ids(m, self.cameras)].tolist()
        return torch.stack([carried_points(torch.as_tensor(query_xy[v], dtype=torch.float32), labels["depth"][v],
                                           labels["seg"][v], geom_body, fovy[v], pose["cam_xpos"][:, v],
                                           pose["cam_xmat"][:, v], pose["body_xpos"], pose["body_xmat"])[0].float()
                            for v in range(len(self.cameras))])

    def label_groups(self) -> list:
        """[(phrase, geom ids)] for every scene object (the cabinet splits into cabinet and drawer) + gripper."""
        gb = self.model.geom_bodyid.tolist()
        ids = lambda names: [g for g, b in enumerate(gb) if b in {self._body[n] for n in names}]  # noqa: E731
        groups = []
        for o in self.task.scene:
            if o.kind == "cabinet":
                groups += [("cabinet", ids(["cabinet"])), ("drawer", ids(["drawer"]))]
            else:
                groups.append((o.phrase, ids([o.key])))
        return groups + [("gripper", ids(GRIPPER_BODIES))]

    def object_positions(self) -> dict:
        """Scene object key (as Task.plan and Task.goals name them) -> its body's world position (3,) float64."""
        return {o.key: self._pos(o.key) for o in self.task.scene}

    # ---------------------------------------------------------------- success predicates
    def _pos(self, key: str) -> torch.Tensor:
        return torch.tensor(self.data.xpos[self._body[key]].tolist(), dtype=torch.float64)

    def _contacts(self) -> set:
        """Body pairs in contact, both orders."""
        gb = self.model.geom_bodyid.tolist()
        out = {(gb[g1], gb[g2]) for g1, g2 in self.data.contact.geom[:self.data.ncon].tolist()}
        return out | {(b, a) for a, b in out}

    def _drawer_q(self) -> float:
        return float(self.data.qpos[self._drawer_adr])

    def success(self) -> bool:
        """All the task's goal predicates hold (LIBERO-like tolerances; placed objects must be released)."""
        C = self._contacts()
        return all(self._holds(g, C) for g in self.task.goals)

    def _held(self, key: str, C: set) -> bool:
        return any((self._body[key], g) in C for g in self._gripper_ids)

    def _holds(self, goal: tuple, C: set) -> bool:
        kind = goal[0]
        if kind == "open":
            return self._drawer_q() > DRAWER_OPEN
        if kind == "closed":
            return self._drawer_q() < DRAWER_CLOSED
        a = self._pos(goal[1])
        if kind == "front":
            return float(a[0]) < FRONT_X and float(a[2]) < 0.03
        if self._held(goal[1], C):
            return False
        b = goal[2]
        if kind == "on":
            if b == "cabinet":
                (cx, cy), (hx, hy, hz) = CAB_POS, CAB_HALF
                return (self._body[goal[1]], self._body["cabinet"]) in C and float(a[2]) > 2 * hz and \
                    abs(float(a[0]) - cx) < hx - 0.01 and abs(float(a[1]) - cy) < hy - 0.01
            c = self._pos(b)
            return float(a[2]) > float(c[2]) and (self._body[goal[1]], self._body[b]) in C and \
                math.hypot(float(a[0] - c[0]), float(a[1] - c[1])) < 0.03
        if kind == "in":
            if b == "drawer":
                c = self._pos("drawer")   # the drawer body frame sits at the carcass origin, shifted by its opening
                dx, dy = CAB_HALF[0] - 0.018, DRAWER_DY
                return abs(float(a[0] - c[0])) < dx and abs(float(a[1] - c[1])) < dy and float(a[2]) < 0.1
            c = self._pos(b)
            if b == "bowl":
                return math.hypot(float(a[0] - c[0]), float(a[1] - c[1])) < BOWL_R - 0.01 and \
                    float(a[2]) < float(c[2]) + BOWL_H + 0.03
            return abs(float(a[0] - c[0])) < BASKET_IN and abs(float(a[1] - c[1])) < BASKET_IN and \
                float(a[2]) < float(c[2]) + BASKET_H + 0.02
        raise ValueError(f"unknown goal predicate {kind!r}; valid: on, in, open, closed, front")

    # ---------------------------------------------------------------- scripted expert
    def expert_action(self) -> torch.Tensor:
        """The scripted expert's next action (7,) float32 in the current state (call after reset)."""
        if self._expert is None:
            raise ValueError("expert_action() needs reset() first")
        return next(self._expert).float()

    def replan_expert(self, seed: int = 0) -> None:
        """Restarts the scripted expert from the current state, as if it had been in control all along: an op whose
        goal already holds is skipped, a pick goes on from the phase its state is in (over its object: the slow
        descent; holding it: the close; lifted: the transport, or the last descent over the place point), any other
        op starts afresh. The oracle rung's tracks follow it (expert_tracks); it can also label a planner's states."""
        if self._expert is None:
            raise ValueError("replan_expert() needs reset() first")
        self._expert = self._expert_plan(random.Random(seed), resume=True)

    def _expert_plan(self, rng, resume: bool = False):
        for op in self.task.plan:
            if not resume:
                yield from getattr(self, f"_x_{op[0]}")(rng, *op[1:])
                continue
            C = self._contacts()
            goal = {"pick": lambda: (op[3], op[1], op[2]), "open": lambda: ("open",), "close": lambda: ("closed",),
                    "push": lambda: ("front", op[1])}[op[0]]()
            if self._holds(goal, C):
                continue
            if op[0] == "pick":
                yield from self._x_pick(rng, *op[1:], resume=True)
            else:
                yield from getattr(self, f"_x_{op[0]}")(rng, *op[1:])
        while True:
            yield self._hold_action(-1.0)

    def _hold_action(self, grip: float) -> torch.Tensor:
        a = torch.zeros(7, dtype=torch.float64)
        a[6] = grip
        return a

    def _go(self, rng, target, yaw: float, grip: float, tol=0.01, speed=1.0, max_steps=40):
        """Move the tool to target (pointing down, rotated by yaw) with proportional, speed-capped actions."""
        target, R_t, cfg = torch.as_tensor(target, dtype=torch.float64), self.grip_frame(yaw), self.cfg
        for _ in range(max_steps):
            p, R = self._tool_pose()
            err, rot = target - p, _log(R_t @ R.T)
            dist = float(err.norm())
            if dist < tol and float(rot.norm()) < 0.06:
                return
            a = torch.zeros(7, dtype=torch.float64)
            noise = torch.tensor([rng.gauss(0, cfg.expert_noise) for _ in range(3)], dtype=torch.float64)
            a[:3] = (err / cfg.pos_scale).clamp(-speed, speed) + noise * min(1.0, dist / 0.05)
            a[3:6] = (rot / cfg.rot_scale).clamp(-1, 1)
            a[6] = grip
            yield a.clamp(-1, 1)

    def _wait(self, grip: float, n: int):
        for _ in range(n):
            yield self._hold_action(grip)

    def _grasp_yaw_point(self, key: str) -> tuple:
        o, c = self._objs[key], self._pos(key)
        w, x, y, z = self.data.xquat[self._body[key]].tolist()
        yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
        if o.kind == "bowl":  # grip the wall segment facing +y, fingers closing radially. Not "+y or -y": opposite
            # segments tie, and a tie broken by the yaw's last bits (a cube dropped in) is a side a planner cannot see
            best = min((k * math.pi / 4 + yaw for k in range(8)),
                       key=lambda phi: abs(math.remainder(phi - math.pi / 2, 2 * math.pi)))
            g = c + torch.tensor([BOWL_R * math.cos(best), BOWL_R * math.sin(best), BOWL_H - 0.01],
                                 dtype=torch.float64)
            return math.remainder(best - math.pi / 2, math.pi), g, self._open_to(0.016)
        # open only a little wider than the object: fully open fingers would sweep its neighbours
        if o.kind == "cube":
            return math.remainder(yaw, math.pi / 2), c, self._open_to(CUBE_H * math.sqrt(2) + 0.006)
        return 0.0, c, self._open_to(CAN_R + 0.012)

    def _open_to(self, half_width: float) -> float:
        """The gripper action that opens each finger half_width from the centre."""
        return max(-1.0, min(1.0, 1 - 2 * half_width / self.arm.stroke))

    def _dest(self, dst: str, mode: str) -> tuple:
        """(xy of the placement point, height of the supporting surface)."""
        if dst == "cabinet":
            return torch.tensor(CAB_POS, dtype=torch.float64), 2 * CAB_HALF[2]
        if dst == "drawer":
            (cx, cy), d = CAB_POS, self._drawer_q()
            return torch.tensor([cx, cy - CAB_HALF[1] - d / 2 + 0.006], dtype=torch.float64), 0.018
        c, kind = self._pos(dst), self._objs[dst].kind
        if mode == "in":
            surf = float(c[2]) - (BOWL_H - 0.008 if kind == "bowl" else BASKET_H - 0.01)
        else:
            surf = float(c[2]) + HALF[kind]
        return c[:2], surf

    def _x_pick(self, rng, src: str, dst: str, mode: str, offset=(0.0, 0.0), resume: bool = False):
        """resume (replan_expert): start in the phase the state is in. Held and lifted: the transport (or the last
        descent, when already over the place point); held: the close; over the grasp point: the slow descent."""
        yaw, g, open_ = self._grasp_yaw_point(src)
        j = torch.tensor([rng.uniform(-0.002, 0.002), rng.uniform(-0.002, 0.002), 0.0], dtype=torch.float64)
        up = torch.tensor([0.0, 0.0, 0.07], dtype=torch.float64)
        p, R = self._tool_pose()
        held = resume and self._held(src, self._contacts())
        lifted = held and float(self._pos(src)[2]) > self._z0[src] + 0.01
        if held:   # the grasp's yaw is the tool's own: the object turns with the fingers that hold it
            yaw = math.atan2(float(R[1, 0]), float(R[0, 0]))
        else:
            over = resume and float((p[:2] - g[:2] - j[:2]).norm()) < 0.015 and float(p[2]) < float(g[2] + up[2]) + 0.01
            if not over:   # travel level, then descend: a diagonal path sweeps what was just placed
                yield from self._go(rng, [g[0] + j[0], g[1] + j[1], max(float(p[2]), float(g[2] + up[2]))], yaw,
                                    open_, tol=0.02)
                yield from self._go(rng, g + j + up, yaw, open_, tol=0.015)
            # a slow last approach and a long close: a planner's timing errors then cost millimetres, not the grasp
            # (a planner trained on such demonstrations grasps far more often than on ones with speed 0.4, 5 waits)
            yield from self._go(rng, g + j, yaw, open_, tol=0.006, speed=0.2, max_steps=40)
        if not lifted:
            yield from self._wait(1.0, 8)
        carry = 0.27 if dst == "cabinet" else 0.18
        margin = 0.03 if (mode == "in" and dst == "bowl") else 0.02 if mode == "in" else 0.012

        def place_point():   # where the tool must be for the held object to sit at the destination
            off = self._tool_pose()[0] - self._pos(src)
            xy, surf = self._dest(dst, mode)
            return torch.tensor([xy[0] + offset[0] + off[0], xy[1] + offset[1] + off[1],
                                 surf + HALF[self._objs[src].kind] + margin + off[2]], dtype=torch.float64)
        p, _ = self._tool_pose()
        place = place_point()
        if not (lifted and float((p[:2] - place[:2]).norm()) < 0.015 and float(p[2]) < carry):
            yield from self._go(rng, [p[0], p[1], carry], yaw, 1.0, tol=0.03, speed=0.6)
            place = place_point()
            yield from self._go(rng, [place[0], place[1], carry], yaw, 1.0, tol=0.015, speed=0.6)
        yield from self._go(rng, place, yaw, 1.0, tol=0.008, speed=0.35, max_steps=25)
        yield from self._wait(open_, 4)
        yield from self._go(rng, place + up, yaw, open_, tol=0.012, max_steps=12)

    def _handle_y(self) -> float:
        """World y of the drawer handle bar's axis."""
        return CAB_POS[1] - DRAWER_DY - self._drawer_q() - HANDLE_OFF

    def _x_open(self, rng):
        yaw, z = math.pi / 2, HANDLE_Z
        hy = self._handle_y() + (HANDLE_OFF + 0.006) / 2   # between the bar and the drawer face
        x = CAB_POS[0]
        yield from self._go(rng, [x, hy, z + 0.09], yaw, 1.0, tol=0.015)
        yield from self._go(rng, [x, hy, z], yaw, 1.0, tol=0.008, speed=0.5, max_steps=25)
        # the fingers travel through half the gap before they meet the bar
        yield from self._go(rng, [x, hy - (0.15 - self._drawer_q()) - 0.025, z], yaw, 1.0, tol=0.01, speed=0.5,
                            max_steps=30)
        p, _ = self._tool_pose()
        yield from self._go(rng, [p[0], p[1], z + 0.09], yaw, 1.0, tol=0.015, max_steps=15)
        # leave sideways so the next move cannot sweep through the opened drawer
        yield from self._go(rng, [0.45, -0.05, z + 0.09], 0.0, -1.0, tol=0.03, max_steps=15)

    def _x_close(self, rng):
        yaw, z, fx = math.pi / 2, HANDLE_Z, self.arm.finger[0]
        x, y = CAB_POS[0], self._handle_y() - 0.006 - fx - 0.012
        yield from self._go(rng, [x, y, z + 0.09], yaw, 1.0, tol=0.015)
        yield from self._go(rng, [x, y, z], yaw, 1.0, tol=0.008, speed=0.5, max_steps=25)
        closed_y = CAB_POS[1] - DRAWER_DY - HANDLE_OFF - 0.006 - fx + 0.004
        yield from self._go(rng, [x, closed_y, z], yaw, 1.0, tol=0.006, speed=0.5, max_steps=30)
        p, _ = self._tool_pose()
        yield from self._go(rng, [p[0], p[1] - 0.02, z + 0.09], yaw, 1.0, tol=0.03, max_steps=10)

    def _x_push(self, rng, key: str):
        c, fx = self._pos(key), self.arm.finger[0]
        x = float(c[0]) + PLATE_R + fx + 0.015
        yield from self._go(rng, [x, c[1], 0.09], 0.0, 1.0, tol=0.015)
        yield from self._go(rng, [x, c[1], 0.018], 0.0, 1.0, tol=0.008, speed=0.5, max_steps=25)
        x_end = FRONT_X - 0.04 + PLATE_R + fx
        yield from self._go(rng, [x_end, c[1], 0.018], 0.0, 1.0, tol=0.01, speed=0.5, max_steps=40)
        yield from self._go(rng, [x_end + 0.02, c[1], 0.09], 0.0, 1.0, tol=0.03, max_steps=10)


# ---------------------------------------------------------------------------------------------- module API
def make_env(suite: str, task, robot: str = "panda", image_size: int = 128, seed: int = 0, render: bool = True,
             cameras: list = None, max_steps: int = None, cfg: SimConfig = CFG) -> Env:
    """An environment for SUITES[suite][task] (index or name) on robot; render=False skips the cameras."""
    if suite not in SUITES:
        raise _bad("suite", suite, list(SUITES))
    names = [t.name for t in SUITES[suite]]
    if isinstance(task, int) and not isinstance(task, bool) and 0 <= task < len(names):
        t = SUITES[suite][task]
    elif task in names:
        t = SUITES[suite][names.index(task)]
    else:
        raise _bad(f"{suite} task", task, [f"0-{len(names) - 1}"] + names)
    if robot not in ROBOTS:
        raise _bad("robot", robot, ROBOTS)
    cameras = list(cfg.cameras if cameras is None else cameras)
    for c in cameras:
        if c not in CAMERAS:
            raise _bad("camera", c, CAMERAS)
    if not isinstance(image_size, int) or not 16 <= image_size <= 1024:
        raise ValueError(f"image_size must be an int in 16..1024, got {image_size!r}")
    return Env(suite, t, robot, image_size, seed, render and bool(cameras), cameras,
               max_steps or STEP_LIMITS[suite], cfg)


def record_episode(env: Env, seed: int, labels: bool = False, extra=None) -> dict:
    """Roll out the scripted expert from reset(seed) until it ends (success, instability or the step limit) and
    return the episode of T steps as a dict; step t pairs the observation at t with the expert's action from it:
        suite, task, instruction, robot: str;  seed: int;  success: bool (info["success"] of the last step)
        cameras: list[str], the V views (empty without rendering);  image_size: int (H = W)
        objects: list[str], the task-relevant phrases named in the instruction (Task.objects)
        rgb: list of T lists of V 1-D uint8 tensors, each a lossless PNG of an (H, W, 3) frame (encode_png;
             decode_rgb(ep) -> (T, V, H, W, 3) uint8)
        proprio (T, PROPRIO_DIM) float32;  state (T, STATE_DIM) float32 (env.state());  actions (T, 7) float32
        labels (only with labels=True): stack_labels' dict of privileged labels (the section at the end)
        extra (only with extra, a function of the env returning a dict of tensors): those per step, stacked (T, ...)
              (a backend's own record of a step, e.g. libero_env's robomimic_record for LIBERO's files)"""
    obs, _ = env.reset(seed=seed)
    rgb, proprio, state, actions, lab, more = [], [], [], [], [], []
    groups = env.label_groups() if labels else None
    while True:
        a = env.expert_action()
        rgb.append([encode_png(f) for f in obs["rgb"]])
        proprio.append(obs["proprio"])
        state.append(env.state())
        actions.append(a)
        if extra is not None:
            more.append(extra(env))
        if labels:
            lab.append((frame_labels(env.model, env.data, env.renderer, env.label_cameras, groups,
                                     scene_option=env.scene_option),
                        pose_labels(env.model, env.data, env.label_cameras)))
        obs, _, terminated, truncated, info = env.step(a)
        if terminated or truncated:
            break
    ep = {"suite": env.suite, "task": env.task.name, "instruction": env.task.instruction, "robot": env.robot,
          "seed": seed, "success": bool(info["success"]), "cameras": list(env.cameras), "image_size": env.image_size,
          "rgb": rgb, "proprio": torch.stack(proprio), "state": torch.stack(state), "actions": torch.stack(actions),
          "objects": list(env.task.objects)}
    if extra is not None:
        ep["extra"] = {k: torch.stack([m[k] for m in more]) for k in more[0]}
    if labels:
        ep["labels"] = stack_labels([{**f, **p} for f, p in lab], env.model, env.label_cameras, groups)
    return ep


def decode_rgb(ep: dict) -> torch.Tensor:
    """(T, V, H, W, 3) uint8 frames of an episode."""
    return torch.stack([torch.stack([decode_png(b) for b in views]) for views in ep["rgb"]])


def expert_stats(suite: str, robot: str = "panda", seeds=range(50), max_steps: int = 1000) -> dict:
    """task name -> {"success": rate, "mean_steps", "max_steps"} of the scripted expert (no rendering)."""
    out = {}
    for i in range(len(SUITES[suite])):
        env = make_env(suite, i, robot, render=False, max_steps=max_steps)
        wins, lens = 0, []
        for s in seeds:
            env.reset(seed=s)
            while True:
                _, _, term, trunc, info = env.step(env.expert_action())
                if term or trunc:
                    break
            wins += bool(info["success"])
            lens.append(env._t)
        out[env.task.name] = {"success": wins / len(lens), "mean_steps": sum(lens) / len(lens), "max_steps": max(lens)}
    return out


def expert_success(suite: str, robot: str = "panda", seeds=range(50)) -> dict:
    """task name -> success rate of the scripted expert under the suite's step limit."""
    return {k: v["success"] for k, v in expert_stats(suite, robot, seeds, STEP_LIMITS[suite]).items()}


def bench(steps: int = 300, image_size: int = 128, robot: str = "panda") -> dict:
    """Control steps/s with both cameras rendered (one thread) and the raw mj_step rate of the same model."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    env = make_env("goal", 1, robot, image_size)
    env.reset(seed=0)
    t0 = time.perf_counter()
    for _ in range(steps):
        obs, _, term, trunc, _ = env.step(env.expert_action())
        obs["rgb"]   # both views every step, as a recording does
        if term or trunc:
            env.reset()
    sim_rate = steps / (time.perf_counter() - t0)
    t0 = time.perf_counter()
    mujoco.mj_step(env.model, env.data, nstep=5000)
    mj_rate = 5000 / (time.perf_counter() - t0)
    env.close()
    torch.set_num_threads(threads)
    return {"sim_steps_per_s": round(sim_rate, 1), "mj_steps_per_s": round(mj_rate, 1), "image_size": image_size,
            "robot": robot}


# ---------------------------------------------------------------------------------------------- gymnasium
_GYM_ENV_CLASS = None   # built at the first gym_env call: gymnasium is optional and imported only there


def gym_env(suite: str, task, robot: str = "panda", image_size: int = 128, render_mode: str | None = "rgb_array",
            max_steps: int = None, seed: int = 0, cameras: list = None, cfg: SimConfig = CFG):
    """make_env(suite, task, ...) as a gymnasium.Env (gymnasium is optional: `pip install gymnasium`).

    task: index or name, as make_env; seed seeds the layouts of resets without a seed, as make_env's.
    observation_space: Dict(rgb=Box(0, 255, (V, H, W, 3), uint8), proprio=Box((PROPRIO_DIM,), float32)), numpy
    arrays as gymnasium's spaces hold them (the proprio bounds, the same for every robot: the workspace, unit
    rotation entries, the widest gripper and every arm's joint ranges, with slack for soft limits). The
    instruction is constant per env, so it is no observation: reset's info carries it (with "task"), and so does
    the env's `instruction`.
    action_space: Box(-1, 1, (7,), float32), as Env.step (out-of-range entries clipped, NaN refused).
    reset(seed=None, options=None) -> (obs, info);  step(action) -> (obs, reward, terminated, truncated, info);
    info["is_success"] (bool): env.success() after reset, the step's success after each step.
    render() -> (H, W, 3) uint8 frame of the first camera (agentview by default) with render_mode="rgb_array";
    None with render_mode=None. expert_action() -> (7,) float32 array, the scripted expert's next action;
    `sim` is the wrapped Env. The env carries an EnvSpec, so gymnasium.make(env.spec) builds another like it."""
    global _GYM_ENV_CLASS
    try:
        import gymnasium
        from gymnasium.envs.registration import EnvSpec
    except ImportError as e:
        raise ImportError("sim.gym_env needs gymnasium (optional): pip install gymnasium") from e
    if render_mode not in (None, "rgb_array"):
        raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
    if cameras is not None and not list(cameras):
        raise ValueError("gym_env needs at least one camera (its observation holds images)")
    if _GYM_ENV_CLASS is None:
        _GYM_ENV_CLASS = _make_gym_env_class(gymnasium)
    sim = make_env(suite, task, robot, image_size, seed=seed, render=True, cameras=cameras, max_steps=max_steps,
                   cfg=cfg)
    env = _GYM_ENV_CLASS(sim, render_mode)
    env.spec = EnvSpec(id=f"ssi/{sim.task.name}-{robot}-v0", entry_point=gym_env,
                       kwargs=dict(suite=suite, task=sim.task.name, robot=robot, image_size=image_size,
                                   render_mode=render_mode, max_steps=max_steps, seed=seed, cameras=cameras, cfg=cfg))
    return env


def _make_gym_env_class(gymnasium):
    """The gymnasium.Env class behind gym_env, made once gymnasium is imported (spaces hold numpy arrays: tensors
    are converted at this boundary, with Tensor.numpy)."""
    spaces = gymnasium.spaces

    class SimGymEnv(gymnasium.Env):
        metadata = {"render_modes": ["rgb_array"], "render_fps": 20}   # 20 Hz control

        def __init__(self, sim: Env, render_mode: str | None):
            self.sim, self.render_mode = sim, render_mode
            self.instruction = sim.task.instruction
            S, V = sim.image_size, len(sim.cameras)
            # the same bounds for every robot, as the proprio layout is, so that one space serves all embodiments
            lo, hi = torch.zeros(PROPRIO_DIM), torch.zeros(PROPRIO_DIM)
            lo[:3], hi[:3] = -2.0, 2.0                       # tool position (m): beyond every arm's reach
            lo[3:9], hi[3:9] = -1.0, 1.0                     # rotation-matrix entries
            lo[9], hi[9] = -0.01, 2 * max(a.stroke for a in ARMS.values()) + 0.01   # gripper opening (m)
            for i in range(7):                               # joint i over all arms (0 where an arm has fewer)
                rng = [a.links[i][4] if i < len(a.links) else (0.0, 0.0) for a in ARMS.values()]
                lo[10 + i], hi[10 + i] = min(r[0] for r in rng) - 0.1, max(r[1] for r in rng) + 0.1
            self.observation_space = spaces.Dict({
                "rgb": spaces.Box(0, 255, (V, S, S, 3), "uint8"),
                "proprio": spaces.Box(lo.numpy(), hi.numpy(), (PROPRIO_DIM,), "float32")})
            self.action_space = spaces.Box(-1.0, 1.0, (7,), "float32")
            self._frame = None   # the first camera's frame of the last observation (render)

        def _convert(self, obs: Observation) -> dict:
            rgb = obs["rgb"]
            if self.render_mode == "rgb_array":
                self._frame = rgb[0].clone()
            return {"rgb": rgb.numpy(), "proprio": obs["proprio"].numpy()}

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            """New layout (from seed, else the env's own stream) -> (obs, info); options are unused."""
            super().reset(seed=seed)
            obs, info = self.sim.reset(seed=seed)
            info["is_success"] = bool(self.sim.success())
            return self._convert(obs), info

        def step(self, action):
            if self.sim._expert is None:
                raise gymnasium.error.ResetNeeded("call reset() before step()")
            obs, reward, terminated, truncated, info = self.sim.step(action)
            info["is_success"] = bool(info["success"])
            return self._convert(obs), reward, terminated, truncated, info

        def render(self):
            if self.render_mode is None:
                return None
            if self._frame is None:
                raise gymnasium.error.ResetNeeded("call reset() before render()")
            return self._frame.clone().numpy()

        def expert_action(self):
            """The scripted expert's next action, (7,) float32 (call after reset)."""
            return self.sim.expert_action().numpy()

        def close(self):
            self.sim.close()

    return SimGymEnv


# ---- privileged labels ----
# Privileged labels: metric depth, per-geom segmentation, per-object boxes and what exact 2D point
# tracks need (geom -> body, body and camera poses per frame). Only for training perception and for tests, never
# for the policy. Per step `record_episode` calls `frame_labels` + `pose_labels`, then `stack_labels` once:
#   labels = stack_labels([frame_labels(m, d, r, cams, groups) | pose_labels(m, d, cams) for each step], m, cams, groups)
#   depth = decode_depth(ep); tracks, vis = episode_tracks(ep, t0=0, view=0, query_xy=torch.tensor([[64.5, 80.5]]))
# Storage: depth as 16-bit PNG of millimetres (1 mm steps, far values clipped to 65.535 m), segmentation as 16-bit
# PNG of geom id + 1 (0 = background), RGB frames as 8-bit PNG; all lossless through cv2 (encode_png / decode_png).
# A box is valid when its group shows at least BOX_MIN_PIXELS pixels; a tracked point is visible when it projects
# inside the image and lies at most TRACK_DEPTH_TOL behind the rendered depth around its pixel.
# Camera model (MuJoCo): the camera looks along -z of cam_xmat, +y is up, +x right, fovy is the vertical field of
# view in degrees, square pixels, principal point at the image centre. Pixel (i, j) covers [j, j+1) x [i, i+1),
# row 0 = top of the image as mujoco.Renderer returns it.

BOX_MIN_PIXELS = 4  # fewer visible pixels than a 2x2 patch is no trustworthy detection target at 128^2
TRACK_DEPTH_TOL = (0.005, 0.01)  # metres + fraction of depth: above mm quantisation, below any occluder's thickness
PNG_LEVEL = 4  # zlib level: ~24% smaller RGB frames than level 1 at about the same encode time


def encode_png(img: torch.Tensor) -> torch.Tensor:
    """uint8 (H, W, 3) RGB or uint16 (H, W) tensor -> 1-D uint8 tensor of lossless PNG bytes (a viewable RGB file)."""
    if img.dtype == torch.uint8 and img.dim() == 3 and img.shape[2] == 3:
        arr = cv2.cvtColor(img.contiguous().numpy(), cv2.COLOR_RGB2BGR)  # cv2 writes BGR
    elif img.dtype == torch.uint16 and img.dim() == 2:
        arr = img.contiguous().numpy()
    else:
        raise ValueError(f"encode_png: expected uint8 (H,W,3) or uint16 (H,W), got {img.dtype} {tuple(img.shape)}")
    ok, buf = cv2.imencode(".png", arr, [cv2.IMWRITE_PNG_COMPRESSION, PNG_LEVEL])
    if not ok:
        raise ValueError(f"encode_png: cv2 could not encode an image of shape {tuple(img.shape)}")
    return torch.from_numpy(buf.reshape(-1))


def decode_png(buf: torch.Tensor) -> torch.Tensor:
    """Inverse of encode_png: uint8 (H, W, 3) RGB or uint16 (H, W), bit-exact."""
    arr = cv2.imdecode(buf.contiguous().numpy(), cv2.IMREAD_UNCHANGED)
    if arr is None:
        raise ValueError(f"decode_png: {buf.numel()} bytes are not a PNG image")
    if arr.ndim == 3:
        arr = cv2.cvtColor(arr, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(arr)


def _camera_ids(model: mujoco.MjModel, cameras: list[str]) -> list[int]:
    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, c) for c in cameras]
    for c, i in zip(cameras, ids):
        if i < 0:
            valid = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_CAMERA, k) for k in range(model.ncam)]
            raise ValueError(f"unknown camera {c!r}; valid: {', '.join(valid)}")
    return ids


def _group_members(model: mujoco.MjModel, groups: list[tuple[str, list[int]]]) -> torch.Tensor:
    """(K, ngeom + 1) bool: column g + 1 is geom g, column 0 the background (never a member)."""
    for name, geoms in groups:
        bad = [g for g in geoms if not 0 <= g < model.ngeom]
        if bad:
            raise ValueError(f"group {name!r}: geom ids must lie in [0, {model.ngeom}), got {bad}")
    member = torch.zeros(len(groups), model.ngeom + 1, dtype=torch.bool)
    member[[k for k, (_, gs) in enumerate(groups) for _ in gs], [g + 1 for _, gs in groups for g in gs]] = True
    return member


def seg_boxes(seg: torch.Tensor, member: torch.Tensor, min_pixels: int = BOX_MIN_PIXELS):
    """seg (V, H, W) int64 geom id (-1 background), member (K, ngeom + 1) bool
    -> boxes (V, K, 4) float32 (x0, y0, x1, y1) pixel edges (zeros where invalid), valid (V, K) bool (at least
    min_pixels visible pixels). Per-geom pixel counts per row and per column (two bincounts), summed over each
    group's geoms by a matmul: the cost hardly grows with the number of groups, and a geom may be in several."""
    V, H, W = seg.shape
    G = member.shape[1]
    ids = (seg + 1) + G * torch.arange(V).view(V, 1, 1)  # (view, geom) bin of each pixel
    per_row = torch.bincount((ids * H + torch.arange(H).view(1, H, 1)).flatten(), minlength=V * G * H)
    per_col = torch.bincount((ids * W + torch.arange(W).view(1, 1, W)).flatten(), minlength=V * G * W)
    m = member.float()
    rows = (m @ per_row.view(V, G, H).float()) > 0  # (V, K, H) group has a pixel in this row
    cols = (m @ per_col.view(V, G, W).float()) > 0
    valid = (m @ per_row.view(V, G, H).sum(-1, keepdim=True).float()).squeeze(-1) >= min_pixels
    first = lambda a: a.byte().argmax(-1)  # noqa: E731  index of the first True
    # the last pixel j of a box covers [j, j + 1), so x1 = j + 1 = W - (index of the first True from the right)
    boxes = torch.stack([first(cols), first(rows), W - first(cols.flip(-1)), H - first(rows.flip(-1))], -1)
    return boxes.float() * valid.unsqueeze(-1), valid


def _render_depth_seg(renderer: mujoco.Renderer, data: mujoco.MjData, camera: str,
                      scene_option: mujoco.MjvOption | None = None):
    """One render pass in MuJoCo's segmentation mode, reading the colour (= segment ids) and depth buffers together:
    half the cost of the two passes that Renderer's depth and segmentation modes make (llvmpipe renders on the CPU).
    Uses Renderer's private context fields, the same in the project's mujoco 4.0.1 and LIBERO's 3.x (both set up
    the reversed-Z depth read below). -> depth (H, W) float32 m, seg (H, W) int64."""
    renderer.update_scene(data, camera=camera, scene_option=scene_option)
    scene, H, W = renderer.scene, renderer.height, renderer.width
    flags = scene.flags.copy()
    rgb = torch.empty(H, W, 3, dtype=torch.uint8)
    raw = torch.empty(H, W, dtype=torch.float32)
    try:
        scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = True
        scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = True
        if renderer._gl_context:
            renderer._gl_context.make_current()
        mujoco.mjr_render(renderer._rect, scene, renderer._mjr_context)
        mujoco.mjr_readPixels(rgb.numpy(), raw.numpy(), renderer._rect, renderer._mjr_context)
    finally:
        scene.flags[:] = flags
    # reversed-Z depth buffer (Renderer sets mjDEPTH_ZEROFAR: 1 at the near plane, 0 at the far one) -> metres;
    # reversed Z keeps float32 precise at every distance, so no float64 detour is needed
    extent = renderer.model.stat.extent
    near, far = renderer.model.vis.map.znear * extent, renderer.model.vis.map.zfar * extent
    depth = (near * far / (far - near)) / (raw + near / (far - near))
    # segment id s + 1 is painted as the colour r + 256 g + 65536 b; 0 is the background
    lut = torch.full((scene.ngeom + 1,), -1, dtype=torch.long)
    geom_type = int(mujoco.mjtObj.mjOBJ_GEOM)
    for g in scene.geoms[:scene.ngeom]:
        if g.segid >= 0 and g.objtype == geom_type:
            lut[g.segid + 1] = g.objid
    c = rgb.int()
    seg = lut[(c[..., 0] | c[..., 1] << 8 | c[..., 2] << 16).clamp(max=scene.ngeom)]
    return depth.flip(0), seg.flip(0)  # GL rows run bottom-up


def frame_labels(model: mujoco.MjModel, data: mujoco.MjData, renderer: mujoco.Renderer, cameras: list[str],
                 groups: list[tuple[str, list[int]]], min_pixels: int = BOX_MIN_PIXELS,
                 scene_option: mujoco.MjvOption | None = None) -> dict:
    """Depth, segmentation and boxes of the current state for each camera (the model's camera names), rendered with
    the geom groups of scene_option (None: the renderer's default), which must be the RGB frames' own.
    groups: K (phrase, geom ids) pairs; a group's box is the union of its geoms' visible pixels.
    -> depth (V, H, W) float32 metric z-depth (m), seg (V, H, W) int64 geom id (-1 background or non-geom),
       boxes (V, K, 4) float32 (x0, y0, x1, y1) pixels, box_valid (V, K) bool (False below min_pixels visible pixels).
    The renderer stays in RGB mode (its next render() is a colour image of whatever update_scene it gets)."""
    _camera_ids(model, cameras)
    depth, seg = zip(*(_render_depth_seg(renderer, data, cam, scene_option) for cam in cameras))
    seg = torch.stack(seg)
    boxes, valid = seg_boxes(seg, _group_members(model, groups), min_pixels)
    return {"depth": torch.stack(depth), "seg": seg, "boxes": boxes, "box_valid": valid}


def pose_labels(model: mujoco.MjModel, data: mujoco.MjData, cameras: list[str]) -> dict:
    """World poses of the current state: body_xpos (nbody, 3), body_xmat (nbody, 3, 3), cam_xpos (V, 3),
    cam_xmat (V, 3, 3), float32 (rotation columns = the frame's axes in world coordinates)."""
    ids = torch.tensor(_camera_ids(model, cameras), dtype=torch.long)
    f32 = torch.float32
    return {"body_xpos": torch.tensor(data.xpos, dtype=f32),  # torch.tensor copies: data changes every step
            "body_xmat": torch.tensor(data.xmat, dtype=f32).reshape(model.nbody, 3, 3),
            "cam_xpos": torch.tensor(data.cam_xpos, dtype=f32)[ids],
            "cam_xmat": torch.tensor(data.cam_xmat, dtype=f32).reshape(model.ncam, 3, 3)[ids]}


def stack_labels(per_step: list[dict], model: mujoco.MjModel, cameras: list[str],
                 groups: list[tuple[str, list[int]]]) -> dict:
    """T per-step (frame_labels | pose_labels) dicts -> the episode's "labels" dict (storage: this section's notes):
    depth/seg as lists T of lists V of 16-bit PNGs, boxes (T,V,K,4), box_valid (T,V,K), box_names (K,),
    geom_body (ngeom,), body_xpos (T,nbody,3), body_xmat (T,nbody,3,3), cam_xpos (T,V,3), cam_xmat (T,V,3,3),
    cam_fovy (V,) degrees."""
    if not per_step:
        raise ValueError("stack_labels: expected at least one step, got 0")
    ids = torch.tensor(_camera_ids(model, cameras), dtype=torch.long)
    mm = lambda d: (d * 1000.0).round().clamp(0, 65535).to(torch.uint16)  # noqa: E731  1 mm steps, far clipped
    out = {"depth": [[encode_png(mm(d)) for d in s["depth"]] for s in per_step],
           "seg": [[encode_png((g + 1).to(torch.uint16)) for g in s["seg"]] for s in per_step],
           "box_names": [name for name, _ in groups],
           "geom_body": torch.tensor(model.geom_bodyid, dtype=torch.long),
           "cam_fovy": torch.tensor(model.cam_fovy, dtype=torch.float32)[ids]}
    for key in ("boxes", "box_valid", "body_xpos", "body_xmat", "cam_xpos", "cam_xmat"):
        out[key] = torch.stack([s[key] for s in per_step])
    return out


def decode_depth(ep: dict) -> torch.Tensor:
    """An episode's stored depth -> (T, V, H, W) float32 metres."""
    return torch.stack([torch.stack([decode_png(b) for b in views]) for views in ep["labels"]["depth"]]).float() / 1000.0


def decode_seg(ep: dict) -> torch.Tensor:
    """An episode's stored segmentation -> (T, V, H, W) int64 geom id, -1 background."""
    return torch.stack([torch.stack([decode_png(b) for b in views]) for views in ep["labels"]["seg"]]).long() - 1


def _focal(fovy_deg: torch.Tensor, H: int) -> torch.Tensor:
    return 0.5 * H / torch.tan(torch.deg2rad(fovy_deg) / 2)


def project_points(p: torch.Tensor, cam_xpos: torch.Tensor, cam_xmat: torch.Tensor, fovy: float, H: int, W: int):
    """World points p (..., N, 3) through cameras (..., 3), (..., 3, 3) -> pixel xy (..., N, 2) and z-depth (..., N)."""
    pc = (p - cam_xpos.unsqueeze(-2)) @ cam_xmat  # rows: R^T (p - c) in the camera frame
    z = -pc[..., 2]
    f = _focal(torch.as_tensor(fovy, dtype=p.dtype), H)
    xy = torch.stack([W / 2 + f * pc[..., 0] / z, H / 2 - f * pc[..., 1] / z], -1)
    return xy, z


def unproject_pixels(xy: torch.Tensor, z: torch.Tensor, cam_xpos: torch.Tensor, cam_xmat: torch.Tensor,
                     fovy: float, H: int, W: int) -> torch.Tensor:
    """Pixel xy (N, 2) with z-depth (N,) through a camera (3,), (3, 3) -> world points (N, 3)."""
    f = _focal(torch.as_tensor(fovy, dtype=xy.dtype), H)
    pc = torch.stack([(xy[:, 0] - W / 2) * z / f, -(xy[:, 1] - H / 2) * z / f, -z], -1)
    return cam_xpos + pc @ cam_xmat.T


def _query_depth(depth: torch.Tensor, seg: torch.Tensor, q: torch.Tensor, geom: torch.Tensor) -> torch.Tensor:
    """Depth (N,) at sub-pixel points q (N, 2). The pixel-centre depth is off by up to ~0.7 px of depth gradient
    (~5 mm on the table seen at 45 deg), which becomes parallax once the point moves; so interpolate bilinearly in
    inverse depth (exact on a plane) where the 4 surrounding pixel centres show the same geom as the point's pixel,
    and take the pixel's own depth at geom edges."""
    H, W = depth.shape
    u, v = q[:, 0] - 0.5, q[:, 1] - 0.5
    j0 = u.floor().long().clamp(0, W - 2)
    i0 = v.floor().long().clamp(0, H - 2)
    wu, wv = (u - j0).clamp(0, 1), (v - i0).clamp(0, 1)
    inv, same = 0.0, torch.ones_like(geom, dtype=torch.bool)
    for di, wi in ((0, 1 - wv), (1, wv)):
        for dj, wj in ((0, 1 - wu), (1, wu)):
            inv = inv + wi * wj / depth[i0 + di, j0 + dj]
            same &= seg[i0 + di, j0 + dj] == geom
    i, j = q[:, 1].floor().long().clamp(0, H - 1), q[:, 0].floor().long().clamp(0, W - 1)
    return torch.where(same, 1 / inv, depth[i, j])


def carried_points(q: torch.Tensor, depth0: torch.Tensor, seg0: torch.Tensor, geom_body: torch.Tensor, fovy: float,
                   cam_xpos: torch.Tensor, cam_xmat: torch.Tensor, body_xpos: torch.Tensor, body_xmat: torch.Tensor):
    """Query pixels q (N, 2) of frame 0, lifted with its depth0 (H, W) m to world points, each attached to the body
    of the geom under it in seg0 (H, W) (background: the static world body, 0) and carried with that body's poses
    body_xpos (T, nbody, 3), body_xmat (T, nbody, 3, 3), projected through the camera poses cam_xpos (T, 3),
    cam_xmat (T, 3, 3) -> pixel xy (T, N, 2) and z-depth (T, N); frame 0 of every pose is the query frame's."""
    H, W = seg0.shape
    i = q[:, 1].floor().long().clamp(0, H - 1)
    j = q[:, 0].floor().long().clamp(0, W - 1)
    geom = seg0[i, j]
    body = torch.where(geom >= 0, geom_body[geom.clamp(min=0)], 0)
    world = unproject_pixels(q, _query_depth(depth0, seg0, q, geom), cam_xpos[0], cam_xmat[0], fovy, H, W)
    bpos, bmat = body_xpos[:, body], body_xmat[:, body]  # (T, N, 3), (T, N, 3, 3)
    local = ((world - bpos[0]).unsqueeze(-2) @ bmat[0]).squeeze(-2)  # R_b^T (p - x_b)
    pts = bpos + (bmat @ local.unsqueeze(-1)).squeeze(-1)  # (T, N, 3)
    return project_points(pts, cam_xpos, cam_xmat, fovy, H, W)


def episode_tracks(ep: dict, t0: int, view: int, query_xy: torch.Tensor, horizon: int = 16):
    """Exact 2D tracks of query pixels of frame t0 in one view, from the privileged labels.
    query_xy (N, 2) pixel coords -> tracks (horizon, N, 2) float32 pixel coords (tracks[0] = the queries),
    vis (horizon, N) bool. Each query pixel is lifted with its stored depth to a world point, attached to the body of
    the geom under it (background: the static world body), moved with that body, projected through each frame's camera
    pose (frames t0 + k, clamped to the last); visible when inside the image and not behind the rendered depth."""
    lab = ep["labels"]
    T, V = len(lab["depth"]), len(lab["depth"][0])
    if not 0 <= t0 < T:
        raise ValueError(f"episode_tracks: t0 must lie in [0, {T}), got {t0}")
    if not 0 <= view < V:
        raise ValueError(f"episode_tracks: view must lie in [0, {V}), got {view}")
    if horizon < 1:
        raise ValueError(f"episode_tracks: horizon must be >= 1, got {horizon}")
    q = torch.as_tensor(query_xy, dtype=torch.float32)
    if q.dim() != 2 or q.shape[1] != 2:
        raise ValueError(f"episode_tracks: query_xy must have shape (N, 2), got {tuple(q.shape)}")
    ts = (t0 + torch.arange(horizon)).clamp(max=T - 1)
    depth = torch.stack([decode_png(lab["depth"][t][view]) for t in ts.unique().tolist()]).float() / 1000.0
    depth = depth[ts - t0]  # (horizon, H, W): the unique frames are t0, t0 + 1, ..., so frame t sits at t - t0
    seg0 = decode_png(lab["seg"][t0][view]).long() - 1
    H, W = seg0.shape
    cpos, cmat = lab["cam_xpos"][ts, view], lab["cam_xmat"][ts, view]
    xy, z = carried_points(q, depth[0], seg0, lab["geom_body"], float(lab["cam_fovy"][view]), cpos, cmat,
                           lab["body_xpos"][ts], lab["body_xmat"][ts])
    inside = (xy[..., 0] >= 0) & (xy[..., 0] < W) & (xy[..., 1] >= 0) & (xy[..., 1] < H) & (z > 0)
    # The point lies inside the square of its 4 nearest pixel centres; a surface sampled there is at least as far as
    # the point at one of the corners, so the max of the 4 depths avoids false occlusion on steep surfaces.
    jx = (xy[..., 0] - 0.5).floor().nan_to_num(0).clamp(-1, W - 1).long()
    iy = (xy[..., 1] - 0.5).floor().nan_to_num(0).clamp(-1, H - 1).long()
    k = torch.arange(horizon).unsqueeze(1)
    near = torch.stack([depth[k, (iy + a).clamp(0, H - 1), (jx + b).clamp(0, W - 1)]
                        for a in (0, 1) for b in (0, 1)]).amax(0)
    vis = inside & (z <= near + TRACK_DEPTH_TOL[0] + TRACK_DEPTH_TOL[1] * z)
    return xy.float(), vis
