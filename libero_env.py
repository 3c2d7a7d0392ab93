"""libero_env.py — the real LIBERO benchmark behind the interface of the project's simulator (sim.py).

The paper evaluates SSI-Policy on LIBERO (Liu et al., 2023): a Panda arm in robosuite, four suites of ten
language-conditioned tasks (libero_spatial, libero_object, libero_goal, libero_10), each task with 50 fixed initial
states. The evaluation protocol is ATM's (Wen et al., 2024): episode i of a task starts from initial state i and
fails if the task is not done within 600 control steps. This module is an optional backend that offers those tasks
(and LIBERO-PRO's perturbed suites, which share LIBERO's benchmark dict) through the same environment interface as
sim.py, plus a scripted expert that reads privileged object poses to record demonstrations: it picks and places
("on"/"in" goals), opens drawers by their handles and turns stove knobs ("open"/"turnon"); a task that must close
something (libero_10's bottom drawer and microwave) gets no script, and the expert holds still.

LIBERO and robosuite are imported inside the functions that need them, so this module imports without them; they
live in their own environment (requirements-libero.txt: LIBERO pins mujoco 3.17, the project mujoco 4).

Control is LIBERO's own (robosuite OSC_POSE, delta, 20 Hz): an action is [dx, dy, dz, droll, dpitch, dyaw, gripper]
in [-1, 1], scaled to 0.05 m and 0.5 rad per step (rotation = world-frame axis-angle), gripper -1 open / +1 close.
Out-of-range entries are CLIPPED to [-1, 1]; NaN/inf entries are REFUSED with ValueError. A NaN state ends the
episode as a failure (terminated, info["unstable"] = True). Success is LIBERO's goal check (env.check_success()).

Observation: {"rgb": (V, H, W, 3) uint8, upright, views agentview and eye_in_hand ((0, H, W, 3) when render=False),
"proprio": (PROPRIO_DIM,) float32, "instruction": str}, an `Observation` dict that renders its frames when "rgb" is
first read, of the state it was made in, so steps whose frames nobody reads render nothing. Frames come from a
mujoco.Renderer on robosuite's model (upright as MuJoCo renders them; LIBERO's own camera observations are upside
down), with shadows, reflections and multisampling off (LiberoConfig) to halve the cost of its 726k-vertex scenes,
and only the visual geoms shown (env.scene_option hides robosuite's collision geoms, as LIBERO's frames do).
Proprio, as in sim.py: tool (grip site) position (3), its rotation matrix columns 0-1 (6), gripper opening in metres
(1), the 7 arm joint positions (7) -> PROPRIO_DIM = 17.
Privileged state (env.state()): per movable object in LIBERO's object order its body position (3) and rotation
columns 0-1 (6), zero-padded to STATE_OBJECTS = 12 objects -> STATE_DIM = 108.
LIBERO's demonstration files (robomimic's HDF5 layout; ssi.py reads and writes them) keep the robot's state as obs
ee_pos, ee_ori, gripper_states and joint_states: robomimic_proprio turns them into the proprio above,
robomimic_obs back, and env.robomimic_record() is what a step adds for them (MuJoCo state, finger positions).

Initial states: reset(options={"init_state": i}) starts from LIBERO's fixed state i (evaluation; the same actions give
the same rollout every time, which LIBERO's own set_init_state does not promise); reset(seed=s)
draws a fresh placement from the task's BDDL regions (demonstrations: LIBERO's samplers, seeded per task and seed,
so they differ from the 50 evaluation states). Either way the scene then settles for a few zero-action steps, as
LIBERO's evaluation does, before step 0.

Public API
    SUITES: the four LIBERO suites;  suites() -> every suite of the benchmark dict (LIBERO-PRO's included)
    tasks(suite) -> list[LiberoTask] (.name short slug, .instruction, .objects phrases, .goal, .plan, .index);
        base_suite(suite) -> the LIBERO suite a LIBERO-PRO suite perturbs
    ROBOTS = ("panda",);  CAMERAS;  PROPRIO_DIM = 17;  STATE_DIM = 108;  LiberoConfig
    env = make_env(suite, task, robot="panda", image_size=128, seed=0, render=True, cameras=None, max_steps=None)
    obs, info = env.reset(seed=None, options=None);  obs, reward, terminated, truncated, info = env.step(action)
    env.expert_action() -> (7,) float32;  env.replan_expert();  env.success() -> bool;  env.proprio() -> (17,)
    env.state() -> (STATE_DIM,) float32;  env.object_positions() -> name -> xyz (3,) float64;  env.close()
    env.suite, env.task, env.robot, env.cameras, env.image_size, env.max_steps, env.n_init_states
    env.robomimic_record() -> {"states", "gripper_states"};  env.model_xml() -> str (the scene's MJCF)
    privileged labels (sim.record_episode(env, seed, labels=True) renders them with sim.py's label functions):
        env.model / env.data / env.renderer;  env.label_cameras (robosuite's names of the views: agentview,
        robot0_eye_in_hand);  env.scene_option (the frames' geom groups);  env.label_groups() -> [(phrase, geom ids)]
        for every movable object and fixture and the gripper
    robomimic_proprio(obs) -> (T, 17);  robomimic_obs(proprio, gripper_states) -> LIBERO's obs of the robot
    expert_stats(suite, tasks=None, episodes=5, init_states=False) -> task name -> {success, mean_steps, max_steps}
    command line: python libero_env.py libero_object --episodes 5 [--tasks 0 3] [--init-states]

Example
    env = make_env("libero_spatial", 0, render=False)
    obs, info = env.reset(options={"init_state": 0})
    while True:
        obs, reward, terminated, truncated, info = env.step(env.expert_action())
        if terminated or truncated:
            break
    print(info["success"], obs["proprio"].shape)      # True torch.Size([17])
"""
import math
import os
import random
import re
import time
from dataclasses import dataclass, field

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import torch

SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")
ALIASES = {"spatial": "libero_spatial", "object": "libero_object", "goal": "libero_goal", "long": "libero_10"}
ROBOTS = ("panda",)            # LIBERO mounts only the Panda (its MountedPanda)
CAMERAS = {"agentview": "agentview", "eye_in_hand": "robot0_eye_in_hand"}   # our view name -> robosuite camera
PROPRIO_DIM = 17
STATE_OBJECTS = 12             # libero_10 has 8 movable objects, LIBERO-PRO adds one or two
STATE_DIM = 9 * STATE_OBJECTS


@dataclass
class LiberoConfig:
    cameras: tuple = ("agentview", "eye_in_hand")
    max_steps: int = 600            # ATM's evaluation limit per episode
    pos_scale: float = 0.05         # m per unit translation action: OSC_POSE's output_max in LIBERO's controller
                                    # config, which this does not set (ssi.py reads it to turn deltas into targets)
    settle_steps: int = 5           # zero-action steps after a reset (LIBERO's evaluations wait 5-10 for objects to land)
    shadows: bool = False           # rendering: off for cost (the scenes are 726k vertices)
    reflections: bool = False
    offsamples: int = 0             # multisampling of the offscreen buffer
    # the scripted expert
    gain: float = 10.0              # translation action per metre of error (0.5 of the error per step)
    approach: float = 0.10          # hover this far above the grasp point before the descent
    descend_speed: float = 0.3      # action cap of the descent: knocking a bowl off its perch costs the episode
    tol: float = 0.005              # m, a waypoint is reached
    close_steps: int = 15           # the Panda's fingers need ~12 steps to close on an object
    open_steps: int = 10
    max_grip: float = 0.075         # widest part the open fingers (8 cm) close across; wider objects: rim grasp
    grasp_depth: float = 0.03       # how far below an object's top the fingers close (the fingertip pads are ~4 cm)
    rim_depth: float = 0.02         # the same for a rim grasp
    rim_inset: float = 0.012        # rim grasp point: this far inside the object's outer radius
    lift: float = 0.10              # lift at least this much after the grasp
    retries: int = 2                # grasps tried again when the object stayed behind
    clearance: float = 0.06         # the carried object's bottom clears the target's top by this much
    place_gap: float = 0.015        # release with the object's bottom this far above the target's surface
    phase_steps: int = 80           # a waypoint not reached in this many steps is given up (the next phase starts)
    back: float = 0.08              # back off this far from an opened drawer's handle
    twist: float = 1.6              # rad a stove's knob is turned (on beyond 0.5; it sticks, then gives)
    twist_steps: int = 60           # steps the twist ramps over
    fresh_seed_base: int = 1_000_003  # numpy seeds of fresh placements start here, away from the small seeds


CFG = LiberoConfig()


def _bad(what: str, value, choices) -> ValueError:
    return ValueError(f"unknown {what} {value!r}; valid: {', '.join(str(c) for c in choices)}")


# ---------------------------------------------------------------------------------------------- suites and tasks
@dataclass
class LiberoTask:
    name: str              # short slug of the instruction, unique in its suite
    instruction: str       # LIBERO's language; on a LIBERO-PRO suite that rewords it, the reworded one
    objects: list          # phrases of the task-relevant objects named in the instruction ("black bowl", "plate")
    goal: list             # LIBERO's goal predicates, e.g. [["on", "akita_black_bowl_1", "plate_1"]]
    index: int             # position in the suite
    libero_name: str = ""  # LIBERO's own task name
    bddl: str = ""         # path of the task's BDDL file
    wording: str = ""      # the instruction as the BDDL file words it
    problem: str = ""      # the BDDL file's problem: the key of LIBERO's env class (TASK_MAPPING)

    @property
    def plan(self) -> list:
        """The pick-and-places of the goal, in sim.Task.plan's form: ("pick", object, target) per "on"/"in"
        predicate (ssi.py's Outcome reads which object a rollout must lift)."""
        return [("pick", g[1], g[2]) for g in self.goal if g[0] in ("on", "in") and len(g) == 3]


_STOP = {"the", "a", "an", "pick", "up", "and", "place", "it", "put", "both", "of", "its"}
_PHRASE = {"porcelain_mug": "white mug"}    # LIBERO categories the instructions name otherwise
_TASKS: dict = {}


def _benchmark():
    try:
        from libero.libero import benchmark
    except ImportError as e:
        raise ImportError("libero_env needs LIBERO: pip install -r requirements-libero.txt "
                          "(in its own environment)") from e
    return benchmark.get_benchmark_dict()


def suites() -> list:
    """Every suite name of LIBERO's benchmark dict: the four LIBERO suites first, then the rest (libero_90,
    LIBERO-PRO's perturbed suites such as libero_object_swap, libero_spatial_lan, ...)."""
    names = sorted(_benchmark())
    return [s for s in SUITES if s in names] + [s for s in names if s not in SUITES]


def _suite_name(suite: str) -> str:
    suite = ALIASES.get(suite, suite)
    if suite in SUITES:
        return suite
    try:
        names = suites()
    except ImportError:
        raise _bad("suite", suite, list(SUITES) + list(ALIASES) + ["(LIBERO-PRO suites need the libero package)"])
    if suite not in names:
        raise _bad("suite", suite, names)
    return suite


def _slug(instruction: str) -> str:
    return "_".join(w for w in re.findall(r"[a-z0-9]+", instruction.lower()) if w not in _STOP)


def _span(words: set, tokens: list) -> str:
    """The shortest run of instruction tokens that starts and ends with a name word and holds every name word
    the instruction has ("white_yellow_mug" -> "yellow and white mug")."""
    present = words & set(tokens)
    best = None
    for i, t in enumerate(tokens):
        if t not in present:
            continue
        seen = set()
        for j in range(i, len(tokens)):
            seen |= {tokens[j]} & present
            if seen == present:
                if best is None or j - i < best[1] - best[0]:
                    best = (i, j)
                break
    return " ".join(tokens[best[0]:best[1] + 1]) if best else ""


def _phrase(name: str, instruction: str, instances: list) -> str:
    """Human-readable phrase of a goal argument (an object instance or a region of one)."""
    tokens = re.findall(r"[a-z0-9]+", instruction.lower())
    base = max((i for i in instances if name == i or name.startswith(i + "_")), key=len, default=name)
    category = re.sub(r"_\d+$", "", base)
    if category in _PHRASE and _PHRASE[category] in instruction:
        return _PHRASE[category]
    words = {w for w in category.split("_") if not w.isdigit()}
    phrase = _span(words, tokens)
    if not phrase and base != name:    # a region of the table ("main_table_stove_front_region"): "front of the stove"
        phrase = _span({w for w in name[len(base):].split("_") if w and w not in ("region", "side")}, tokens)
    return phrase or category.replace("_", " ")


def base_suite(suite: str) -> str | None:
    """The LIBERO suite a LIBERO-PRO suite perturbs (libero_spatial_lan -> libero_spatial); None for the four."""
    suite = _suite_name(suite)
    return None if suite in SUITES else max((s for s in SUITES if suite.startswith(s + "_")), key=len, default=None)


def tasks(suite: str) -> list:
    """The suite's tasks as LiberoTask records (parses the BDDL files; no simulation is built). LIBERO's benchmark
    names every suite's task i by the same file-derived language; a LIBERO-PRO suite's reworded instruction
    (_lan, _task) is only in its BDDL file, which also words the base task differently from that language. So a
    task takes its BDDL wording where it differs from its base task's, and the base task's language otherwise."""
    suite = _suite_name(suite)
    if suite not in _TASKS:
        s = _benchmark()[suite]()        # first: without LIBERO, its error says how to install it
        base = tasks(base_suite(suite)) if base_suite(suite) else None
        from libero.libero import get_libero_path
        from libero.libero.envs.bddl_utils import robosuite_parse_problem
        out, seen = [], set()
        for i in range(s.n_tasks):
            t = s.get_task(i)
            bddl = os.path.join(get_libero_path("bddl_files"), t.problem_folder, t.bddl_file)
            p = robosuite_parse_problem(bddl)
            instances = [n for group in (p["objects"], p["fixtures"]) for names in group.values() for n in names]
            goal = [list(g) for g in p["goal_state"]]
            args = list(dict.fromkeys(a for g in goal for a in g[1:]))
            objects = list(dict.fromkeys(_phrase(a, t.language, instances) for a in args))
            name = _slug(t.language)
            if name in seen:
                name = f"{name}_{i}"
            seen.add(name)
            wording = " ".join(p["language_instruction"])
            reworded = base is not None and i < len(base) and wording != base[i].wording
            out.append(LiberoTask(name, wording if reworded else t.language, objects, goal, i, t.name, bddl,
                                  wording, p["problem_name"]))
        _TASKS[suite] = out
    return _TASKS[suite]


_suite_tasks = tasks    # expert_stats' argument `tasks` shadows the function


# ---------------------------------------------------------------------------------------------- rotations (torch)
def _rot_z(yaw: float) -> torch.Tensor:
    c, s = math.cos(yaw), math.sin(yaw)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


# The Panda's grip site pointing straight down with its fingers closing along world y (LIBERO's start pose, level).
_DOWN = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]], dtype=torch.float64)


def _rot_vec(R: torch.Tensor) -> torch.Tensor:
    """(3, 3) rotation -> (3,) axis-angle, angle in [0, pi] (MuJoCo's conversions on the tensors' memory)."""
    q = torch.zeros(4, dtype=torch.float64)
    mujoco.mju_mat2Quat(q.numpy(), R.contiguous().flatten().numpy())
    if q[0] < 0:
        q = -q
    w = torch.zeros(3, dtype=torch.float64)
    mujoco.mju_quat2Vel(w.numpy(), q.numpy(), 1.0)
    return w


def _rot_mat(w: torch.Tensor) -> torch.Tensor:
    """(N, 3) axis-angle -> (N, 3, 3) rotations (Rodrigues' formula; any angle, the inverse of _rot_vec)."""
    w = w.double()
    angle = w.norm(dim=1, keepdim=True)
    k = w / angle.clamp_min(1e-12)
    K = torch.zeros(len(w), 3, 3, dtype=torch.float64)
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K = K - K.transpose(1, 2)
    s, c = angle.sin()[..., None], angle.cos()[..., None]
    return torch.eye(3, dtype=torch.float64) + s * K + (1 - c) * K @ K


def _wrap_half(a: float) -> float:
    """Angle modulo pi into [-pi/2, pi/2): two-finger grasps are symmetric under a half turn."""
    return (a + math.pi / 2) % math.pi - math.pi / 2


# ---------------------------------------------------------------------------------------------- LIBERO's files
# LIBERO's obs of the robot (scripts/create_dataset.py, which made its released datasets, from robosuite's
# observations): ee_pos = robot0_eef_pos, the grip site's position (our proprio's); ee_ori = robot0_eef_quat as
# axis-angle, the orientation of the hand BODY robot0_right_hand, not of the grip site; ee_states = both;
# gripper_states = robot0_gripper_qpos, the two finger joints; joint_states = robot0_joint_pos, the 7 arm joints.
# The grip site is the hand turned a quarter about its z axis (R_site = R_hand @ HAND_TO_SITE, measured on LIBERO's
# Panda, the same in every pose).
HAND_TO_SITE = torch.tensor([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def robomimic_proprio(obs: dict) -> torch.Tensor:
    """LIBERO's obs of the robot (tensors ee_pos (T, 3), ee_ori (T, 3), gripper_states (T, 2), joint_states (T, 7))
    -> (T, PROPRIO_DIM) float32 proprio, as env.proprio() gives it."""
    R = _rot_mat(obs["ee_ori"]) @ HAND_TO_SITE
    grip = obs["gripper_states"][:, :1].double() - obs["gripper_states"][:, 1:2].double()
    return torch.cat([obs["ee_pos"].double(), R[:, :, 0], R[:, :, 1], grip, obs["joint_states"].double()], 1).float()


def robomimic_obs(proprio: torch.Tensor, gripper_states: torch.Tensor) -> dict:
    """(T, PROPRIO_DIM) proprio and the finger joints (T, 2) -> LIBERO's obs of the robot (float64), the inverse of
    robomimic_proprio."""
    c0, c1 = proprio[:, 3:6].double(), proprio[:, 6:9].double()
    R = torch.stack([c0, c1, torch.linalg.cross(c0, c1)], 2) @ HAND_TO_SITE.T
    ee_pos, ee_ori = proprio[:, :3].double(), torch.stack([_rot_vec(r) for r in R])
    return {"ee_pos": ee_pos, "ee_ori": ee_ori, "ee_states": torch.cat([ee_pos, ee_ori], 1),
            "gripper_states": gripper_states.double(), "joint_states": proprio[:, 10:17].double()}


# ---------------------------------------------------------------------------------------------- environment
class Observation(dict):
    """What reset and step return: a dict whose "rgb" entry is rendered when first read, of the state the
    observation was made in. Reading, iterating or copying it renders the frames once; they are then kept."""

    def __init__(self, env: "LiberoEnv", qpos: torch.Tensor | None):
        super().__init__()
        self._env, self._qpos = env, qpos

    def _pending(self) -> bool:
        return self._qpos is not None and not dict.__contains__(self, "rgb")

    def __missing__(self, key):
        if key != "rgb" or self._qpos is None:
            raise KeyError(key)
        rgb = self._env._render(self._qpos)
        self["rgb"] = rgb
        return rgb

    def __contains__(self, key) -> bool:
        return dict.__contains__(self, key) or (key == "rgb" and self._pending())

    def keys(self):
        return list(dict.keys(self)) + (["rgb"] if self._pending() else [])

    def __iter__(self):
        return iter(self.keys())

    def __len__(self) -> int:
        return len(self.keys())

    def get(self, key, default=None):
        return self[key] if key in self else default

    def items(self):
        return [(k, self[k]) for k in self.keys()]

    def values(self):
        return [self[k] for k in self.keys()]

    def copy(self) -> dict:
        return dict(self.items())


@dataclass
class _Op:
    """One step of the expert's plan: a pick-and-place (kind "on" / "in": grasp obj, put it on / in target, both
    named as in LIBERO's goal predicates) or a fixture's articulation (kind "open": obj a drawer's region, "turnon":
    obj a stove; target None)."""
    kind: str
    obj: str
    target: str = None
    phase: int = 0
    t: int = 0                     # steps spent in the phase
    grasp: tuple = None            # (offset from the object's body origin in its frame (3,), yaw) chosen at phase 0
    memo: dict = field(default_factory=dict)


class LiberoEnv:
    """One LIBERO task. Build with make_env(); the gym-style API is reset / step / expert_action / close."""

    # each op kind's phases, in order; an op whose phase reaches "done" is over
    PICK = ("above", "descend", "close", "lift", "carry", "lower", "open", "retreat", "done")
    PHASES = {"on": PICK, "in": PICK,
              "open": ("front", "reach", "close", "pull", "open", "back", "retreat", "turn", "done"),   # by its handle
              "turnon": ("above", "descend", "close", "twist", "open", "retreat", "done")}   # a stove's knob

    def __init__(self, suite: str, task: LiberoTask, robot: str, image_size: int, seed: int, render: bool,
                 cameras: list, max_steps: int, cfg: LiberoConfig):
        from libero.libero.envs.env_wrapper import ControlEnv
        self.suite, self.task, self.robot, self.cfg = suite, task, robot, cfg
        self.image_size, self.max_steps = image_size, max_steps
        # ControlEnv, not OffScreenRenderEnv: that one always builds robosuite's renderer; we render ourselves
        # (lazily). hard_reset=False keeps the model across resets to LIBERO's init states (~0.1 s, not a rebuild).
        self._env = ControlEnv(bddl_file_name=task.bddl, robots=["Panda"], use_camera_obs=False,
                               has_renderer=False, has_offscreen_renderer=False, hard_reset=False,
                               ignore_done=True, horizon=10 ** 9)
        self._raw = self._env.env
        self.cameras = list(cameras) if render else []
        self.renderer, self._view = None, None
        self._rng = random.Random(seed)
        self._init_states = None
        self._t, self._ops = 0, None
        self._bind()
        if len(self.movable) > STATE_OBJECTS:
            raise ValueError(f"{task.name} has {len(self.movable)} movable objects; state() holds {STATE_OBJECTS}")

    def _bind(self) -> None:
        """Reads robosuite's current model: its MjModel and MjData, our renderer on them and the ids the expert
        uses. A fresh placement rebuilds the model (reset), so this runs again after one."""
        self.model, self.data = self._raw.sim.model._model, self._raw.sim.data._data
        m, cfg = self.model, self.cfg
        if self.renderer is not None:
            self.renderer.close()
        # robosuite keeps its collision geoms in group 0 and its visual geoms in group 1; LIBERO's own frames show
        # the visual ones only (without this the arm renders as coloured hulls and every object twice)
        self.scene_option = mujoco.MjvOption()
        self.scene_option.geomgroup[0] = 0
        if self.cameras:
            m.vis.quality.offsamples = cfg.offsamples
            m.vis.global_.offwidth = max(int(m.vis.global_.offwidth), self.image_size)
            m.vis.global_.offheight = max(int(m.vis.global_.offheight), self.image_size)
            self.renderer = mujoco.Renderer(m, self.image_size, self.image_size)
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = cfg.shadows
            self.renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = cfg.reflections
            self._view = mujoco.MjData(m)
        self._boxes: dict = {}
        self._parent = m.body_parentid.tolist()
        self._geom_body = m.geom_bodyid.tolist()
        robot0 = self._raw.robots[0]
        self._site = int(robot0.eef_site_id)
        self._arm = [int(i) for i in robot0._ref_joint_pos_indexes]
        self._fingers = [int(i) for i in robot0._ref_gripper_joint_pos_indexes]
        self._robot_bodies = {b for b in range(m.nbody)
                              if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith(
                                  ("robot0_", "gripper0_", "mount0_"))}
        self._gripper_bodies = {b for b in range(m.nbody)
                                if (mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "").startswith("gripper0_")}
        self.movable = list(self._raw.objects_dict)   # LIBERO's movable objects, in its order

    @property
    def n_init_states(self) -> int:
        return len(self._fixed_states())

    def _fixed_states(self) -> torch.Tensor:
        if self._init_states is None:
            s = _benchmark()[self.suite]()
            self._init_states = torch.as_tensor(s.get_task_init_states(self.task.index)).double()
        return self._init_states

    # ---------------------------------------------------------------- reset / step
    def reset(self, seed: int = None, options: dict = None) -> tuple:
        """options={"init_state": i}: LIBERO's fixed initial state i; else a fresh placement from the BDDL regions
        drawn by seed (per task), or by the env's own stream without one -> (obs, info)."""
        options = options or {}
        unknown = set(options) - {"init_state"}
        if unknown:
            raise _bad("reset option", sorted(unknown)[0], ["init_state"])
        if "init_state" in options:
            i, states = options["init_state"], self._fixed_states()
            if not isinstance(i, int) or isinstance(i, bool) or not 0 <= i < len(states):
                raise ValueError(f"init_state must be an int in 0..{len(states) - 1}, got {i!r}")
            # the same rollout from the same state: the reset's placement seeded (it draws from numpy's global
            # generator), the solver's warm start cleared and the gripper's command ramp (robosuite steps it 0.2 a
            # step from where the last episode left it) zeroed, which set_init_state all leaves as they were
            self._env.seed(i)
            self._env.reset()
            self._env.set_init_state(states[i].numpy())
            self.data.qacc_warmstart[:] = 0.0
            gripper = self._raw.robots[0].gripper
            gripper.current_action = gripper.current_action * 0.0
        else:
            if seed is not None:    # per task, so the same seed gives a different placement in every task
                self._rng = random.Random(f"{self.suite}/{self.task.name}/{seed}")
            # LIBERO's placement samplers draw from numpy's global generator, which env.seed seeds
            self._env.seed(self.cfg.fresh_seed_base + self._rng.randrange(2 ** 30))
            # a rebuilt model: a reset that keeps it places objects that stand on a fixture wrongly (libero_spatial's
            # bowl on the stove lands beside the table, x -0.68, and falls to the floor)
            self._raw.hard_reset = True
            try:
                self._env.reset()
            finally:
                self._raw.hard_reset = False
            self._bind()
        hold = torch.zeros(7, dtype=torch.float64)
        hold[6] = -1.0
        for _ in range(self.cfg.settle_steps):
            self._env.step(hold.numpy())
        self._t = 0
        self._ops = self._plan()
        info = {"success": False, "is_success": False, "task": self.task.name, "instruction": self.task.instruction}
        return self._obs(), info

    def step(self, action) -> tuple:
        """action (7,) in [-1, 1] (clipped; NaN refused) -> (obs, reward 1/0, terminated on success or a NaN state,
        truncated at max_steps, info with "success" and "is_success")."""
        a = torch.as_tensor(action, dtype=torch.float64).flatten()
        if a.numel() != 7:
            raise ValueError(f"action must have 7 entries (dx, dy, dz, droll, dpitch, dyaw, gripper), "
                             f"got shape {tuple(torch.as_tensor(action).shape)}")
        if not bool(torch.isfinite(a).all()):
            raise ValueError(f"action has non-finite entries: {a.tolist()}")
        if self._ops is None:
            raise ValueError("step() needs reset() first")
        self._env.step(a.clamp(-1.0, 1.0).numpy())
        self._t += 1
        info = {"task": self.task.name}
        if not bool(torch.isfinite(torch.from_numpy(self.data.qpos)).all()):
            info["unstable"], success, terminated = True, False, True
        else:
            success = terminated = self.success()
        info["success"] = info["is_success"] = success
        truncated = not terminated and self._t >= self.max_steps
        return self._obs(), float(success), terminated, truncated, info

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None
        if getattr(self, "_env", None) is not None:
            self._env.close()
            self._env = None

    # ---------------------------------------------------------------- observations
    def _obs(self) -> Observation:
        obs = Observation(self, torch.from_numpy(self.data.qpos).clone() if self.cameras else None)
        obs.update(proprio=self.proprio(), instruction=self.task.instruction)
        if not self.cameras:
            obs["rgb"] = torch.empty((0, self.image_size, self.image_size, 3), dtype=torch.uint8)
        return obs

    def _render(self, qpos: torch.Tensor) -> torch.Tensor:
        """(V, H, W, 3) uint8 upright frames of the state with joint positions qpos (rendering needs positions)."""
        if self.renderer is None:
            raise ValueError("the frames of an observation cannot be rendered after its env was closed")
        m, v = self.model, self._view
        v.qpos[:] = qpos.numpy()
        mujoco.mj_kinematics(m, v)
        mujoco.mj_comPos(m, v)
        mujoco.mj_camlight(m, v)
        rgb = torch.empty((len(self.cameras), self.image_size, self.image_size, 3), dtype=torch.uint8)
        for i, cam in enumerate(self.cameras):
            self.renderer.update_scene(v, camera=CAMERAS[cam], scene_option=self.scene_option)
            self.renderer.render(out=rgb[i].numpy())
        return rgb

    @property
    def label_cameras(self) -> list:
        """The views' cameras as robosuite's model names them (what privileged labels are rendered and posed by)."""
        return [CAMERAS[c] for c in self.cameras]

    def label_groups(self) -> list:
        """[(phrase, geom ids)] for every movable object and fixture of the scene, and the gripper. An object gets
        the instruction's phrase of it, as LiberoTask.objects words it ("akita_black_bowl_2" -> "black bowl", the
        distractor twin, as sim.py's two red cubes; "ramekin"), and its LIBERO category where the instruction names
        it by no word or only by part of a task object's phrase ("white_bowl_1" -> "white bowl", not "bowl" of the
        task's "black bowl")."""
        raw = self._raw
        task_words = {w for o in self.task.objects for w in o.split()}
        groups = []
        for name in list(raw.objects_dict) + list(raw.fixtures_dict):
            phrase = _phrase(name, self.task.instruction, list(raw.obj_body_id))
            if phrase not in self.task.objects and task_words & set(phrase.split()):
                phrase = re.sub(r"_\d+$", "", name).replace("_", " ")
            body = raw.obj_body_id[name]
            groups.append((phrase, [g for g, b in enumerate(self._geom_body) if self._under(b, body)]))
        return groups + [("gripper", [g for g, b in enumerate(self._geom_body) if b in self._gripper_bodies])]

    def _tool(self) -> tuple:
        d = self.data
        return (torch.from_numpy(d.site_xpos[self._site]).clone(),
                torch.from_numpy(d.site_xmat[self._site]).clone().view(3, 3))

    def proprio(self) -> torch.Tensor:
        """(PROPRIO_DIM,) = tool xyz (3), rotation columns 0-1 (6), gripper opening m (1), 7 arm joints."""
        p, R = self._tool()
        q = torch.from_numpy(self.data.qpos)
        grip = q[self._fingers[0]] - q[self._fingers[1]]      # the Panda's fingers move +/- from the centre
        return torch.cat([p, R[:, 0], R[:, 1], grip.view(1), q[self._arm]]).float()

    def robomimic_record(self) -> dict:
        """What a step of LIBERO's demonstration files holds beyond the proprio: "states", robosuite's flattened
        MuJoCo state (time, qpos, qvel; float64), and "gripper_states", the two finger joints (sim.record_episode's
        extra, ssi.write_hdf5's input)."""
        d = self.data
        return {"states": torch.cat([torch.tensor([d.time], dtype=torch.float64), torch.from_numpy(d.qpos),
                                     torch.from_numpy(d.qvel)]),
                "gripper_states": torch.from_numpy(d.qpos[self._fingers]).clone()}

    def model_xml(self) -> str:
        """The scene's MJCF (a demonstration file's model_file: a fresh placement rebuilds the model)."""
        return self._raw.sim.model.get_xml()

    def state(self) -> torch.Tensor:
        """(STATE_DIM,) privileged state: each movable object's body position and rotation columns 0-1 in LIBERO's
        object order, zero-padded to STATE_OBJECTS objects."""
        out = torch.zeros(STATE_DIM, dtype=torch.float64)
        for i, name in enumerate(self.movable):
            p, R = self._pose(name)
            out[9 * i:9 * i + 9] = torch.cat([p, R[:, 0], R[:, 1]])
        return out.float()

    def object_positions(self) -> dict:
        """LIBERO object and fixture name (as its goal predicates name them) -> body position (3,) float64."""
        return {n: self._pose(n)[0] for n in self._raw.obj_body_id}

    def success(self) -> bool:
        """LIBERO's goal check: every goal predicate of the task's BDDL file holds."""
        return bool(self._env.check_success())

    # ---------------------------------------------------------------- geometry (privileged)
    def _pose(self, name: str) -> tuple:
        b = self._raw.obj_body_id[name]
        return (torch.from_numpy(self.data.xpos[b]).clone(), torch.from_numpy(self.data.xmat[b]).clone().view(3, 3))

    def _under(self, b: int, root: int) -> bool:
        """Body b is root or one of its descendants."""
        while b not in (0, root):
            b = self._parent[b]
        return b == root

    def _box(self, name: str) -> tuple:
        """The object's collision geoms' bounding box in its body frame: (lo (3,), hi (3,)), measured once."""
        if name not in self._boxes:
            m, d = self.model, self.data
            root = self._raw.obj_body_id[name]
            p, R = self._pose(name)
            signs = torch.tensor([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=torch.float64)
            pts = []
            for g in range(m.ngeom):
                if (m.geom_contype[g] or m.geom_conaffinity[g]) and self._under(self._geom_body[g], root):
                    aabb = torch.from_numpy(m.geom_aabb[g]).double()
                    corners = aabb[:3] + signs * aabb[3:]
                    gp = torch.from_numpy(d.geom_xpos[g]).double()
                    gR = torch.from_numpy(d.geom_xmat[g]).double().view(3, 3)
                    pts.append((gp + corners @ gR.T - p) @ R)
            pts = torch.cat(pts)
            self._boxes[name] = (pts.min(0).values, pts.max(0).values)
        return self._boxes[name]

    def _extent(self, name: str) -> tuple:
        """World axis-aligned bounds of the object's box now: (lo (3,), hi (3,))."""
        lo, hi = self._box(name)
        p, R = self._pose(name)
        signs = torch.tensor([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=torch.float64)
        pts = p + (lo + signs * (hi - lo)) @ R.T
        return pts.min(0).values, pts.max(0).values

    def _floor_below(self, x: float, y: float, z: float, skip: int) -> float:
        """Height of the highest surface under (x, y) below z, ignoring the robot and the bodies of object root
        `skip` (a MuJoCo ray cast down; the table's height when nothing else is there)."""
        m, d = self.model, self.data
        start = torch.tensor([x, y, z], dtype=torch.float64)
        down, gid = torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64), torch.zeros(1, dtype=torch.int32)
        for _ in range(8):
            dist = mujoco.mj_ray(m, d, start.numpy(), down.numpy(), None, 1, -1, gid.numpy())
            if dist < 0:
                return -math.inf
            hit = float(start[2]) - dist
            body = self._geom_body[int(gid[0])]
            if body not in self._robot_bodies and int(m.body_rootid[body]) != skip:
                return hit
            start[2] = hit - 1e-3
        return -math.inf

    # ---------------------------------------------------------------- scripted expert
    def _plan(self) -> list:
        """The expert's ops for the task's goal predicates: drawers opened and stoves turned on first (and a closed
        drawer that something must go "in" opened), then one pick-and-place per "on"/"in". A predicate with no
        script gives no plan, and the expert holds still: closing (libero_10's bottom drawer, low beside the arm's
        base, which its forearm hits; its microwave's hinged door)."""
        goal = self.task.goal
        if not all(self._scripted(g) for g in goal):
            return []
        first = [_Op(g[0], g[1]) for g in goal if g[0] in ("open", "turnon")]
        for g in goal:
            if (g[0] == "in" and self._joint(g[2]) is not None and not self._raw._eval_predicate(["open", g[2]])
                    and all(op.obj != g[2] for op in first)):
                first.append(_Op("open", g[2]))
        return first + [_Op(*g) for g in goal if g[0] in ("on", "in")]

    def _scripted(self, predicate: list) -> bool:
        """The expert has a script for this goal predicate: a pick-and-place, a drawer's slide opened, or a knob
        turned on."""
        kind = predicate[0]
        if kind in ("on", "in"):
            return len(predicate) == 3
        j = self._joint(predicate[1]) if kind in ("open", "turnon") else None
        wanted = mujoco.mjtJoint.mjJNT_SLIDE if kind == "open" else mujoco.mjtJoint.mjJNT_HINGE
        return j is not None and int(self.model.jnt_type[j]) == wanted

    def _holds(self, op: _Op) -> bool:
        """The op's goal predicate holds now."""
        return bool(self._raw._eval_predicate([op.kind, op.obj] + ([op.target] if op.target else [])))

    def _joint(self, name: str) -> int | None:
        """The joint a fixture predicate reads: a region's (a drawer's slide) or a fixture's first; None if none."""
        raw = self._raw
        owner = raw.object_sites_dict.get(name, raw.fixtures_dict.get(name))
        joints = getattr(owner, "joints", None)
        return mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_JOINT, joints[0]) if joints else None

    def _articulation(self, op: _Op) -> tuple:
        """(joint id, world direction that opens / turns on (3,), the geom the gripper takes), chosen once per op:
        the joint moves toward the far end of its range from 0 (LIBERO's drawers open at -0.16 m, its stove is on
        beyond 0.5 rad); a drawer is taken by its handle, the geom of the drawer that stands out furthest, a knob
        by its highest geom."""
        if "joint" not in op.memo:
            m, d = self.model, self.data
            j = self._joint(op.obj)
            lo, hi = m.jnt_range[j].tolist()
            sign = -1.0 if -lo > hi else 1.0
            b = int(m.jnt_bodyid[j])
            axis = sign * torch.from_numpy(d.xmat[b].reshape(3, 3) @ m.jnt_axis[j]).double()
            geoms = [g for g in range(m.ngeom) if self._geom_body[g] == b and (m.geom_contype[g] or m.geom_conaffinity[g])]
            if op.kind == "turnon":
                part = max(geoms, key=lambda g: float(d.geom_xpos[g][2]))
            else:
                part = max(geoms, key=lambda g: float(torch.from_numpy(d.geom_xpos[g]).double() @ axis))
            op.memo.update(joint=j, axis=axis, part=part, far=lo if sign < 0 else hi)
        return op.memo["joint"], op.memo["axis"], op.memo["part"]

    def expert_action(self) -> torch.Tensor:
        """The scripted expert's next action (7,) float32 in the current state (call after reset)."""
        if self._ops is None:
            raise ValueError("expert_action() needs reset() first")
        while self._ops and self._ops[0].phase == len(self.PHASES[self._ops[0].kind]) - 1:
            self._ops.pop(0)
        if not self._ops:
            return self._act(None, None, -1.0).float()
        op = self._ops[0]
        return (self._op_action(op) if op.kind in ("on", "in") else self._fixture_action(op)).float()

    def replan_expert(self) -> None:
        """Restart the expert from the current state: an op whose goal predicate holds is dropped; a held object
        goes on from the lift, anything else from the approach."""
        if self._ops is None:
            raise ValueError("replan_expert() needs reset() first")
        ops = []
        for op in self._plan():
            if self._holds(op):
                continue
            if not ops and op.kind in ("on", "in") and self._held(op.obj):
                op.phase = self.PICK.index("lift")
                op.grasp = (None, self._yaw_now())
            ops.append(op)
        self._ops = ops

    def _held(self, name: str) -> bool:
        """The gripper touches the object."""
        m, d = self.model, self.data
        root, rootid, n = self._raw.obj_body_id[name], m.body_rootid.tolist(), d.ncon
        for g1, g2 in zip(d.contact.geom1[:n].tolist(), d.contact.geom2[:n].tolist()):
            a, b = self._geom_body[g1], self._geom_body[g2]
            if (a in self._gripper_bodies and rootid[b] == root) or (b in self._gripper_bodies and rootid[a] == root):
                return True
        return False

    def _near_yaw(self, yaw: float) -> float:
        """yaw, or the same grasp a half turn on while the hand is turned that way (after opening a drawer, its
        fingers' axis the other way round than at LIBERO's start pose): the shorter turn of the wrist."""
        now = self._tool_yaw()
        far = abs(math.remainder(yaw - now, 2 * math.pi)) > 2 * math.pi / 3
        return yaw + math.pi if far and abs(now) > 2 * math.pi / 3 else yaw

    def _tool_yaw(self) -> float:
        """The tool's turn about world z from the down orientation, in (-pi, pi]."""
        _, R = self._tool()
        Rz = R @ _DOWN.T
        return math.atan2(float(Rz[1, 0]), float(Rz[0, 0]))

    def _yaw_now(self) -> float:
        return _wrap_half(self._tool_yaw())

    def _act(self, target: torch.Tensor | None, yaw: float | None, grip: float, speed: float = 1.0,
             rot: torch.Tensor | None = None) -> torch.Tensor:
        """Proportional action toward a tool position and orientation: rot (3, 3), or pointing down turned by yaw
        (neither: the orientation is left as it is)."""
        a = torch.zeros(7, dtype=torch.float64)
        a[6] = grip
        if rot is None and yaw is not None and target is not None:
            rot = _rot_z(yaw) @ _DOWN
        if target is None and rot is None:
            return a
        p, R = self._tool()
        if target is not None:
            a[:3] = (self.cfg.gain * (target - p)).clamp(-speed, speed)
        if rot is not None:   # the goal orientation is reached in one step (OSC sets goal = now + delta)
            a[3:6] = (_rot_vec(rot @ R.T) / 0.5).clamp(-1.0, 1.0)
        return a

    def _choose_grasp(self, op: _Op) -> tuple:
        """(grasp point offset from the body origin in the object's frame, yaw) for op.obj: across its narrow side
        when it fits the fingers; else on its rim (a bowl), on the side with the most free space above."""
        cfg = self.cfg
        lo, hi = self._box(op.obj)
        p, R = self._pose(op.obj)
        up = int(R[2].abs().argmax())                    # the object axis closest to world z
        side = [k for k in range(3) if k != up]
        size = hi - lo
        narrow = min(side, key=lambda k: float(size[k]))
        centre = (lo + hi) / 2
        top = float(self._extent(op.obj)[1][2])
        height = float(size[up])
        if float(size[narrow]) <= cfg.max_grip:
            axis = R[:, narrow]
            yaw = _wrap_half(math.atan2(float(axis[1]), float(axis[0])) - math.pi / 2)
            world = p + R @ centre
            world[2] = top - min(cfg.grasp_depth, height / 2)
            return (world - p) @ R, yaw
        # rim grasp: candidate points around the rim (in the object's frame, so a tilted bowl works too), the
        # first whose open fingers (4 cm either side of the rim, their outer faces 5.5) reach the grasp height past
        # walls and neighbours (a drawer's, round a bowl in it)
        radius = min(float(size[k]) for k in side) / 2 - cfg.rim_inset
        sign = 1.0 if float(R[2, up]) > 0 else -1.0
        rim = (hi if sign > 0 else lo)[up] - sign * cfg.rim_depth
        skip = self._raw.obj_body_id[op.obj]
        best = None
        for k in range(8):
            th = k * math.pi / 4
            local = centre.clone()
            local[side[0]] += radius * math.cos(th)
            local[side[1]] += radius * math.sin(th)
            local[up] = rim
            point = p + R @ local
            radial = R @ (local - centre)
            radial[2] = 0.0
            radial = radial / radial.norm().clamp_min(1e-9)
            tangent = torch.stack([-radial[1], radial[0], radial[2]])
            wall = max(self._floor_below(*(point + r * radial + t * tangent)[:2].tolist(), top + cfg.approach, skip)
                       for r in (-0.055, -0.045, -0.035, 0.035, 0.045, 0.055) for t in (-0.01, 0.01))
            heading = math.atan2(float(radial[1]), float(radial[0]))
            # free fingers first, then the side nearest +y: the arm reaches it without turning its wrist
            score = (wall > float(point[2]) - 0.005, abs(math.remainder(heading - math.pi / 2, 2 * math.pi)), wall)
            if best is None or score < best[0]:
                best = (score, point, heading)
        _, point, heading = best
        return (point - p) @ R, _wrap_half(heading - math.pi / 2)

    def _target(self, op: _Op) -> tuple:
        """Where the object's body origin must end (x, y), the surface it is released over (z) and the height the
        carried object must clear (the top of the target's object: a basket's rim)."""
        raw = self._raw
        if op.target in raw.object_sites_dict:          # a region: LIBERO tests the origin inside the site's box
            d, m = self.data, self.model
            sid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SITE, op.target)
            pos = torch.from_numpy(d.site_xpos[sid]).clone()
            size = torch.as_tensor(raw.object_sites_dict[op.target].size, dtype=torch.float64)
            half = (torch.from_numpy(d.site_xmat[sid]).clone().view(3, 3) @ size).abs()
            owner = max((n for n in raw.obj_body_id if op.target.startswith(n + "_")), key=len, default=None)
            surface = float(pos[2] - half[2])
            top = float(self._extent(owner)[1][2]) if owner is not None else surface
            return pos[:2], surface, max(top, surface)
        p, _ = self._pose(op.target)
        top = float(self._extent(op.target)[1][2])
        return p[:2], top, top

    def _op_action(self, op: _Op) -> torch.Tensor:
        cfg = self.cfg
        name = self.PICK[op.phase]
        p, _ = self._tool()
        o, R = self._pose(op.obj)
        if name in ("above", "descend") and (op.grasp is None or float((o - op.memo["o"]).norm()) > 0.01):
            # (re)choose while the object still moves: a bowl may slide off its ramekin during the settle steps
            if op.grasp is not None:
                op.phase, op.t, name = 0, 0, "above"
            op.grasp, op.memo["o"] = self._choose_grasp(op), o
        off, yaw = op.grasp[0], self._near_yaw(op.grasp[1])
        nxt = False
        if name in ("above", "descend", "close", "open"):
            a, nxt = self._from_above(name, op.t, o + R @ off, yaw, p)
        elif name in ("lift", "carry", "lower"):
            xy, surface, top = self._target(op)
            lo, _ = self._extent(op.obj)
            bottom = float(lo[2])
            carry = top + cfg.clearance
            if name == "lift":
                if "z" not in op.memo:   # clear the target and whatever the object starts in (drawer walls)
                    op.memo["z"] = float(p[2]) + max(cfg.lift, carry - bottom + 0.02)
                    op.memo["z0"] = float(o[2])
                g = p.clone()
                g[2] = op.memo["z"]
                nxt = float(p[2]) > op.memo["z"] - 0.01
                if (nxt or op.t + 1 >= cfg.phase_steps) and float(o[2]) - op.memo["z0"] < cfg.lift / 2:
                    # the object stayed behind: open and grasp again from the (re)chosen rim point
                    op.memo["tries"] = op.memo.get("tries", 0) + 1
                    if op.memo["tries"] <= cfg.retries:
                        op.phase, op.t, op.grasp = 0, 0, None
                        for k in ("z", "z0"):
                            op.memo.pop(k)
                        return self._act(None, None, -1.0).float()
            else:
                g = torch.cat([xy + (p[:2] - o[:2]), p[2:]])
                if name == "carry":
                    g[2] = op.memo.get("z", float(p[2]))
                    nxt = float((g[:2] - p[:2]).norm()) < 0.01
                else:
                    g[2] = float(p[2]) + (surface + cfg.place_gap - bottom)
                    # released at the height, or once the object rests on something (3 steps without sinking)
                    still = op.memo.get("still", 0) + 1 if abs(float(p[2]) - op.memo.get("pz", 0.0)) < 1e-3 else 0
                    op.memo["still"], op.memo["pz"] = still, float(p[2])
                    nxt = bottom < surface + cfg.place_gap + 0.005 or still >= 3
            a = self._act(g, yaw, 1.0, 1.0 if name != "lower" else 0.5)
        elif name == "retreat":
            a, nxt = self._retreat(op, p)
        else:
            a = self._act(None, None, -1.0)
        op.t += 1
        if nxt or op.t >= cfg.phase_steps:
            op.phase, op.t = op.phase + 1, 0
        return a

    def _fixture_action(self, op: _Op) -> torch.Tensor:
        """A drawer opened by its handle (the gripper level, facing the drawer, fingers closing vertically on the
        handle, pulled out to the end of the slide: from above, the drawer over it blocks the open fingers), or a
        stove's knob grasped from above and turned."""
        cfg = self.cfg
        name = self.PHASES[op.kind][op.phase]
        j, out, part = self._articulation(op)
        p, _ = self._tool()
        h = torch.from_numpy(self.data.geom_xpos[part]).clone()
        q = float(self.data.qpos[self.model.jnt_qposadr[j]])
        if op.kind == "open" and "face" not in op.memo:
            op.memo["face"] = self._facing(-out)
        face = op.memo.get("face")
        nxt = False
        if op.kind == "open":
            if name in ("front", "reach"):
                g = h + out * (cfg.approach if name == "front" else 0.0)
                a = self._act(g, None, -1.0, 1.0 if name == "front" else cfg.descend_speed, rot=face)
                err = float(_rot_vec(face @ self._tool()[1].T).norm())
                nxt = float((g - p).norm()) < (0.01 if name == "front" else cfg.tol) and err < 0.1
            elif name in ("close", "open"):
                a, nxt = self._grip(name, op.t, rot=face)
            elif name == "retreat":   # up, still level: turning down beside the opened drawer would hit it
                a, nxt = self._retreat(op, p)
            elif name == "turn":      # then down, a quarter turn about the fingers' axis (no twist of the wrist)
                level = face[:, 1]
                down = _rot_z(math.atan2(float(level[1]), float(level[0]))) @ _DOWN
                a = self._act(None, None, -1.0, rot=down)
                nxt = float(_rot_vec(down @ self._tool()[1].T).norm()) < 0.1
            else:   # pull to the slide's end (a little past it: the fingers give), or back off
                if name not in op.memo:
                    op.memo[name] = p + out * (abs(op.memo["far"] - q) + 0.02 if name == "pull" else cfg.back)
                g = op.memo[name]
                a = self._act(g, None, 1.0 if name == "pull" else -1.0, 0.5, rot=face)
                nxt = abs(op.memo["far"] - q) < 0.005 if name == "pull" else float((g - p).norm()) < 0.01
        else:   # turnon: grasp the knob across its narrow side and twist it about its (vertical) hinge
            if op.grasp is None:
                R = torch.from_numpy(self.data.geom_xmat[part].reshape(3, 3)).double()
                half = torch.from_numpy(self.model.geom_aabb[part][3:]).double()
                level = [k for k in range(3) if abs(float(R[2, k])) < 0.7]
                narrow = R[:, min(level, key=lambda k: float(half[k]))]
                op.grasp = (None, _wrap_half(math.atan2(float(narrow[1]), float(narrow[0])) - math.pi / 2))
            yaw = op.grasp[1]
            if name in ("above", "descend", "close", "open"):
                a, nxt = self._from_above(name, op.t, h, yaw, p)
            elif name == "twist":
                if name not in op.memo:
                    op.memo[name] = p
                turn = math.copysign(min(cfg.twist, cfg.twist * (op.t + 1) / cfg.twist_steps), float(out[2]))
                a = self._act(op.memo[name], yaw + turn, 1.0)
                nxt = op.t + 1 >= cfg.twist_steps and self._holds(op)
            else:
                a, nxt = self._retreat(op, p)
        op.t += 1
        if nxt or op.t >= cfg.phase_steps:
            op.phase, op.t = op.phase + 1, 0
        return a

    def _from_above(self, name: str, t: int, g: torch.Tensor, yaw: float, p: torch.Tensor) -> tuple:
        """The phases a pick and a knob share, pointing down turned by yaw: hover above the grasp point g (3,),
        descend onto it, close, open: (action, phase over)."""
        cfg = self.cfg
        if name in ("above", "descend"):
            if name == "above":
                g = g.clone()
                g[2] += cfg.approach
            a = self._act(g, yaw, -1.0, 1.0 if name == "above" else cfg.descend_speed)
            return a, float((g - p).norm()) < (0.01 if name == "above" else cfg.tol)
        return self._grip(name, t)

    def _grip(self, name: str, t: int, rot: torch.Tensor | None = None) -> tuple:
        """Close or open the fingers in place for the configured number of steps, holding rot (3, 3) if given:
        (action, phase over)."""
        a = self._act(None, None, 1.0 if name == "close" else -1.0, rot=rot)
        return a, t + 1 >= (self.cfg.close_steps if name == "close" else self.cfg.open_steps)

    def _retreat(self, op: _Op, p: torch.Tensor) -> tuple:
        """Open, straight up: (action, reached)."""
        if "rz" not in op.memo:
            op.memo["rz"] = float(p[2]) + 0.08
        g = p.clone()
        g[2] = op.memo["rz"]
        return self._act(g, None, -1.0), float(p[2]) > op.memo["rz"] - 0.01

    @staticmethod
    def _facing(direction: torch.Tensor) -> torch.Tensor:
        """The grip site's rotation pointing along a horizontal direction, its fingers closing vertically (its x
        axis up: of the two such poses, the one whose fingers held LIBERO's drawer handles)."""
        z = direction.double().clone()
        z[2] = 0.0
        z = z / z.norm()
        x = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
        return torch.stack([x, torch.linalg.cross(z, x), z], 1)


def make_env(suite: str, task, robot: str = "panda", image_size: int = 128, seed: int = 0, render: bool = True,
             cameras: list = None, max_steps: int = None, cfg: LiberoConfig = CFG) -> LiberoEnv:
    """An environment for tasks(suite)[task] (index, slug or LIBERO's task name); render=False skips the cameras."""
    suite = _suite_name(suite)
    ts = tasks(suite)
    names = [t.name for t in ts]
    if isinstance(task, int) and not isinstance(task, bool) and 0 <= task < len(ts):
        t = ts[task]
    elif task in names:
        t = ts[names.index(task)]
    elif task in [t.libero_name for t in ts]:
        t = ts[[t.libero_name for t in ts].index(task)]
    else:
        raise _bad(f"{suite} task", task, [f"0-{len(ts) - 1}"] + names)
    if robot not in ROBOTS:
        raise _bad("robot", robot, ROBOTS)
    cameras = list(cfg.cameras if cameras is None else cameras)
    for c in cameras:
        if c not in CAMERAS:
            raise _bad("camera", c, list(CAMERAS))
    if not isinstance(image_size, int) or not 16 <= image_size <= 1024:
        raise ValueError(f"image_size must be an int in 16..1024, got {image_size!r}")
    return LiberoEnv(suite, t, robot, image_size, seed, render and bool(cameras), cameras,
                     max_steps or cfg.max_steps, cfg)


def expert_stats(suite: str, tasks=None, episodes: int = 5, init_states: bool = False, max_steps: int = None,
                 verbose: bool = False) -> dict:
    """task name -> {"success": rate, "mean_steps", "max_steps"} of the scripted expert, physics only. Episode k
    starts from a fresh placement reset(seed=k) (as demonstrations are collected), or from LIBERO's init state k."""
    out = {}
    for i in (range(len(_suite_tasks(suite))) if tasks is None else tasks):
        t0 = time.perf_counter()
        env = make_env(suite, i, render=False, max_steps=max_steps)
        wins, lens = 0, []
        for k in range(episodes):
            env.reset(options={"init_state": k}) if init_states else env.reset(seed=k)
            while True:
                _, _, terminated, truncated, info = env.step(env.expert_action())
                if terminated or truncated:
                    break
            wins += bool(info["success"])
            lens.append(env._t)
        env.close()
        out[env.task.name] = {"success": wins / episodes, "mean_steps": sum(lens) / episodes, "max_steps": max(lens)}
        if verbose:
            print(f"{suite} {i} {env.task.name}: {out[env.task.name]} ({time.perf_counter() - t0:.0f} s)", flush=True)
    return out


if __name__ == "__main__":
    import argparse
    import json
    ap = argparse.ArgumentParser(description="the scripted expert's success per task (physics only)")
    ap.add_argument("suite")
    ap.add_argument("--tasks", type=int, nargs="*")
    ap.add_argument("--episodes", type=int, default=5)
    ap.add_argument("--init-states", action="store_true", help="episode k from LIBERO's init state k")
    args = ap.parse_args()
    res = expert_stats(args.suite, args.tasks, args.episodes, args.init_states, verbose=True)
    print(json.dumps({"suite": args.suite, "init_states": args.init_states, "episodes": args.episodes,
                      "mean": sum(r["success"] for r in res.values()) / len(res), "tasks": res}))
