"""SSI-Policy — the one entry point: the Perception Composer, the training and evaluation loops, the CLI.

Implements the whole method of "Learning Structured Scene Interfaces for Vision-Language Robotic Manipulation":
the Perception Composer turns RGB + language into the Structured Scene Interface (SSI) — depth features (MDE,
depth.py), a layout map from language-grounded boxes (LGOL, layout.py) and predicted point tracks (ICMP,
motion.py) — and the Diffusion Action Planner (planner.py) maps SSI + RGB + proprio to an action chunk, rolled out
in the MuJoCo tabletop of sim.py or on the real LIBERO benchmark (libero_env.py, optional; its suites run every
variant but the oracle, the perception learning from labels of LIBERO's renderer; dp also on LIBERO's HDF5
demonstration files, read and written as they are: read_hdf5, write_hdf5). This is the only module that imports the
others.

Sub-commands (``python ssi.py <cmd> --help`` for every flag):
    collect   record scripted-expert demonstrations          python ssi.py collect --suite spatial --episodes 50
              (--format hdf5 on a LIBERO suite: LIBERO's files; train --hdf5 DIR trains on them, or on LIBERO's own)
    train     the main job: collect, depth, layout, motion, planner   python ssi.py train
    eval      roll a trained run out on unseen seeds          python ssi.py eval --run runs/spatial-ssi-0
    protocol  the paper's protocol: variants × seeds, train + eval, results/*.json
    table     the results table from results/*.json           python ssi.py table
    compare   two planners on the same initial states        python ssi.py compare runs/a runs/b
    bench     speed of every module and one chunk end to end  python ssi.py bench
    tracks    Lucas–Kanade point tracks for any video         python ssi.py tracks --video clip.mp4 --out t.pt
    show      each embodiment's frame with a run's SSI drawn  python ssi.py show --run R --out embodiments.png

Library use:
    tokens, mask = text_features(["pick up the red cube and place it on the plate"])   # (1, L, 64), (1, L)
    targets = target_actions(ep["actions"], ep["proprio"])   # (T, 7): the tool positions the deltas commanded
"""
from __future__ import annotations

import argparse
import fcntl
import functools
import hashlib
import json
import math
import os
import platform
import re
import subprocess
import sys
import time
from dataclasses import asdict, dataclass

import torch

import depth
import layout
import motion
import planner
import sim

# The planner's inputs per variant (paper Table I and the ablations); "uniform" is the full model whose ICMP query
# points are all uniform (no hybrid sampling). Three rungs of a ceiling ladder sit above them: "oracle" is the full
# model on an SSI built from the simulator's privileged labels (OracleComposer: true depth, one channel, the true
# boxes and exact tracks; the ceiling of the interface itself), "state" reads the privileged object state and no
# image (the ceiling of perfect perception), and "replay" trains nothing: it replays each demonstration's recorded
# actions from that demonstration's own initial state (what the simulator's determinism allows), its planner config
# unused. The state planner also trains under bf16 autocast (planner.train_step): without image CNNs its step is
# the U-Net's matrix products, 1.27× faster in bf16 on this CPU at the same success (README); the cpu preset's image
# variants gain only 6–13%, so they stay float32. The state planner's normaliser floors each state and proprio
# dimension's span at 0.2 (planner.DAP.set_normalizer), or an object's near-constant rotation entries are scaled ×10⁴,
# and scales object positions by their spread over one task's first states, averaged over the tasks, at least 2 cm
# (DAP.fit_state_to_starts, PlannerConfig.start_fit; its grasps then follow the objects, README); the image planners
# keep plain min-max, which did better on dp.
VARIANT_INPUTS = {**planner.VARIANTS, "uniform": planner.VARIANTS["ssi"],
                  "oracle": {**planner.VARIANTS["ssi"], "depth_channels": 1},
                  "state": dict(use_rgb=False, use_depth=False, use_layout=False, use_tracks=False,
                                state_dim=sim.STATE_DIM, bf16=True, obs_min_span=0.2, start_span=0.02),
                  "replay": planner.VARIANTS["dp"]}
VARIANTS = tuple(VARIANT_INPUTS)
PRESETS = ("cpu", "paper")
# Demonstration seeds live in [0, EVAL_SEED_BASE); evaluation seeds start at EVAL_SEED_BASE, so no rollout ever
# starts from a layout seen in training (LIBERO evaluates on fixed initial states disjoint from the demos).
EVAL_SEED_BASE = 1_000_000_000
DEMO_SEED_STRIDE = 10_000         # episodes per task and seed


def demo_seed(task: int, i: int, seed: int = 0) -> int:
    if not (0 <= i < DEMO_SEED_STRIDE and 0 <= task < 100 and 0 <= seed < 1000):
        raise ValueError(f"episode {i}, task {task}, seed {seed}: valid are episode < {DEMO_SEED_STRIDE}, "
                         f"task < 100, seed < 1000")
    return (seed * 100 + task) * DEMO_SEED_STRIDE + i


def eval_seed(task: int, i: int, seed: int = 0) -> int:
    return EVAL_SEED_BASE + demo_seed(task, i, seed)


# Suites: the home simulator's (sim.py) and the real LIBERO benchmark's (libero_env.py, sim.py's env interface).
# libero_env is imported only where a LIBERO suite is used, and LIBERO only by libero_env, so the home suites need
# neither. LIBERO's demonstrations start from seeded placements, its evaluations from its fixed initial states.

def suite_names() -> list[str]:
    """The suites collect, train and protocol take (LIBERO's names are libero_env constants: no LIBERO needed)."""
    import libero_env
    return list(sim.SUITES) + list(libero_env.SUITES)


def on_libero(suite: str) -> bool:
    return suite not in sim.SUITES


def home_suite(suite: str) -> str | None:
    """The home suite whose perception step budgets serve `suite`: itself, or the one a LIBERO suite stands for
    (libero_spatial -> spatial, libero_10 -> long; libero_env.ALIASES); None for any other."""
    if not on_libero(suite):
        return suite
    import libero_env
    return {v: k for k, v in libero_env.ALIASES.items()}.get(suite)


def env_module(suite: str):
    """The module whose make_env, CFG, STATE_DIM and tasks serve `suite`: sim, or libero_env."""
    if not on_libero(suite):
        return sim
    import libero_env
    return libero_env


def suite_tasks(suite: str) -> list:
    """The suite's tasks (.name, .instruction, .objects, .plan), in order."""
    if not on_libero(suite):
        return sim.SUITES[suite]
    try:
        return env_module(suite).tasks(suite)
    except ImportError as e:   # running a LIBERO suite without LIBERO installed is bad input: one line
        raise ValueError(str(e)) from None


# ---------------------------------------------------------------------------------------------------------------
# Language: a deterministic, parameter-free featuriser (no vocabulary file, no download, any word accepted).
# Every module learns its own projection of these frozen tokens, as the paper's modules do of BERT's.

TEXT_DIM = 64
MAX_WORDS = 24


@functools.lru_cache(maxsize=4096)
def _word_vector(word: str, dim: int) -> torch.Tensor:
    seed = int.from_bytes(hashlib.sha256(word.encode()).digest()[:8], "little") & (2 ** 63 - 1)
    return torch.randn(dim, generator=torch.Generator().manual_seed(seed)) / math.sqrt(dim)


def _positions(n: int, dim: int) -> torch.Tensor:
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    freq = torch.exp(-math.log(100.0) * torch.arange(0, dim, 2, dtype=torch.float32) / dim)
    pe = torch.zeros(n, dim)
    pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
    return 0.1 * pe  # small: word identity must dominate, order only disambiguates ("cube on plate" vs "plate on cube")


def text_features(texts: list[str], dim: int = TEXT_DIM, max_words: int = MAX_WORDS,
                  backend: str = "hash") -> tuple[torch.Tensor, torch.Tensor]:
    """Instructions or phrases → frozen tokens (B, L, dim) float32 and mask (B, L) bool (True = real token).

    backend "hash": hashed word vectors + sinusoidal positions. backend "bert:<local path>": BERT's last hidden
    states through transformers (optional), linearly folded to `dim` by a fixed random projection.
    """
    if not texts or any(not t.strip() for t in texts):
        raise ValueError(f"text_features needs non-empty strings, got {texts!r}")
    if backend.startswith("bert:"):
        return _bert_features(texts, backend[5:], dim)
    if backend != "hash":
        raise ValueError(f"unknown text backend {backend!r}; valid: 'hash', 'bert:<local path>'")
    words = [t.lower().replace(",", " ").replace(".", " ").split()[:max_words] for t in texts]
    n = max(len(w) for w in words)
    tokens, mask = torch.zeros(len(texts), n, dim), torch.zeros(len(texts), n, dtype=torch.bool)
    pe = _positions(n, dim)
    for b, ws in enumerate(words):
        for i, w in enumerate(ws):
            tokens[b, i] = _word_vector(w, dim) + pe[i]
        mask[b, :len(ws)] = True
    return tokens, mask


@functools.lru_cache(maxsize=256)
def instruction_vector(text: str, backend: str = "hash") -> torch.Tensor:
    """The planner's view of an instruction: the mean of its frozen word tokens, (TEXT_DIM,)."""
    tok, msk = text_features([text], backend=backend)
    return (tok[0] * msk[0, :, None]).sum(0) / msk[0].sum()


def _bert_features(texts: list[str], path: str, dim: int) -> tuple[torch.Tensor, torch.Tensor]:
    from transformers import AutoModel, AutoTokenizer  # optional: only for users who have a local BERT
    tok, bert = AutoTokenizer.from_pretrained(path), AutoModel.from_pretrained(path).eval()
    enc = tok(texts, padding=True, truncation=True, max_length=25, return_tensors="pt")
    with torch.no_grad():
        h = bert(**enc).last_hidden_state
    proj = torch.randn(h.shape[-1], dim, generator=torch.Generator().manual_seed(0)) / math.sqrt(h.shape[-1])
    return h @ proj, enc["attention_mask"].bool()


# ---------------------------------------------------------------------------------------------------------------
# The run's configuration. config.json holds this plus every module's config, the variant and the git commit.

STAGES = ("all", "collect", "depth", "layout", "motion", "planner")
# LGOL and ICMP training steps per suite, the fewest that meet their held-out targets (boxes: recall ≥ 0.95 at
# precision ≥ 0.9; tracks: error ≤ half that of points that stay still): the long suite's videos are ~1.5x as long
# (two objects move in turn) and both its modules need twice the others' steps. Spatial's tracks meet theirs at
# 3,500 steps (held-out ADE 2.97 px against 6.57 for still points), and the default run spends the time saved on
# planner steps, which buy more success there (README, the ceiling ladder); goal and object are not checked below 7,000
LAYOUT_STEPS = {"spatial": 750, "goal": 750, "object": 750, "long": 1500}
MOTION_STEPS = {"spatial": 3500, "goal": 7000, "object": 7000, "long": 14000}


@dataclass
class TrainConfig:
    suite: str = "spatial"
    robot: str = "panda"
    tasks: int | None = None        # first N tasks of the suite (None: all ten)
    demos: int = 10                 # demonstrations per task for the planner (the paper's 10-demo setting)
    videos: int = 10                # action-free labelled videos per task that depth / layout / motion learn from
                                    # (ATM uses 45 of 50: 10 leaves the planner most of the default run's 45 minutes)
    video_robots: str = ""          # whose videos those are: embodiments, comma-separated, sharing `videos` evenly
                                    # (the paper's cross-embodiment protocol); "" = the target robot's own
    held_out: int = 2               # target-robot videos per task kept out of perception training, for its figures
    variant: str = "ssi"
    preset: str = "cpu"
    seed: int = 0
    steps: int = 5000               # planner optimisation steps, batch 64
    batch: int = 64
    depth_steps: int = 500
    layout_steps: int | None = None # None: the suite's LAYOUT_STEPS, where held-out recall / precision of named
                                    # objects reach 0.95 / 0.9
    motion_steps: int | None = None # None: the suite's MOTION_STEPS, where held-out track error falls to half that
                                    # of points that stay still
    perception_batch: int = 32
    frame_stride: int = 4           # perception trains on every 4th frame: neighbours are near-duplicates
    motion_stride: int = 2          # track windows start every 2nd frame
    motion_size: int = 64           # motion training frames are kept at this size (the cpu model's input)
    boxes_per_phrase: int = 4       # LGOL boxes kept per phrase (a suite has at most two identical objects)
    proprio: str = "all"            # which proprio the planner reads (PROPRIO_READ): all 17 numbers, the gripper
                                    # opening alone, or none
    actions: str = "target"         # what the planner predicts: "target" = the tool positions the demonstrations
                                    # commanded, turned back into a delta from the measured pose as each is executed
                                    # (Diffusion Policy's position control, which it found better than velocity
                                    # control, and so it is here); "delta" = the recorded OSC delta actions (LIBERO's);
                                    # "relative" = the targets minus the tool position the plan observed (UMI's)
    shift: float = 4 / 128          # planner augmentation: ±4 px at 128², the same on RGB, D, B and T
    state_shift: float = 0.0        # the state variant's augmentation: the scene and the tool translated together
                                    # by up to ± this many metres in x and y (objects, tool position, targets)
    sampler: str = "ddpm16"         # rollouts sample with stochastic DDPM over 16 of the 100 steps: on the same
                                    # weights it beat deterministic DDIM-16 (the paper's robot setting) by 20–30
                                    # points, and matched DDPM-100 (its simulation setting) at a sixth of the time
    checkpoint_every: int = 500
    curve_every: int = 0            # every N planner steps (0 = never) the EMA weights roll out on curve_episodes
    curve_episodes: int = 4         # fixed held-out initial states per task (CURVE_SEED), as Diffusion Policy
                                    # evaluates its checkpoints: success.png shows whether a planner still learns
    text_backend: str = "hash"

    def __post_init__(self):
        if self.layout_steps is None:
            self.layout_steps = LAYOUT_STEPS.get(home_suite(self.suite))
        if self.motion_steps is None:
            self.motion_steps = MOTION_STEPS.get(home_suite(self.suite))


def preset_planner(preset: str, **overrides) -> planner.PlannerConfig:
    return (planner.PlannerConfig.paper if preset == "paper" else planner.PlannerConfig.cpu)(**overrides)


def module_configs(tc: TrainConfig) -> dict:
    paper = tc.preset == "paper"
    dcfg = depth.DepthConfig.paper() if paper else depth.DepthConfig.cpu()
    lcfg = layout.LayoutConfig.paper() if paper else layout.LayoutConfig.cpu()
    mcfg = motion.MotionConfig.paper() if paper else motion.MotionConfig.cpu()
    inputs = VARIANT_INPUTS[tc.variant]
    if inputs.get("state_dim"):   # the privileged state is its simulator's (sim.py 55 numbers, LIBERO 108)
        inputs = {**inputs, "state_dim": env_module(tc.suite).STATE_DIM}
    pcfg = preset_planner(tc.preset, **{"proprio_dim": len(range(sim.PROPRIO_DIM)[PROPRIO_READ[tc.proprio]]),
                                        "depth_channels": dcfg.feat_dim,
                                        "text_dim": TEXT_DIM, **inputs})
    return {"depth": dcfg, "layout": lcfg, "motion": mcfg, "planner": pcfg}


def save_config(run: str, tc: TrainConfig, cfgs: dict, resume: bool = False) -> None:
    path, commit = os.path.join(run, "config.json"), git_commit()
    doc = {"train": asdict(tc), **{k: asdict(v) for k, v in cfgs.items()}, "commit": commit}
    if resume:
        # a run continued at a later commit keeps the commit it started at and lists the commits it was continued
        # at, so a run trained across commits says so
        with open(path) as f:
            old = json.load(f)
        doc["commit"] = old.get("commit", "nogit")
        doc["resumed_at"] = old.get("resumed_at", []) + [commit]
    atomic_write_text(json.dumps(doc, indent=1) + "\n", path)


def load_config(run: str) -> tuple[TrainConfig, dict]:
    path = os.path.join(run, "config.json")
    if not os.path.exists(path):
        raise ValueError(f"run {run!r} has no config.json (not a run folder; train one with python ssi.py train)")
    try:
        with open(path) as f:
            doc = json.load(f)
        tc = TrainConfig(**doc["train"])
        return tc, {"depth": depth.DepthConfig(**doc["depth"]), "layout": layout.LayoutConfig(**doc["layout"]),
                    "motion": motion.MotionConfig(**doc["motion"]), "planner": planner.PlannerConfig(**doc["planner"])}
    except (KeyError, TypeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path} is not a config this version can read ({type(e).__name__}: {e})") from None


def save_module(model: torch.nn.Module, cfg, path: str) -> None:
    atomic_save({"config": asdict(cfg), "state_dict": model.state_dict()}, path)


def load_module(cls, cfg, path: str) -> torch.nn.Module:
    """Rebuilds `cls(cfg)` from a weights file, refusing a file whose stored config differs from the run's."""
    blob = load_file(path, "weights")
    if not isinstance(blob, dict) or "state_dict" not in blob or "config" not in blob:
        raise ValueError(f"{path} is not an SSI-Policy weights file (no config/state_dict)")
    mine = json.loads(json.dumps(asdict(cfg)))
    if blob["config"] != mine and json.loads(json.dumps(blob["config"])) != mine:
        diff = [k for k in mine if json.loads(json.dumps(blob["config"].get(k))) != mine[k]]
        raise ValueError(f"{path} was trained with another {cls.__name__} config (differs in {diff})")
    model = cls(cfg)
    model.load_state_dict(blob["state_dict"])
    return model.eval()


def reads_ssi(pcfg) -> bool:
    """False for a planner of RGB and proprio only (dp): it needs no perception module at all."""
    return pcfg.use_depth or pcfg.use_layout or pcfg.use_tracks


def learns_perception(tc: TrainConfig) -> bool:
    """Whether the variant's SSI comes from the trained MDE, LGOL and ICMP (False: none, or the oracle's labels)."""
    return tc.variant != "oracle" and reads_ssi(module_configs(tc)["planner"])


def needs_labels(tc: TrainConfig) -> bool:
    """Whether a run's episodes must hold privileged labels: always at home, where they are cheap; on LIBERO, whose
    label renders cost a third of a step, only for a variant that learns perception."""
    return not on_libero(tc.suite) or learns_perception(tc)


def reads_images(pcfg) -> bool:
    """False for the state ceiling: its rollouts need no camera at all."""
    return pcfg.use_rgb or reads_ssi(pcfg)


def sampling_of(variant: str) -> str:
    return "uniform" if variant == "uniform" else "hybrid"


# ---------------------------------------------------------------------------------------------------------------
# The action representation: the recorded OSC deltas, the tool positions they commanded, or those positions relative
# to the tool's position when the chunk was planned (UMI's relative trajectory). Absolute targets ask the U-Net to
# carry the current position into its output through FiLM; where it does so badly, a replan restarts its chunk from
# the wrong place (above the plate, from the carry height again). A relative chunk starts at zero by construction
# and spends the normalised range on a chunk's reach instead of the workspace, but the planner must then compute
# the object-to-tool offset that an absolute grasp target reads off the state directly.

ACTIONS = ("delta", "target", "relative")

# What of the proprio (tool xyz, rotation columns 0-1, gripper opening, joints; sim.py and libero_env alike) the
# planner reads. The tool pose and joints say where the arm is, which the images, and an SSI's tracks, also show: a
# planner fitted to 10 demonstrations that reads them exactly may key its plan to them rather than to the scene. The
# gripper opening says whether a grasp has closed. The actions' own conversions (target, relative) always read the
# whole proprio.

PROPRIO_READ = {"all": slice(0, None), "gripper": slice(9, 10), "none": slice(0, 0)}


def target_actions(actions: torch.Tensor, proprio: torch.Tensor, pos_scale: float = sim.SimConfig.pos_scale
                   ) -> torch.Tensor:
    """Delta actions (..., 7) with the proprio (..., PROPRIO_DIM) they were taken at → position-target actions: xyz
    the tool position each one commanded (measured position + scaled delta, world frame, metres); rotation deltas
    and the gripper unchanged."""
    out = actions.clone()
    out[..., :3] = proprio[..., :3] + actions[..., :3] * pos_scale
    return out


def relative_actions(chunk: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """Target chunks (B, H, 7) → relative to the tool position in proprio (B, PROPRIO_DIM), the newest observation
    of their plan; absolute_actions is the inverse."""
    out = chunk.clone()
    out[..., :3] = chunk[..., :3] - proprio[:, None, :3].to(chunk)
    return out


def absolute_actions(chunk: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    """Relative actions (B, ..., 7) → targets, given the tool position (B, PROPRIO_DIM) their plan observed."""
    out = chunk.clone()
    out[..., :3] = chunk[..., :3] + proprio.view(len(proprio), *[1] * (chunk.dim() - 2), -1)[..., :3].to(chunk)
    return out


def delta_action(target: torch.Tensor, proprio: torch.Tensor, pos_scale: float = sim.SimConfig.pos_scale
                 ) -> torch.Tensor:
    """Position-target actions (..., 7) → the simulator's delta actions from the measured tool position in proprio
    (..., PROPRIO_DIM) (env.step clips them to [-1, 1]); the inverse of target_actions."""
    out = target.clone()
    out[..., :3] = (target[..., :3] - proprio[..., :3].to(target)) / pos_scale
    return out


# ---------------------------------------------------------------------------------------------------------------
# The Perception Composer: RGB + language → SSI = (D, B, T), every module frozen.

def task_phrases(suite: str, task: int) -> list[str]:
    """What LGOL is asked for: the task-relevant objects named in the instruction, and the manipulator."""
    return list(dict.fromkeys(list(suite_tasks(suite)[task].objects) + ["gripper"]))


class PerceptionComposer:
    """Frozen MDE + LGOL + ICMP. __call__(frames (B,V,3,H,W) [0,1], instructions B, phrases B lists) → dict of
    depth (B,V,C,h,w), boxes (B,V,P·K,4) px, scores (B,V,P·K), layout (B,V,1,H,W), tracks (B,V,N,H',2); the query
    points are drawn from `generator`, or from generator[b] for frame b when it is a list of B."""

    def __init__(self, depth_net, localiser, tracker, n_points: int, sampling: str = "hybrid",
                 boxes_per_phrase: int = 4, text_backend: str = "hash"):
        self.depth_net, self.localiser, self.tracker = depth_net.eval(), localiser.eval(), tracker.eval()
        self.n_points, self.sampling, self.k = n_points, sampling, boxes_per_phrase
        self.text = functools.lru_cache(maxsize=256)(lambda texts: text_features(list(texts), backend=text_backend))

    def to(self, device):
        for m in (self.depth_net, self.localiser, self.tracker):
            m.to(device)
        return self

    @torch.no_grad()
    def __call__(self, frames: torch.Tensor, instructions: list[str], phrases: list[list[str]],
                 generator: torch.Generator | list | None = None, need_tracks: bool = True) -> dict:
        if frames.ndim != 5 or frames.shape[2] != 3 or not frames.is_floating_point():
            raise ValueError(f"frames: expected (B, V, 3, H, W) float in [0, 1], got {tuple(frames.shape)} "
                             f"{frames.dtype}")
        B, V, _, H, W = frames.shape
        dev = frames.device
        flat = frames.flatten(0, 1)
        # for one env's frames the three networks run traced (planner.traced, sharing their weights): at one frame
        # of two views Python's per-module overhead is a quarter of perception
        run = planner.traced if B == 1 else lambda module, method, *_: getattr(module, method)
        feats, _ = run(self.depth_net, "forward", frames)(frames)
        P = max(len(p) for p in phrases)
        rows = [tuple(p) + (p[-1],) * (P - len(p)) for p in phrases]   # pad by repeating: boxes are max-merged
        tok, msk = self.text(tuple(s for r in rows for s in r))
        tok = tok.view(B, P, *tok.shape[1:]).to(dev).repeat_interleave(V, 0)
        msk = msk.view(B, P, -1).to(dev).repeat_interleave(V, 0)
        raw = run(self.localiser, "forward", flat, tok, msk)(flat, tok, msk)   # (B·V·P, 5, h, w)
        boxes, scores = self.localiser.decode(raw, H, W, self.k)                       # (B·V·P, K, 4), (B·V·P, K)
        boxes, scores = boxes.reshape(B, V, P * self.k, 4), scores.reshape(B, V, P * self.k)
        lmap = layout.layout_map(boxes, scores, H, W)
        out = {"depth": feats, "boxes": boxes, "scores": scores, "layout": lmap}
        if need_tracks:
            gens = generator if isinstance(generator, (list, tuple)) else None
            pts = torch.cat([motion.sample_points(m, self.n_points, self.sampling, generator=g)   # frame b's own
                             for m, g in zip(lmap, gens)]) if gens else \
                motion.sample_points(lmap.flatten(0, 1), self.n_points, self.sampling, generator=generator)
            itok, imsk = self.text(tuple(instructions))
            args = (flat, itok.to(dev).repeat_interleave(V, 0), imsk.to(dev).repeat_interleave(V, 0),
                    lmap.flatten(0, 1), pts)
            tr = run(self.tracker, "predict", *args)(*args)
            out["tracks"] = tr.reshape(B, V, *tr.shape[1:])
        return out


class OracleComposer:
    """The oracle rung's Perception Composer: the SSI from the simulator's privileged labels instead of MDE, LGOL and
    ICMP, the ceiling of the interface itself. Depth: the true depth in metres, one channel, area-pooled to the
    planner's depth grid. Boxes: the true boxes of the phrases LGOL is asked for (score 1 where visible). Tracks:
    exact tracks of points hybrid-sampled on the layout map those boxes paint, over the next H' steps — in a
    demonstration its recorded future (sim.episode_tracks), in a rollout the scripted expert's next steps from the
    current state (sim.Env.expert_tracks), which is what ICMP learns to predict. from_episode and from_envs return
    PerceptionComposer's dict."""

    def __init__(self, n_points: int, depth_size: int, horizon: int, sampling: str = "hybrid"):
        self.n_points, self.depth_size, self.horizon, self.sampling = n_points, depth_size, horizon, sampling

    def _compose(self, depth_m: torch.Tensor, boxes: torch.Tensor, scores: torch.Tensor, generators) -> dict:
        """depth_m (B, V, H, W) metres, boxes (B, V, K, 4) px, scores (B, V, K); generators: one, or one per frame
        → the SSI without tracks, and the query points (B, V, N, 2) in pixels."""
        import torch.nn.functional as F
        B, V, H, W = depth_m.shape
        lmap = layout.layout_map(boxes, scores, H, W)
        gens = generators if isinstance(generators, (list, tuple)) else [generators] * B
        pts = torch.stack([motion.sample_points(m, self.n_points, self.sampling, generator=g)
                           for m, g in zip(lmap, gens)])
        dep = F.interpolate(depth_m.flatten(0, 1)[:, None], size=(self.depth_size,) * 2, mode="area")
        return {"depth": dep.view(B, V, 1, *dep.shape[-2:]), "boxes": boxes, "scores": scores, "layout": lmap}, \
            pts * torch.tensor([W, H], dtype=torch.float32)

    def _normalised(self, tracks: torch.Tensor, size: int) -> torch.Tensor:
        """(…, H', N, 2) px → (…, N, H', 2) in image units, bounded to one frame beyond each border (track_windows)."""
        return (tracks / size).clamp(-1, 2).transpose(-2, -3)

    def from_episode(self, ep: dict, ts: list[int], generator: torch.Generator) -> dict:
        """The SSI of a labelled demonstration's frames ts."""
        lab, S = ep["labels"], ep["image_size"]
        depth_m = torch.stack([torch.stack([sim.decode_png(b) for b in lab["depth"][t]]) for t in ts]).float() / 1000
        keep = task_boxes(lab["box_names"], ep["objects"])
        ssi, pts = self._compose(depth_m, lab["boxes"][ts], (lab["box_valid"][ts] & keep).float(), generator)
        ssi["tracks"] = torch.stack([torch.stack([self._normalised(sim.episode_tracks(ep, t, v, pts[b, v],
                                                                                      self.horizon)[0], S)
                                                  for v in range(pts.shape[1])]) for b, t in enumerate(ts)])
        return ssi

    def from_envs(self, envs: list, generators: list) -> dict:
        """The SSI of each env's current state (one task's envs, rendering), env i's points from generators[i]."""
        groups = envs[0].label_groups()
        keep = task_boxes([n for n, _ in groups], envs[0].task.objects)
        labels = [sim.frame_labels(env.model, env.data, env.renderer, env.label_cameras, groups,
                                   scene_option=env.scene_option) for env in envs]
        ssi, pts = self._compose(torch.stack([lb["depth"] for lb in labels]),
                                 torch.stack([lb["boxes"] for lb in labels]),
                                 torch.stack([lb["box_valid"] & keep for lb in labels]).float(), generators)
        ssi["tracks"] = torch.stack([self._normalised(env.expert_tracks(lb, p, self.horizon), env.image_size)
                                     for env, lb, p in zip(envs, labels, pts)])
        return ssi


# ---------------------------------------------------------------------------------------------------------------
# Perception training: one loop for every stage, then each module's data and figures.

def fit(stage: str, opt: torch.optim.Optimizer, steps: int, step_fn, log: RunLog) -> float:
    """The one loop of the perception stages: step_fn(i) runs module.train_step on a fresh batch; cosine lr."""
    from tqdm import tqdm
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    bar, loss, avg = tqdm(range(steps), desc=stage), 0.0, None
    for i in bar:
        loss = step_fn(i)
        if not math.isfinite(loss):   # a diverged module must not be saved and reused as if trained
            raise ValueError(f"{stage} training diverged: loss {loss} at step {i}")
        sched.step()
        avg = loss if avg is None else 0.98 * avg + 0.02 * loss
        if i % 50 == 0 or i == steps - 1:
            log.write(stage=stage, step=i, loss=avg)
            bar.set_postfix(loss=f"{avg:.4f}")
    return avg


# ---------------------------------------------------------------------------------------------------------------
# MDE and LGOL training data: every `stride`-th frame of the labelled videos, one row per (frame, view).

def frame_set(files: list[tuple[str, int]], stride: int) -> dict:
    """rgb (N, H, W, 3) uint8 and depth (N, H, W) of every (frame, view); the boxes grouped by phrase over the
    set's vocabulary: boxes (N, P, M, 4), valid (N, P, M) (a phrase absent from a scene is all-invalid: a negative),
    and per frame the vocabulary indices of the phrases its scene holds."""
    rgb, dep, raw = [], [], []
    for path, _ in files:
        ep = load_labelled(path)
        ts = torch.arange(0, len(ep["rgb"]), stride)
        rgb.append(sim.decode_rgb(ep)[ts].flatten(0, 1))
        dep.append(sim.decode_depth(ep)[ts].flatten(0, 1).half())
        lab = ep["labels"]
        raw.append((lab["boxes"][ts].flatten(0, 1), lab["box_valid"][ts].flatten(0, 1), lab["box_names"]))
    vocab = sorted({n for _, _, names in raw for n in names})
    grouped = [layout.group_boxes(b, v, names, vocab)[1:] for b, v, names in raw]
    m = max(gb.shape[-2] for gb, _ in grouped)
    pad = lambda x: torch.cat([x, x.new_zeros(*x.shape[:2], m - x.shape[2], *x.shape[3:])], 2)  # noqa: E731
    present = [torch.tensor(sorted({vocab.index(n) for n in names})) for _, _, names in raw]
    return {"rgb": torch.cat(rgb), "depth": torch.cat(dep), "vocab": vocab,
            "boxes": torch.cat([pad(gb) for gb, _ in grouped]), "valid": torch.cat([pad(gv) for _, gv in grouped]),
            "present": [p for p, (b, _, _) in zip(present, raw) for _ in range(len(b))]}


def _float_frames(rgb: torch.Tensor, device) -> torch.Tensor:
    """(..., H, W, 3) uint8 → (..., 3, H, W) float in [0, 1]."""
    return rgb.to(device).movedim(-1, -3).float().div_(255)


def train_depth(tc: TrainConfig, cfg, train: dict, test: dict, device, log: RunLog):
    model = depth.DepthNet(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    g = torch.Generator().manual_seed(tc.seed)

    def step(i):
        idx = torch.randint(len(train["rgb"]), (tc.perception_batch,), generator=g)
        return depth.train_step(model, opt, _float_frames(train["rgb"][idx], device), train["depth"][idx].float().to(device))
    fit("depth", opt, tc.depth_steps, step, log)
    model.eval()
    with torch.no_grad():
        rel = torch.cat([model(_float_frames(test["rgb"][i:i + 64], device))[1][:, 0].cpu()
                         for i in range(0, len(test["rgb"]), 64)])
    d = test["depth"].float()
    m = depth.depth_metrics(rel, d, d > 0)
    base = depth.baseline_metrics(d[:, None], (d > 0)[:, None], train["depth"][:, None].float(),
                                  (train["depth"] > 0)[:, None])
    return model, {"model": m, **base}


def train_layout(tc: TrainConfig, cfg, train: dict, test: dict, device, log: RunLog, phrases: int = 8):
    """Each row is one frame with `phrases` phrases: every phrase its scene holds, the rest drawn from the
    vocabulary (negatives when absent) — the trunk runs once a frame, and the localiser's cross-phrase loss can
    tell the objects of one scene apart."""
    model = layout.Localiser(cfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=4e-3, weight_decay=1e-4)
    tok, msk = text_features(train["vocab"], backend=tc.text_backend)
    g = torch.Generator().manual_seed(tc.seed + 1)
    n = len(train["rgb"])

    def step(i):
        f = torch.randint(n, (tc.perception_batch,), generator=g)
        ph = torch.randint(len(train["vocab"]), (len(f), phrases), generator=g)
        for b, fi in enumerate(f.tolist()):
            have = train["present"][fi][:phrases]
            ph[b, :len(have)] = have
        return layout.train_step(model, opt, _float_frames(train["rgb"][f], device), tok[ph].to(device),
                                 msk[ph].to(device), train["boxes"][f[:, None], ph].to(device),
                                 train["valid"][f[:, None], ph].to(device))
    fit("layout", opt, tc.layout_steps, step, log)
    return model.eval(), layout_figures(model, test, tc, device)


@torch.no_grad()
def layout_figures(model, test: dict, tc: TrainConfig, device) -> dict:
    """Recall / precision at IoU ≥ 0.5, threshold 0.35, over (frame, phrase of its scene) rows — what the composer
    asks for — the gripper apart from the named objects."""
    tok, msk = text_features(test["vocab"], backend=tc.text_backend)
    frame = torch.cat([torch.full((len(p),), i) for i, p in enumerate(test["present"])])
    phrase = torch.cat(test["present"])
    pb, ps = [], []
    for i in range(0, len(frame), 128):
        f, p = frame[i:i + 128], phrase[i:i + 128]
        b, s = model.detect(_float_frames(test["rgb"][f], device), tok[p].to(device), msk[p].to(device),
                            max_boxes=tc.boxes_per_phrase)
        pb.append(b.cpu())
        ps.append(s.cpu())
    pb, ps = torch.cat(pb), torch.cat(ps)
    gb, gv = test["boxes"][frame, phrase], test["valid"][frame, phrase]
    grip = phrase == test["vocab"].index("gripper")
    out = {}
    for name, sel in (("objects", ~grip), ("gripper", grip)):
        if bool(sel.any()):
            r = layout.box_metrics(pb[sel], ps[sel], gb[sel], gv[sel])
            out[name] = {k: round(float(v), 4) for k, v in r.items()}
    return out


# ---------------------------------------------------------------------------------------------------------------
# ICMP training data: windows of exact tracks from the labelled videos; frames, instruction and tracks only —
# the actions are never read, so any embodiment's (or a human's) video can train it.

def task_boxes(names: list[str], objects: list[str]) -> torch.Tensor:
    """(K,) bool: which of the simulator's box groups `names` are the task's phrases LGOL is asked for."""
    return torch.tensor([n in set(objects) | {"gripper"} for n in names])


def gt_layout(ep: dict, ts: torch.Tensor) -> torch.Tensor:
    """The layout map the simulator's boxes give for the task's phrases: (t, V, 1, H, W)."""
    lab = ep["labels"]
    keep = task_boxes(lab["box_names"], ep["objects"])
    H = W = ep["image_size"]
    score = (lab["box_valid"][ts] & keep).float()
    return layout.layout_map(lab["boxes"][ts], score, H, W)


def track_windows(files: list[tuple[str, int]], tc: TrainConfig, n_query: int = 64) -> dict:
    """Per (episode, t0, view): the frame (at motion_size), its task layout map, n_query exact tracks (H'=16) and
    their visibility. Queries are drawn by hybrid sampling on the task layout, as the policy will query them."""
    from tqdm import tqdm
    import torch.nn.functional as F
    g = torch.Generator().manual_seed(tc.seed + 2)
    S, instr = tc.motion_size, {}
    out = {k: [] for k in ("frames", "layout", "tracks", "vis", "text")}
    for path, _ in tqdm(files, desc="exact tracks", unit="ep"):
        ep = load_labelled(path)
        rgb = sim.decode_rgb(ep)
        T, V, H, W, _ = rgb.shape
        ts = torch.arange(0, T, tc.motion_stride)
        lm = gt_layout(ep, ts)                                              # (t, V, 1, H, W)
        pts = motion.sample_points(lm.flatten(0, 1), n_query, "hybrid", generator=g).view(len(ts), V, n_query, 2)
        size = torch.tensor([W, H], dtype=torch.float32)
        for i, t0 in enumerate(ts.tolist()):
            for v in range(V):
                tr, vis = sim.episode_tracks(ep, t0, v, pts[i, v] * size, 16)
                # a point passing near the eye-in-hand camera's plane projects thousands of widths away (inf as half
                # floats, and the ICMP loss diverges): it has left the frame either way, so the target is bounded to
                # one frame beyond each border
                out["tracks"].append((tr / size).clamp(-1, 2).transpose(0, 1).half())   # (N, 16, 2) normalised
                out["vis"].append(vis.transpose(0, 1))
        out["frames"].append(F.interpolate(_float_frames(rgb[ts], "cpu").flatten(0, 1), size=(S, S), mode="bilinear",
                                           antialias=True).mul(255).round().to(torch.uint8))
        out["layout"].append(F.interpolate(lm.flatten(0, 1), size=(S, S), mode="area").half())
        out["text"].append(torch.full((len(ts) * V,), instr.setdefault(ep["instruction"], len(instr))))
    res = {k: torch.cat(v) if k in ("frames", "layout", "text") else torch.stack(v) for k, v in out.items()}
    res["instructions"] = list(instr)
    return res


def _motion_batch(w: dict, r: torch.Tensor, tok, msk, device, text_index=None) -> dict:
    t = w["text"][r] if text_index is None else text_index
    return {"frames": w["frames"][r].float().div(255).to(device), "layout": w["layout"][r].float().to(device),
            "text": tok[t].to(device), "text_mask": msk[t].to(device),
            "tracks": w["tracks"][r].float().to(device), "vis": w["vis"][r].to(device)}


def train_motion(tc: TrainConfig, cfg, train: dict, test: dict, device, log: RunLog):
    model = motion.TrackTransformer(cfg).to(device)
    opt = motion.make_optimizer(model)
    tok, msk = text_features(train["instructions"], backend=tc.text_backend)
    g = torch.Generator().manual_seed(tc.seed + 3)

    def step(i):
        r = torch.randint(len(train["frames"]), (tc.perception_batch,), generator=g)
        return motion.train_step(model, opt, _motion_batch(train, r, tok, msk, device), generator=g)
    fit("motion", opt, tc.motion_steps, step, log)
    return model.eval(), motion_figures(model, test, tc, device)


@torch.no_grad()
def motion_figures(model, test: dict, tc: TrainConfig, device) -> dict:
    """ADE / FDE in px (at 128²) of ICMP against 'points stay still', and with another task's instruction."""
    tok, msk = text_features(test["instructions"], backend=tc.text_backend)
    n_instr = len(test["instructions"])
    size = (128, 128)
    preds = {"true": [], "wrong": []}
    for i in range(0, len(test["frames"]), 128):
        r = torch.arange(i, min(i + 128, len(test["frames"])))
        for key, shift in (("true", 0), ("wrong", 1)):
            b = _motion_batch(test, r, tok, msk, device, (test["text"][r] + shift) % n_instr)
            preds[key].append(model.predict(b["frames"], b["text"], b["text_mask"], b["layout"],
                                            b["tracks"][:, :, 0]).cpu())
    gt, vis = test["tracks"].float(), test["vis"]
    out = {}
    for key, p in (("icmp", preds["true"]), ("icmp_wrong_instruction", preds["wrong"])):
        if key == "icmp_wrong_instruction" and n_instr < 2:
            continue
        ade, fde = motion.ade_fde(torch.cat(p), gt, vis, size)
        out[key] = {"ade_px": ade, "fde_px": fde}
    ade, fde = motion.ade_fde(motion.still_tracks(gt), gt, vis, size)
    out["still"] = {"ade_px": ade, "fde_px": fde}
    return out


def sampling_figures(files: list[tuple[str, int]], tc: TrainConfig, n_query: int = 64, stride: int = 8,
                     moving_px: float = 2.0) -> dict:
    """Hybrid vs uniform query points (the paper's VAR ablation) on the task layout, per view: the share of points
    whose exact track moves more than moving_px (at 128²) within H' = 16 steps. In agentview, a fixed camera, only
    the arm and what it moves do; the eye-in-hand camera moves with the gripper."""
    g = torch.Generator().manual_seed(tc.seed + 4)
    moved = {}
    for path, _ in files:
        ep = load_labelled(path)
        T, S = len(ep["labels"]["depth"]), ep["image_size"]
        ts = torch.arange(0, T, stride)
        lm = gt_layout(ep, ts)
        pts = {m: motion.sample_points(lm.flatten(0, 1), n_query, m, generator=g).view(*lm.shape[:2], n_query, 2) * S
               for m in ("hybrid", "uniform")}
        for i, t0 in enumerate(ts.tolist()):
            for v, cam in enumerate(ep["cameras"]):
                tr, _ = sim.episode_tracks(ep, t0, v, torch.cat([pts["hybrid"][i, v], pts["uniform"][i, v]]), 16)
                tr = motion.to_normalised(tr.transpose(0, 1), (S, S))                    # (2·n_query, 16, 2)
                for m, part in (("hybrid", tr[:n_query]), ("uniform", tr[n_query:])):
                    moved.setdefault(f"{cam}_{m}", []).append(motion.moving_share(part, (128, 128), moving_px))
    return {f"moving_share_{k}": round(sum(v) / len(v), 4) for k, v in moved.items()}


# ---------------------------------------------------------------------------------------------------------------
# The SSI cache: perception runs once per demonstration frame, not once per planner epoch. Layout is cached as
# boxes (not maps) so the paper's box augmentations can act on it per batch; RGB at the planner's input size.

@torch.no_grad()
def build_ssi_cache(composer: PerceptionComposer | OracleComposer | None, files: list[tuple[str, int]], suite: str,
                    pcfg, device, seed: int, text_backend: str = "hash") -> dict:
    """composer None: a planner that reads no SSI signal (the dp variant) gets RGB, proprio and actions only; one
    that reads no image either (the state variant) gets no frames, and the privileged state. An OracleComposer reads
    the episodes' labels instead of their frames."""
    from tqdm import tqdm
    import torch.nn.functional as F
    g = torch.Generator().manual_seed(seed + 4)
    images = composer is not None or pcfg.use_rgb
    keys = ("proprio", "actions", "text") + (("rgb",) if images else ()) + (("state",) if pcfg.state_dim else ()) \
        + (("depth", "boxes", "scores", "tracks") if composer else ())
    parts = {k: [] for k in keys}
    lengths = []
    for path, task in tqdm(files, desc="SSI cache", unit="ep"):
        ep = load_episode(path, suite, task)
        if pcfg.state_dim:
            if "state" not in ep:
                raise ValueError(f"episode {path} has no privileged state (recorded by an older sim.py); collect "
                                 f"the demonstrations again into an empty --data folder")
            parts["state"].append(ep["state"])
        parts["proprio"].append(ep["proprio"])
        parts["actions"].append(ep["actions"])
        parts["text"].append(instruction_vector(ep["instruction"], text_backend)[None])   # one per episode
        lengths.append(len(ep["actions"]))
        if not images:
            continue
        rgb = sim.decode_rgb(ep)
        phrases = task_phrases(suite, task)
        for i in range(0, len(rgb), 32):
            x = _float_frames(rgb[i:i + 32], device)                        # (b, V, 3, H, W)
            b = len(x)
            small = F.interpolate(x.flatten(0, 1), size=(pcfg.image_size,) * 2, mode="bilinear", antialias=True)
            parts["rgb"].append(small.mul(255).round().to(torch.uint8).view(b, *x.shape[1:3], *small.shape[-2:]).cpu())
            if composer is None:
                continue
            out = composer.from_episode(ep, list(range(i, i + b)), g) if isinstance(composer, OracleComposer) else \
                composer(x, [ep["instruction"]] * b, [phrases] * b, generator=g)
            parts["depth"].append(out["depth"].half().cpu())
            parts["boxes"].append(out["boxes"].cpu())
            parts["scores"].append(out["scores"].cpu())
            parts["tracks"].append(out["tracks"].half().cpu())
    if composer is not None:                                                # tasks name different numbers of objects
        k = max(b.shape[2] for b in parts["boxes"])
        parts["boxes"] = [torch.cat([b, b.new_zeros(*b.shape[:2], k - b.shape[2], 4)], 2) for b in parts["boxes"]]
        parts["scores"] = [torch.cat([s, s.new_zeros(*s.shape[:2], k - s.shape[2])], 2) for s in parts["scores"]]
    cache = {key: torch.cat(v) for key, v in parts.items()}
    cache["length"] = torch.tensor(lengths)
    cache["start"] = torch.cumsum(cache["length"], 0) - cache["length"]
    cache["task"] = torch.tensor([task for _, task in files])
    cache["image_size"] = ep["image_size"]
    return cache


def shift_images(x: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """Translates images (N, C, H, W) by shift (N, 2) in normalised units (content moves by shift·(W, H)),
    replicating the border — the same operation for RGB, depth features and (through its boxes) the layout."""
    import torch.nn.functional as F
    theta = torch.zeros(len(x), 2, 3, device=x.device)
    theta[:, 0, 0] = theta[:, 1, 1] = 1
    theta[:, :, 2] = -2 * shift.to(x.device)
    grid = F.affine_grid(theta, list(x.shape), align_corners=False)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)


def planner_obs(rgb, dep, boxes, scores, tracks, proprio, text, pcfg, image_size: int, state=None,
                proprio_read: str = "all") -> dict:
    """Cached SSI pieces (…, V, …) with any leading dims → the planner's obs dict; the layout map is painted from
    the boxes at 4× the planner's layout resolution and area-pooled (a box's coverage, not its pixel centres);
    the proprio (…, PROPRIO_DIM) is cut to what `proprio_read` names (PROPRIO_READ)."""
    import torch.nn.functional as F
    obs = {}
    if pcfg.use_rgb:
        obs["rgb"] = rgb.float() / 255 if rgb.dtype == torch.uint8 else rgb.float()
    if pcfg.use_depth:
        obs["depth"] = dep.float()
    if pcfg.use_layout:
        S = 4 * pcfg.layout_size
        lm = layout.layout_map(boxes * (S / image_size), scores, S, S)
        obs["layout"] = F.avg_pool2d(lm.flatten(0, -4), 4).view(*lm.shape[:-2], pcfg.layout_size, pcfg.layout_size)
    if pcfg.use_tracks:
        obs["tracks"] = tracks.float()
    if pcfg.text_dim:
        obs["text"] = text.float()
    if pcfg.proprio_dim:
        obs["proprio"] = proprio[..., PROPRIO_READ[proprio_read]].float()
    if pcfg.state_dim:
        obs["state"] = state.float()
    return obs


def translate_scene(proprio: torch.Tensor, state: torch.Tensor, actions: torch.Tensor, tc: TrainConfig,
                    g: torch.Generator) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The state variant's augmentation: one random xy offset per sample (±tc.state_shift metres) added to every
    present object's position, the tool position and, with position targets, the targets. A planner that imitates
    from 10 demonstrations per task could otherwise replay the nearest one; this asks it to move with the objects.
    proprio (B, To, PROPRIO_DIM), state (B, To, STATE_DIM) of either simulator, actions (B, H, 7) → the same,
    translated."""
    d = torch.zeros(len(state), 1, 3)
    d[..., :2] = (torch.rand(len(state), 1, 2, generator=g) * 2 - 1) * tc.state_shift
    n = state.shape[-1] // 9    # object slots of 9 numbers; what follows them (sim.py's drawer opening) stays
    objs = state[..., :9 * n].reshape(*state.shape[:2], n, 9).clone()
    present = objs[..., 3:].abs().sum(-1, keepdim=True) > 0                    # a padded slot is all zeros
    objs[..., :3] += d[:, :, None] * present
    state = torch.cat([objs.flatten(2), state[..., 9 * n:]], -1)
    proprio = proprio.clone()
    proprio[..., :3] += d
    if tc.actions != "delta":   # position targets (relative ones are taken after the translation)
        actions = actions.clone()
        actions[..., :3] += d
    return proprio, state, actions


def chunks(cache: dict, idx: torch.Tensor, pcfg, tc: TrainConfig) -> tuple:
    """At global step indices idx (B,): the episode of each (B,), its To observation steps ending at t (B, To) as
    global indices, and the chunk of H actions starting at t − To + 1 (B, H, 7) (Diffusion Policy's alignment;
    executed are pred[To−1 : To−1+n]). Indices are clamped inside the episode; past its end the arm holds still
    (zero motion, or with position actions the last commanded position; the last gripper command)."""
    To, H = pcfg.n_obs_steps, pcfg.horizon
    ep = torch.searchsorted(cache["start"], idx, right=True) - 1
    start, length = cache["start"][ep], cache["length"][ep]
    t = idx - start
    o = start[:, None] + (t[:, None] + torch.arange(-(To - 1), 1)).clamp(min=0)
    raw = t[:, None] - (To - 1) + torch.arange(H)
    a = cache["actions"][start[:, None] + raw.clamp(0, None).minimum(length[:, None] - 1)].clone()
    past = raw >= length[:, None]
    hold = slice(0, 6) if tc.actions == "delta" else slice(3, 6)   # a target holds the last one's position
    a[..., hold] = a[..., hold].masked_fill(past[..., None], 0.0)
    return ep, o, a


def planner_batch(cache: dict, idx: torch.Tensor, pcfg, tc: TrainConfig, g: torch.Generator, device,
                  augment: bool = True) -> tuple[dict, torch.Tensor]:
    """Training samples at global step indices idx (B,): the observations of chunks(), augmented, and their action
    chunks (B, H, 7) in tc.actions' representation."""
    ep, o, a = chunks(cache, idx, pcfg, tc)
    To = pcfg.n_obs_steps
    rgb = cache["rgb"][o].float() / 255 if "rgb" in cache else None
    dep, boxes, scores, tracks = None, None, None, None
    if "depth" in cache:
        dep, tracks = cache["depth"][o], cache["tracks"][o].float()
        boxes, scores = cache["boxes"][o].clone(), cache["scores"][o].clone()
    if augment and rgb is not None:
        B, V = len(idx), cache["rgb"].shape[1]
        shift = (torch.rand(B, 1, V, 2, generator=g) * 2 - 1) * tc.shift           # one shift per sample and view
        per = shift.expand(B, To, V, 2).reshape(-1, 2)
        rgb = shift_images(rgb.flatten(0, 2), per).view_as(rgb)
        if dep is not None:
            dep = shift_images(dep.flatten(0, 2).float(), per).view(dep.shape)
            S = cache["image_size"]
            boxes = (boxes + (shift * S).repeat(1, 1, 1, 2)[:, :, :, None, :]).clamp(0, S)
            boxes, scores = layout.augment_boxes(boxes, scores, S, S, generator=g)
            tracks = tracks + shift[:, :, :, None, None]
        gain = 1 + (torch.rand(B, 1, V, 1, 1, 1, generator=g) * 2 - 1) * 0.2        # brightness jitter
        rgb = (rgb * gain).clamp(0, 1)
    proprio, state = cache["proprio"][o], cache["state"][o] if "state" in cache else None
    if augment and state is not None and tc.state_shift:
        proprio, state, a = translate_scene(proprio, state, a, tc, g)
    if tc.actions == "relative":
        a = relative_actions(a, proprio[:, -1])
    text = cache["text"][ep][:, None].expand(-1, To, -1)
    obs = planner_obs(rgb, dep, boxes, scores, tracks, proprio, text, pcfg, cache["image_size"], state, tc.proprio)
    return {k: v.to(device) for k, v in obs.items()}, a.to(device)


# ---------------------------------------------------------------------------------------------------------------
# DAP training: EMA weights for evaluation, atomic checkpoints every `checkpoint_every` steps (and at the end),
# `--resume` continues from the last one. Under torchrun the planner trains with DistributedDataParallel.

def distributed() -> tuple[int, int]:
    """(rank, world size); initialises the process group under torchrun (NCCL on GPUs, gloo on CPU)."""
    import torch.distributed as dist
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if torch.cuda.is_available() and os.environ.get("SSI_DEVICE", "") != "cpu"
                                else "gloo")
    return (dist.get_rank() if world > 1 else 0), world


def barrier() -> None:
    import torch.distributed as dist
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


def training_actions(cache: dict, pcfg, tc: TrainConfig) -> torch.Tensor:
    """What the action normaliser is fitted on: every recorded action (N, 7), or for relative actions every
    training chunk (N, H, 7), whose offsets span a chunk's reach rather than the workspace."""
    if tc.actions != "relative":
        return cache["actions"]
    _, o, a = chunks(cache, torch.arange(len(cache["actions"])), pcfg, tc)
    return relative_actions(a, cache["proprio"][o[:, -1]])


def train_planner(tc: TrainConfig, pcfg, cache: dict, run: str, device, log: RunLog, resume: bool,
                  composer: "PerceptionComposer | None" = None):
    """The DAP's training loop; with tc.curve_every, the learning curve's points (curve_success) on the way."""
    from tqdm import tqdm
    from torch.nn.parallel import DistributedDataParallel
    rank, world = distributed()
    torch.manual_seed(tc.seed)                       # identical initial weights on every rank
    model = planner.DAP(pcfg).to(device)
    model.set_normalizer(training_actions(cache, pcfg, tc), cache["proprio"][:, PROPRIO_READ[tc.proprio]],
                         cache["text"], cache.get("state"))
    if pcfg.start_span:   # the state's object positions scaled by their spread over the start configurations
        n = pcfg.state_dim // 9   # object slots of 9 numbers, each opening with its position (as translate_scene)
        model.fit_state_to_starts(cache["state"][cache["start"]], [9 * i + d for i in range(n) for d in range(3)],
                                  cache["task"])
    ema = planner.EMA(model, pcfg.ema_power, pcfg.ema_max)
    opt, sched = planner.make_optimizer(model, tc.steps)
    ckpt = os.path.join(run, "checkpoint.pt")
    st = load_file(ckpt, "checkpoint") if resume and os.path.exists(ckpt) else None
    start = st["step"] if st else 0
    # two random streams: g draws the batches and their augmentations, the global generator the diffusion noise and
    # timesteps (DAP.forward). Rank 0 resumes both from the checkpoint, so a resumed run ends with an uninterrupted
    # run's weights; other ranks seed both from `start`, the noise 2^40 away from every rank's batch seed
    seed = tc.seed * 7919 + rank + 104729 * start
    g = torch.Generator().manual_seed(seed)
    if rank:
        torch.manual_seed(seed + (1 << 40))   # noise of its own per rank; rank 0's is a single process's
    avg = None
    if st:
        model.load_state_dict(st["model"])
        ema.model.load_state_dict(st["ema"])
        ema.updates, avg = st["ema_updates"], st.get("loss_avg")
        opt.load_state_dict(st["opt"])
        sched.load_state_dict(st["sched"])
        if rank == 0:
            g.set_state(st["rng"])
            torch.set_rng_state(st["noise_rng"])
            if device.type == "cuda" and "cuda_rng" in st:   # absent when the run began on the CPU
                torch.cuda.set_rng_state(st["cuda_rng"], device)
    net = DistributedDataParallel(model) if world > 1 else model
    n = len(cache["actions"])
    bar = tqdm(range(start, tc.steps), desc="planner", initial=start, total=tc.steps, disable=rank > 0)

    def save(step):
        if rank == 0:
            rng = {"rng": g.get_state(), "noise_rng": torch.get_rng_state()}
            if device.type == "cuda":
                rng["cuda_rng"] = torch.cuda.get_rng_state(device)
            atomic_save({"model": model.state_dict(), "ema": ema.model.state_dict(), "ema_updates": ema.updates,
                         "opt": opt.state_dict(), "sched": sched.state_dict(), "step": step, "loss_avg": avg,
                         **rng}, ckpt)
            atomic_save(ema.model.state_dict(), os.path.join(run, "planner.pt"))
    for step in bar:
        obs, actions = planner_batch(cache, torch.randint(n, (max(1, tc.batch // world),), generator=g), pcfg, tc,
                                     g, device)
        loss = planner.train_step(net, ema, opt, sched, obs, actions)
        if not math.isfinite(loss):   # the last checkpoint stays the last good one
            raise ValueError(f"planner training diverged: loss {loss} at step {step}")
        avg = loss if avg is None else 0.98 * avg + 0.02 * loss
        if rank == 0 and (step % 50 == 0 or step == tc.steps - 1):
            log.write(stage="planner", step=step, loss=avg, lr=sched.get_last_lr()[0])
            bar.set_postfix(loss=f"{avg:.4f}")
        if (step + 1) % tc.checkpoint_every == 0:
            save(step + 1)
        if rank == 0 and tc.curve_every and tc.curve_episodes and (step + 1) % tc.curve_every == 0:
            log.write(stage="curve", step=step + 1, success=curve_success(ema.model, tc, composer, device))
    save(tc.steps)
    barrier()
    return ema.model


# ---------------------------------------------------------------------------------------------------------------
# Rollouts and evaluation: closed loop, on initial states no demonstration started from. Perception runs lazily:
# only for the To frames each plan uses (every n_action_steps), not for every control step.

def perceive(composer: PerceptionComposer | OracleComposer | None, obs: list[dict], phrases: list[str], pcfg,
             generators: list, device, text_backend: str = "hash", envs: list | None = None,
             proprio_read: str = "all") -> tuple[dict, dict]:
    """B env observations of one task → (the planner's obs step with a leading B, no To dim; the raw SSI (B, …)
    for drawing); env i's ICMP query points are drawn from generators[i]. The oracle reads envs, in the states the
    observations were made in; the planner reads the proprio that proprio_read names (PROPRIO_READ)."""
    import torch.nn.functional as F
    text = torch.stack([instruction_vector(o["instruction"], text_backend) for o in obs]).to(device)
    proprio = torch.stack([o["proprio"] for o in obs]).to(device)
    state = torch.stack([o["state"] for o in obs]).to(device) if pcfg.state_dim else None
    if not reads_images(pcfg):                                             # state reads no image
        return planner_obs(None, None, None, None, None, proprio, text, pcfg, 0, state, proprio_read), {}
    x = _float_frames(torch.stack([o["rgb"] for o in obs]), device)        # (B, V, 3, H, W)
    rgb = F.interpolate(x.flatten(0, 1), size=(pcfg.image_size,) * 2, mode="bilinear", antialias=True)
    rgb = rgb.view(*x.shape[:3], *rgb.shape[-2:])
    if not reads_ssi(pcfg):                                                # dp reads RGB + proprio only
        return planner_obs(rgb, None, None, None, None, proprio, text, pcfg, x.shape[-1],
                           proprio_read=proprio_read), {}
    ssi = {k: v.to(device) for k, v in composer.from_envs(envs, generators).items()} \
        if isinstance(composer, OracleComposer) else \
        composer(x, [o["instruction"] for o in obs], [phrases] * len(obs), generator=generators)
    step = planner_obs(rgb, ssi["depth"], ssi["boxes"], ssi["scores"], ssi["tracks"], proprio, text, pcfg,
                       x.shape[-1], proprio_read=proprio_read)
    return step, {k: v.cpu() for k, v in ssi.items()}


def draw_ssi(rgb: torch.Tensor, ssi: dict, scale: int = 2) -> torch.Tensor:
    """One view's frame (H, W, 3) uint8 with its SSI drawn over it: layout map tint, boxes, tracks, depth inset."""
    import cv2
    H, W, _ = rgb.shape
    img = rgb.numpy().copy()
    tint = (ssi["layout"][0].clamp(0, 1) * 0.45)[..., None]
    img = (torch.from_numpy(img).float() * (1 - tint) + torch.tensor([255.0, 200, 0]) * tint).to(torch.uint8).numpy()
    img = cv2.resize(img, (W * scale, H * scale), interpolation=cv2.INTER_NEAREST)
    for b, s in zip(ssi["boxes"], ssi["scores"]):
        if s > 0.35:
            p0, p1 = (b[:2] * scale).round().int().tolist(), (b[2:] * scale).round().int().tolist()
            cv2.rectangle(img, p0, p1, (255, 255, 0), 1)
    if "tracks" in ssi:
        for tr in ssi["tracks"]:
            pts = (tr * torch.tensor([W, H]) * scale).round().int().numpy().reshape(-1, 1, 2)
            cv2.polylines(img, [pts], False, (0, 255, 0), 1, cv2.LINE_AA)
            cv2.circle(img, tuple(pts[0, 0].tolist()), 2, (255, 0, 0), -1)
    d = ssi["depth"].float().norm(dim=0)                                   # feature energy as an inset
    d = ((d - d.min()) / (d.max() - d.min()).clamp_min(1e-6) * 255).to(torch.uint8).numpy()
    inset = cv2.applyColorMap(cv2.resize(d, (W * scale // 4, H * scale // 4), interpolation=cv2.INTER_NEAREST),
                              cv2.COLORMAP_VIRIDIS)[..., ::-1]
    img[:inset.shape[0], -inset.shape[1]:] = inset
    return torch.from_numpy(img)


def write_video(frames: list[torch.Tensor], path: str, fps: int = 20) -> None:
    import cv2
    h, w, _ = frames[0].shape
    tmp = tmp_name(path, ".mp4")    # cv2 picks the container from the extension
    out = cv2.VideoWriter(tmp, cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        out.write(cv2.cvtColor(f.numpy(), cv2.COLOR_RGB2BGR))
    out.release()
    os.replace(tmp, path)


def parse_sampler(text: str) -> tuple[str, int]:
    """'ddim16' -> ("ddim", 16); 'ddpm100' -> ("ddpm", 100)."""
    m = re.fullmatch(r"(ddim|ddpm)(\d+)", text)
    if not m or not 1 <= int(m.group(2)) <= 100:
        raise ValueError(f"sampler {text!r}: expected ddim<N> or ddpm<N> with N in 1..100, e.g. ddim16, ddpm100")
    return m.group(1), int(m.group(2))


class Outcome:
    """What one rollout did, to tell failures apart: which scene objects it lifted, and how far (xy) the tool was
    from the task's object at the gripper close nearest it. Each time the command goes from open to closed counts,
    so a task that first grasps a drawer's handle is measured at its grasp of the object, not of the handle.
    Spatial rollouts of the 10,000-step planners failed mostly by closing 2–6 cm off the right cube, not by taking
    the other one (README, Results)."""

    LIFT = 0.03         # m an object's centre must rise above its start to count as lifted
    CLOSE = 0.5         # a gripper command above this closes (the expert closes with +1)
    KINDS = ("success", "lifted its object", "lifted another object", "lifted nothing", "no pick to check")

    def __init__(self, env):
        self.target = next((op[1] for op in env.task.plan if op[0] == "pick"), None)   # None: a task without a pick
        self.z0 = {k: float(p[2]) for k, p in env.object_positions().items()}
        self.lifted, self.grasp_xy_cm, self.closed = set(), None, False

    def observe(self, env, action: torch.Tensor) -> None:
        """Call with each action before env.step(action)."""
        pos = env.object_positions()
        self.lifted |= {k for k, p in pos.items() if float(p[2]) > self.z0[k] + self.LIFT}
        closing = float(action[6]) > self.CLOSE
        if self.target and closing and not self.closed:
            cm = 100 * float((env.proprio()[:2].double() - pos[self.target][:2]).norm())
            self.grasp_xy_cm = cm if self.grasp_xy_cm is None else min(self.grasp_xy_cm, cm)
        self.closed = closing

    def kind(self, success: bool) -> str:
        if success:
            return "success"
        if self.target is None:
            return "no pick to check"
        if self.target in self.lifted:
            return "lifted its object"
        return "lifted another object" if self.lifted else "lifted nothing"


def run_episodes(envs: list, seeds: list[int], act, videos: list | None = None, keep=None,
                 init_states: list[int] | None = None) -> list[tuple[bool, int, Outcome]]:
    """reset(seeds[i]) each env, then step them in lockstep: act(live, obs) -> (actions (len(live), 7), frames to
    film or None) for the envs still running (`live`: their indices, obs: their observations) until every episode
    has ended, each action watched by an Outcome; env i's frames go to the MP4 videos[i] (None: none). keep(rows),
    if given, hears after a step which of the live envs still run. Returns per env (success, control steps, what it
    did). With init_states, env i starts from LIBERO's fixed initial state init_states[i] instead."""
    obs = [(env.reset(options={"init_state": init_states[i]}) if init_states else env.reset(seed=s))[0]
           for i, (env, s) in enumerate(zip(envs, seeds))]
    outcomes = [Outcome(env) for env in envs]
    frames, steps, done = [[] for _ in envs], [0] * len(envs), [None] * len(envs)
    live = list(range(len(envs)))
    while live:
        actions, shots = act(live, [obs[i] for i in live])
        for j, i in enumerate(live):
            if videos and videos[i]:
                frames[i].append(shots[j])
            outcomes[i].observe(envs[i], actions[j])
            obs[i], _, terminated, truncated, info = envs[i].step(actions[j])
            steps[i] += 1
            if terminated or truncated:
                done[i] = (bool(info["success"]), steps[i], outcomes[i])
        running = [done[i] is None for i in live]
        if not all(running):
            if keep is not None:
                keep(torch.tensor(running))
            live = [i for i, r in zip(live, running) if r]
    for i, v in enumerate(videos or []):
        if v:
            write_video(frames[i], v)
    return done


def rollouts(envs: list, task: int, composer: PerceptionComposer | None, model, tc: TrainConfig, seeds: list[int],
             device, videos: list | None = None, sampler: str | None = None, action_steps: int | None = None,
             init_states: list[int] | None = None) -> list[tuple[bool, int, Outcome]]:
    """The planner on one task's envs stepped in lockstep, one plan call for all of them: env i starts from
    reset(seeds[i]) and draws its diffusion noise and ICMP query points from generators seeded by seeds[i], so an
    episode's outcome does not depend on which others share its batch. sampler: e.g. "ddim16" (default the run's);
    action_steps: actions executed per predicted chunk (default the planner config's). Returns per env (success,
    control steps, what it did). With init_states, env i starts from LIBERO's fixed initial state init_states[i]
    (seeds[i] still seeds its noise)."""
    method, n_steps = parse_sampler(sampler or tc.sampler)
    policy = planner.Policy(model, num_steps=n_steps, method=method, n_action_steps=action_steps,
                            generator=[torch.Generator(device=device).manual_seed(s) for s in seeds])
    gens = [torch.Generator().manual_seed(s) for s in seeds]
    phrases, pcfg = task_phrases(tc.suite, task), model.cfg
    anchor = None   # relative actions: the tool position (live rows, PROPRIO_DIM) each row's chunk was planned at

    def see(live, obs):
        if pcfg.state_dim:   # privileged: the state ceiling's input, read from the simulator
            obs = [{**o, "state": envs[i].state()} for i, o in zip(live, obs)]
        return perceive(composer, obs, phrases, pcfg, [gens[i] for i in live], device, tc.text_backend,
                        [envs[i] for i in live], tc.proprio)

    def act(live, obs):
        nonlocal anchor
        frames, planning = None, not policy.queue
        if videos and any(videos[i] for i in live):
            step, ssi = see(live, obs)
            frames = [torch.cat([draw_ssi(o["rgb"][v], {k: x[j, v] for k, x in ssi.items()}) if ssi else o["rgb"][v]
                                 for v in range(o["rgb"].shape[0])], 1) for j, o in enumerate(obs)]
            actions = policy.act(step)
        else:
            actions = policy.act(lambda: see(live, obs)[0])
        actions = actions.cpu()
        if tc.actions == "delta":
            return actions, frames
        proprio = torch.stack([o["proprio"] for o in obs])
        if tc.actions == "relative":
            anchor = proprio if planning else anchor
            actions = absolute_actions(actions, anchor)
        return delta_action(actions, proprio, envs[0].cfg.pos_scale), frames

    def keep(rows):
        nonlocal anchor
        policy.keep(rows)
        anchor = anchor[rows] if anchor is not None else None
    return run_episodes(envs, seeds, act, videos, keep, init_states)


def replays(envs: list, seeds: list[int], actions: list[torch.Tensor], videos: list | None = None
            ) -> list[tuple[bool, int, Outcome]]:
    """The replay rung: each demonstration's recorded actions (T, 7) open loop from reset(seed), its own initial
    state, then holding still (the last gripper command) until the step limit. Returns what rollouts() returns."""
    queues = [iter(a) for a in actions]
    holds = [a[-1] * torch.tensor([0.0] * 6 + [1.0]) for a in actions]

    def act(live, obs):
        return ([next(queues[i], holds[i]) for i in live],
                [torch.cat(list(o["rgb"]), 1) if videos and videos[i] else None for i, o in zip(live, obs)])
    return run_episodes(envs, seeds, act, videos)


CURVE_SEED = 999   # the learning curve's initial states: an evaluation seed apart from those eval reports (0, 1, 2)


def curve_success(model, tc: TrainConfig, composer: PerceptionComposer | None, device) -> float:
    """Success of the planner on tc.curve_episodes fixed held-out initial states per task: one learning-curve point."""
    wins = n = 0
    for k in task_indices(tc.suite, tc.tasks):
        envs = [env_module(tc.suite).make_env(tc.suite, k, robot=tc.robot, render=reads_images(model.cfg))
                for _ in range(tc.curve_episodes)]
        seeds = [eval_seed(k, i, CURVE_SEED) for i in range(tc.curve_episodes)]
        wins += sum(ok for ok, _, _ in rollouts(envs, k, composer, model, tc, seeds, device))
        n += len(envs)
        for env in envs:
            env.close()
    return wins / n


EVAL_BATCH = 20   # rollouts of a task stepped in lockstep by default: a whole default evaluation of a task
LIBERO_EVAL_BATCH = 5   # a LIBERO env with its renderer holds ~1 GB (726k-vertex scenes): 20 would need 20 GB


def perturbs(suite: str, base: str) -> bool:
    """Whether a run of LIBERO suite `base` may be evaluated on `suite`: a LIBERO-PRO perturbation of it
    (libero_env.base_suite: libero_spatial_lan, ..._swap, ...) with as many tasks, task i for task i, and installed
    (LIBERO-PRO ships the files of only some)."""
    try:
        return env_module(base).base_suite(suite) == base and len(suite_tasks(suite)) == len(suite_tasks(base))
    except (OSError, ValueError):    # its BDDL files are not installed, or no such suite
        return False


def perturbations(suite: str) -> list[str]:
    """The LIBERO-PRO suites a run of LIBERO suite `suite` may be evaluated on (perturbs)."""
    return [s for s in env_module(suite).suites() if perturbs(s, suite)]


def check_eval_suite(tc: TrainConfig, suite: str) -> None:
    """A run is evaluated on its own suite or, from a LIBERO suite, on one of its perturbations; else ValueError."""
    if suite == tc.suite:
        return
    if tc.variant == "replay":
        raise ValueError(f"--suite {suite}: the replay rung replays its demonstrations on their own initial states, "
                         f"so only on its own suite; valid: {tc.suite}")
    if on_libero(tc.suite) and perturbs(suite, tc.suite):
        return
    valid = [tc.suite] + (perturbations(tc.suite) if on_libero(tc.suite) else [])
    raise ValueError(f"--suite {suite}: a run of {tc.suite} is evaluated on its own suite or on a LIBERO-PRO "
                     f"perturbation of it with as many tasks; valid: {', '.join(valid)}")


def evaluate(run: str, episodes: int, seed: int, device, video: bool = False, sampler: str | None = None,
             action_steps: int | None = None, batch: int | None = None, suite: str | None = None,
             workers: int | None = None) -> dict:
    """Rollouts of a trained run on `episodes` initial states per task no demonstration started from — on LIBERO its
    fixed initial states 0 … episodes−1 (ATM's protocol) — (for the replay rung: its first `episodes`
    demonstrations per task, each from its own initial state), `batch` of a task at a time in lockstep (the outcomes
    do not depend on it; default EVAL_BATCH, LIBERO_EVAL_BATCH on LIBERO). suite: a LIBERO-PRO perturbation of the
    run's suite to evaluate on (check_eval_suite). workers: processes the tasks are spread over, each on one thread
    (default: torch's thread count, so OMP_NUM_THREADS=1 evaluates in this process); a rollout's outcome does not
    depend on which process runs it, and on CPU the simulator and the renderer use one core each."""
    import torch.multiprocessing as mp
    from tqdm import tqdm
    loaded = load_for_eval(run, suite, device)
    tc, pcfg, _, model, replays_of = loaded
    suite = tc.suite
    if replays_of is not None:   # the replay rung has as many episodes per task as it recorded
        episodes = min([episodes] + [len(v) for v in replays_of.values()])
    sampler = sampler or tc.sampler
    parse_sampler(sampler)
    action_steps = action_steps or pcfg.n_action_steps
    if model is not None:
        try:
            planner.Policy(model, n_action_steps=action_steps)
        except ValueError as e:
            raise ValueError(f"--action-steps: {e}") from None
    tasks = task_indices(suite, tc.tasks)
    workers = 1 if device.type != "cpu" else min(workers or torch.get_num_threads(), len(tasks))
    kw = dict(run=run, episodes=episodes, seed=seed, device=device, video=video, sampler=sampler,
              action_steps=action_steps, batch=batch)
    t0 = time.time()
    bar = tqdm(total=len(tasks) * episodes, desc=f"eval {tc.suite}", unit="ep")
    if workers > 1:
        with mp.get_context("spawn").Pool(workers, initializer=_eval_worker_init, initargs=(run, suite, device)) as pool:
            parts = []
            for part in pool.imap(functools.partial(_eval_worker_task, **kw), tasks):
                parts.append(part)
                bar.update(episodes)
                bar.set_postfix(task=part["name"][:20], success=part["won"].count("1"))
    else:
        parts = [evaluate_task(loaded, k, bar=bar, **kw) for k in tasks]
    bar.close()
    per_task = {p["name"]: p["won"].count("1") / len(p["won"]) for p in parts}
    return {"setting": result_setting(tc, pcfg, sampler, action_steps), "seed": tc.seed, "eval_seed": seed,
            "episodes": len(parts[0]["won"]), "tasks": per_task, "outcomes": {p["name"]: p["kinds"] for p in parts},
            "grasp_xy_cm_median": {p["name"]: p["grasp_cm"] for p in parts},
            "rollouts": {p["name"]: p["won"] for p in parts}, "mean": sum(per_task.values()) / len(per_task),
            "wall_s": round(time.time() - t0, 1), "control_steps": sum(p["steps"] for p in parts), "run": run,
            "commit": git_commit(), "train_commit": _run_commit(run),
            "finished": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def load_for_eval(run: str, suite: str | None, device) -> tuple:
    """What evaluating a run on `suite` (None: its own; else a LIBERO-PRO perturbation of it, check_eval_suite)
    reads once: (its TrainConfig with that suite, its planner config, what builds its SSI (composer_of), its planner
    in eval mode, or None for the replay rung, and the replay rung's recorded actions, or None)."""
    tc, cfgs = load_config(run)
    if suite is not None:
        check_eval_suite(tc, suite)
        tc.suite = suite
    pcfg = cfgs["planner"]
    composer = composer_of(run, cfgs, tc, device)
    model = replays_of = None
    if tc.variant == "replay":
        replays_of = load_file(os.path.join(run, "replay.pt"), "replay")
    else:
        model = planner.DAP(pcfg)
        model.load_state_dict(load_file(os.path.join(run, "planner.pt"), "planner weights"))
        model.to(device).eval()
    return tc, pcfg, composer, model, replays_of


_EVAL_RUN = None   # an eval worker process's load_for_eval(), loaded once by _eval_worker_init


def _eval_worker_init(run: str, suite: str | None, device) -> None:
    global _EVAL_RUN
    torch.set_num_threads(1)
    _EVAL_RUN = load_for_eval(run, suite, device)


def _eval_worker_task(k: int, **kw) -> dict:
    return evaluate_task(_EVAL_RUN, k, **kw)


def evaluate_task(loaded: tuple, k: int, run: str, episodes: int, seed: int, device, video: bool, sampler: str,
                  action_steps: int, batch: int | None, bar=None) -> dict:
    """evaluate()'s rollouts of task k of the run at `run` (loaded: its load_for_eval; videos go into the run): the
    task's name, which rollouts won ('1'/'0' in episode order), their failure kinds (Outcome.KINDS), the median grasp
    distance of won and failed ones, and the control steps taken."""
    tc, pcfg, composer, model, replays_of = loaded
    suite = tc.suite
    batch = batch or (LIBERO_EVAL_BATCH if on_libero(suite) else EVAL_BATCH)
    render = video or (model is not None and reads_images(pcfg))   # state and replay read no image
    name = suite_tasks(suite)[k].name
    envs = [env_module(suite).make_env(suite, k, robot=tc.robot, image_size=128, render=render)
            for _ in range(min(batch, episodes))]
    fixed = on_libero(suite) and replays_of is None
    if fixed and episodes > envs[0].n_init_states:
        raise ValueError(f"--episodes {episodes}: {suite} has {envs[0].n_init_states} initial states per task")
    results = []
    for first in range(0, episodes, len(envs)):
        ids = list(range(first, min(first + len(envs), episodes)))
        vids = [os.path.join(run, "videos", f"{name}-{i}.mp4") if video and i < 2 else None for i in ids]
        if any(vids):
            os.makedirs(os.path.join(run, "videos"), exist_ok=True)
        if replays_of is not None:
            results += replays(envs[:len(ids)], *zip(*(replays_of[name][i] for i in ids)), vids)
        else:
            results += rollouts(envs[:len(ids)], k, composer, model, tc, [eval_seed(k, i, seed) for i in ids],
                                device, vids, sampler, action_steps, ids if fixed else None)
        if bar is not None:
            bar.update(len(ids))
            bar.set_postfix(task=name[:20], success=f"{sum(ok for ok, _, _ in results)}/{len(results)}")
    for env in envs:
        env.close()
    kinds, grasps = dict.fromkeys(Outcome.KINDS, 0), {"success": [], "failed": []}
    for ok, _, outcome in results:
        kinds[outcome.kind(ok)] += 1
        if outcome.grasp_xy_cm is not None:
            grasps["success" if ok else "failed"].append(outcome.grasp_xy_cm)
    return {"name": name, "won": "".join("1" if ok else "0" for ok, _, _ in results), "kinds": kinds,
            "grasp_cm": {g: round(_median(v), 2) if v else None for g, v in grasps.items()},
            "steps": sum(n for _, n, _ in results)}


# ===============================================================================================================
# Plumbing: files, logging, demonstrations, and the commands (train, eval, table, compare, protocol, bench, the
# command line) that drive the method above.

# ---------------------------------------------------------------------------------------------------------------
# Files: every write goes to a temp name and is renamed, every read is weights_only (no code execution).

def tmp_name(path: str, suffix: str = "") -> str:
    # one temp name per process: two trainings side by side that both build the same shared SSI cache would
    # otherwise write one temp file at once, and one of them rename the other's half-written file
    return f"{path}.{os.getpid()}.tmp{suffix}"


def atomic_save(obj, path: str) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = tmp_name(path)
    torch.save(obj, tmp)
    os.replace(tmp, path)


def atomic_write_bytes(data: bytes, path: str) -> None:
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = tmp_name(path)
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def atomic_write_text(text: str, path: str) -> None:
    atomic_write_bytes(text.encode(), path)


def build_once(path: str, build) -> bool:
    """Call build(), which writes `path`, unless `path` exists. Two trainings started side by side share the
    perception modules and SSI caches: the second waits on a lock file beside `path` while the first builds it,
    then reuses it, instead of spending the same minutes again. Returns whether this process built it."""
    if os.path.exists(path):   # built already: no lock file to create, so a read-only perception folder still serves
        return False
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path + ".lock", "a") as lock:
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"waiting for another process to build {path}", flush=True)
            fcntl.flock(lock, fcntl.LOCK_EX)
        if os.path.exists(path):
            return False
        build()
        return True


def load_file(path: str, what: str = "file"):
    if not os.path.exists(path):
        raise ValueError(f"{what} {path} does not exist")
    try:
        return torch.load(path, weights_only=True, map_location="cpu")
    except Exception as e:  # truncated, foreign, or a pickle that would need code execution
        raise ValueError(f"{what} {path} cannot be read as a weights-only torch file "
                         f"({type(e).__name__}: {str(e).splitlines()[0][:120]})") from None


def git_commit() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=10,
                             cwd=os.path.dirname(os.path.abspath(__file__)))
        return out.stdout.strip() or "nogit"
    except (OSError, subprocess.SubprocessError):
        return "nogit"


# ---------------------------------------------------------------------------------------------------------------
# Logging: log.jsonl (one JSON object a line) and a loss-curve PNG drawn with OpenCV.

class RunLog:
    def __init__(self, path: str):
        self.path = path

    def write(self, **row) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps({"time": round(time.time(), 2), **row}) + "\n")

    def rows(self) -> list[dict]:
        if not os.path.exists(self.path):
            return []
        with open(self.path) as f:
            return [json.loads(line) for line in f if line.strip()]


def plot_losses(log: RunLog, path: str) -> None:
    import cv2
    curves: dict[str, list[tuple[int, float]]] = {}
    for r in log.rows():
        if "loss" in r and "stage" in r:
            curves.setdefault(r["stage"], []).append((r["step"], r["loss"]))
    if not curves:
        return
    pw, ph = 320, 200
    img = torch.full((ph * len(curves), pw, 3), 255, dtype=torch.uint8).numpy()
    for k, (stage, pts) in enumerate(curves.items()):
        steps = torch.tensor([p[0] for p in pts], dtype=torch.float32)
        ys = torch.tensor([p[1] for p in pts], dtype=torch.float32).clamp_min(1e-8).log10()
        x = 30 + (steps - steps.min()) / (steps.max() - steps.min()).clamp_min(1) * (pw - 40)
        y = ph * k + 20 + (ys.max() - ys) / (ys.max() - ys.min()).clamp_min(1e-6) * (ph - 40)
        line = torch.stack([x, y], 1).round().int().numpy().reshape(-1, 1, 2)
        cv2.polylines(img, [line], False, (40, 90, 200), 1, cv2.LINE_AA)
        cv2.putText(img, f"{stage}: log10 loss {ys.max():.2f} .. {ys.min():.2f}", (30, ph * k + 14),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    atomic_write_bytes(buf.tobytes(), path)


def plot_success(log: RunLog, path: str) -> None:
    """The learning curve's points (log rows of stage "curve") as success (0-100%) against planner steps."""
    import cv2
    pts = [(r["step"], r["success"]) for r in log.rows() if r.get("stage") == "curve"]
    if not pts:
        return
    pw, ph, x0, y0 = 360, 220, 40, 20
    img = torch.full((ph, pw, 3), 255, dtype=torch.uint8).numpy()
    last = max(p[0] for p in pts)
    xy = [(x0 + round(s / last * (pw - x0 - 15)), ph - y0 - round(v * (ph - 2 * y0))) for s, v in pts]
    for v in (0.0, 0.5, 1.0):
        y = ph - y0 - round(v * (ph - 2 * y0))
        cv2.line(img, (x0, y), (pw - 15, y), (220, 220, 220), 1)
        cv2.putText(img, f"{100 * v:.0f}%", (4, y + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.polylines(img, [torch.tensor(xy).numpy().reshape(-1, 1, 2)], False, (40, 90, 200), 1, cv2.LINE_AA)
    for p in xy:
        cv2.circle(img, p, 2, (40, 90, 200), -1)
    cv2.putText(img, f"success on held-out states, steps 0..{last}", (x0, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    atomic_write_bytes(buf.tobytes(), path)


# ---------------------------------------------------------------------------------------------------------------
# Demonstrations.

def task_indices(suite: str, tasks: int | None) -> list[int]:
    n = len(suite_tasks(suite))
    if tasks is not None and tasks > n:
        raise ValueError(f"--tasks {tasks} is more than the {n} tasks of suite {suite!r}")
    return list(range(tasks or n))


FORMATS = ("pt", "hdf5")


def robot_seed(robot: str) -> int:
    """The demonstration seed stream of an embodiment (demo_seed's `seed`): each robot's episodes start from layouts
    of their own, so videos of five other arms show fifty scenes, not the target robot's ten five times over."""
    return sim.ROBOTS.index(robot)


def collect(suite: str, robot: str, tasks: list[int], episodes: int, out: str, labels: bool = False,
            seed: int | None = None, image_size: int = 128, fmt: str = "pt") -> tuple[int, int]:
    """Records `episodes` expert rollouts per task into `out` and keeps the successful ones; returns (kept, tried).
    fmt "pt": one episode file each; "hdf5" (LIBERO suites): one LIBERO demonstration file per task (write_hdf5).
    seed: the demonstration seed stream (default: the robot's, robot_seed). On a LIBERO suite they start from fresh
    seeded placements (its evaluations from LIBERO's fixed initial states).

    Files already there are kept (an interrupted collection resumes, an HDF5 one task by task), and count as kept.
    """
    from tqdm import tqdm
    if fmt == "hdf5" and not on_libero(suite):
        raise ValueError(f"--format hdf5 writes LIBERO's demonstration files; valid suites: "
                         f"{', '.join(s for s in suite_names() if on_libero(s))} (or --format pt)")
    os.makedirs(out, exist_ok=True)
    seed = robot_seed(robot) if seed is None else seed
    kept = tried = 0
    bar = tqdm(total=len(tasks) * episodes, desc=f"collect {suite}/{robot}", unit="ep")

    def successes(k: int, name: str):
        """(its .pt file's path, episode) of each successful episode of task k; one whose .pt file exists is
        counted, not recorded again."""
        nonlocal kept, tried
        env = None
        for i in range(episodes):
            s = demo_seed(k, i, seed)
            path = os.path.join(out, f"{name}-{s}.pt")
            tried += 1
            if fmt == "pt" and os.path.exists(path):
                kept += 1
            else:
                env = env or env_module(suite).make_env(suite, k, robot=robot, image_size=image_size, seed=s)
                ep = sim.record_episode(env, s, labels=labels,
                                        extra=type(env).robomimic_record if fmt == "hdf5" else None)
                if ep["success"]:
                    kept += 1
                    if fmt == "hdf5":   # a fresh placement rebuilds the scene: each demonstration has its own
                        ep["model_file"] = env.model_xml()
                    yield path, ep
            bar.update(1)
            bar.set_postfix(kept=f"{kept}/{tried}")
        if env is not None:
            env.close()

    for k in tasks:
        task = suite_tasks(suite)[k]
        if fmt == "pt":
            for path, ep in successes(k, task.name):
                atomic_save(ep, path)
        elif os.path.exists(hdf5_path(out, task)):
            kept, tried = kept + min(episodes, len(hdf5_demos(hdf5_path(out, task)))), tried + episodes
            bar.update(episodes)
        else:
            write_hdf5(hdf5_path(out, task), (ep for _, ep in successes(k, task.name)), task)
    bar.close()
    return kept, tried


def demo_files(root: str, suite: str, robot: str, tasks: list[int], per_task: int, skip: int = 0,
               labels: bool = True) -> list[tuple[str, int]]:
    """(path, task) of the robot's kept demonstrations skip … skip+per_task−1 of each task, in seed order; too few
    is one line naming the collect command that makes them (with --labels where the caller reads labels)."""
    folder, out = robot_data(root, suite, robot), []
    for k in tasks:
        name = suite_tasks(suite)[k].name
        files = sorted((f for f in os.listdir(folder) if f.startswith(name + "-") and f.endswith(".pt")),
                       key=lambda f: int(f[len(name) + 1:-3])) if os.path.isdir(folder) else []
        if len(files) < skip + per_task:
            raise ValueError(f"{folder} holds {len(files)} demonstrations of task {name!r}, {skip + per_task} "
                             f"needed; run: python ssi.py collect --suite {suite}"
                             f"{'' if robot == 'panda' else f' --robot {robot}'}"
                             f"{' --labels' if labels else ''} --episodes {skip + per_task}")
        out += [(os.path.join(folder, f), k) for f in files[skip:skip + per_task]]
    return out


def video_split(tc: TrainConfig) -> list[tuple[str, int]]:
    """(robot, videos per task) of the perception modules' training videos: tc.videos shared evenly over
    tc.video_robots (the first ones take the remainder), or all the target robot's."""
    robots = tc.video_robots.split(",") if tc.video_robots else [tc.robot]
    q, r = divmod(tc.videos, len(robots))
    return [(robot, q + (i < r)) for i, robot in enumerate(robots)]


def robot_data(root: str, suite: str, robot: str) -> str:
    return os.path.join(root, f"{suite}_{robot}")


def perception_files(tc: TrainConfig, tasks: list[int], root: str) -> tuple[list, list]:
    """(train, test) (path, task) lists of the perception modules. Test: the target robot's tc.held_out episodes
    per task after its planner demonstrations, so every choice of videos is measured on the same target-robot
    frames. Train: each video robot's first episodes of its folder under root; the target robot's skip the test
    ones (its first tc.demos are the planner's demonstrations, as in the single-robot setting)."""
    train = []
    for robot, n in video_split(tc):
        head = min(n, tc.demos) if robot == tc.robot else n
        train += demo_files(root, tc.suite, robot, tasks, head)
        if n > head:
            train += demo_files(root, tc.suite, robot, tasks, n - head, skip=tc.demos + tc.held_out)
    test = demo_files(root, tc.suite, tc.robot, tasks, tc.held_out, skip=tc.demos)
    return train, test or train


def episodes_needed(tc: TrainConfig) -> dict[str, int]:
    """robot -> episodes per task that `train` collects: the planner's demonstrations of the target robot, and for
    a variant that learns perception its held-out test videos and every video robot's training videos."""
    need = {tc.robot: tc.demos}
    if learns_perception(tc):
        need[tc.robot] += tc.held_out
        for robot, n in video_split(tc):
            need[robot] = need.get(robot, 0) + (max(0, n - tc.demos) if robot == tc.robot else n)
    return need


def load_labelled(path: str) -> dict:
    ep = load_file(path, "episode")
    if "labels" not in ep:
        raise ValueError(f"episode {path} has no privileged labels; perception training needs episodes recorded "
                         f"with: python ssi.py collect --labels")
    return ep


def demo_ref(ref: str) -> tuple[str, str | None]:
    """A demonstration's entry in demo_files' or hdf5_files' list -> (its file, its name in an HDF5 file or None)."""
    if ".hdf5#" in ref:
        path, _, demo = ref.rpartition("#")
        return path, demo
    return ref, None


def load_episode(ref: str, suite: str, task: int) -> dict:
    """A demonstration by its entry: an episode file, or one demonstration of a LIBERO file ("<file>.hdf5#<demo>")."""
    path, demo = demo_ref(ref)
    return read_hdf5(path, suite_tasks(suite)[task], suite, [demo])[0] if demo else load_file(path, "episode")


# ---------------------------------------------------------------------------------------------------------------
# LIBERO's demonstration files (robomimic's HDF5 layout), read and written as they are: no conversion step. What
# comes from LIBERO (its scripts/create_dataset.py, which made the released datasets): one file per task,
# <LIBERO's task name>_demo.hdf5, in a folder per suite; group "data" with the attributes env_name, problem_info
# (JSON: problem_name, domain_name, language_instruction), macros_image_convention, bddl_file_name,
# bddl_file_content, env_args (JSON: type 1, env_name, problem_name, bddl_file, env_kwargs), num_demos and total
# (steps); per demonstration "data/demo_<i>" the datasets actions (T, 7), states (T, 1 + nq + nv: robosuite's
# flattened MuJoCo state), rewards and dones (uint8, 1 at the last step), obs/agentview_rgb and
# obs/eye_in_hand_rgb (T, H, W, 3) uint8, upside down under robosuite's default "opengl" image convention (rows
# flipped; "opencv" stores them upright), the robot's obs (libero_env.robomimic_proprio), and the attributes
# num_samples, model_file (the scene's MJCF) and init_state (states[0]). The released files record each
# observation after its step's action; ours before it, as sim.record_episode pairs them.

def _h5py():
    try:
        import h5py
    except ImportError:
        raise ValueError("LIBERO's HDF5 demonstration files need h5py: pip install h5py") from None
    return h5py


def hdf5_path(folder: str, task) -> str:
    return os.path.join(folder, f"{task.libero_name}_demo.hdf5")


def _open_hdf5(path: str):
    try:
        return _h5py().File(path, "r")
    except OSError as e:
        raise ValueError(f"{path} cannot be read as an HDF5 file ({str(e).splitlines()[0][:120]})") from None


def hdf5_demos(path: str) -> list[str]:
    """The demonstrations of a LIBERO file, in order (demo_0, demo_1, ..., demo_10)."""
    with _open_hdf5(path) as f:
        if "data" not in f:
            raise ValueError(f"{path} has no group 'data': not a LIBERO demonstration file")
        return sorted(f["data"], key=lambda k: (len(k), k))


def read_hdf5(path: str, task, suite: str, demos: list[str] | None = None) -> list[dict]:
    """Demonstrations of `task` (a libero_env.LiberoTask) from its LIBERO file (default: all) as episode dicts of
    sim.record_episode's form: frames upright (PNG bytes), the proprio from the robot's obs, the actions as stored.
    The instruction is the task's (the env's at evaluation; the file's is its BDDL wording). An HDF5 file holds no
    privileged "state" (its MuJoCo states name no objects without LIBERO's model) and no seed; "extra" keeps its
    MuJoCo states and finger joints, what write_hdf5 writes back beside the rest."""
    import libero_env
    names = demos or hdf5_demos(path)
    out = []
    with _open_hdf5(path) as f:
        upside_down = str(f["data"].attrs.get("macros_image_convention", "opengl")) != "opencv"
        views = list(libero_env.CAMERAS)
        for name in names:
            try:
                g = f["data"][name]
                obs = {k: torch.from_numpy(g["obs"][k][()]) for k in
                       ("ee_pos", "ee_ori", "gripper_states", "joint_states", *[f"{v}_rgb" for v in views])}
                actions, rewards = torch.from_numpy(g["actions"][()]), torch.from_numpy(g["rewards"][()])
                states = torch.from_numpy(g["states"][()])
            except KeyError as e:
                raise ValueError(f"{path}: demonstration {name!r} is not in LIBERO's layout "
                                 f"({str(e).strip(chr(34))[:120]})") from None
            rgb = torch.stack([obs[f"{v}_rgb"] for v in views], 1)                      # (T, V, H, W, 3)
            rgb = rgb.flip(2) if upside_down else rgb
            out.append({"suite": suite, "task": task.name, "instruction": task.instruction, "robot": "panda",
                        "success": bool(rewards[-1] > 0), "cameras": views, "image_size": rgb.shape[2],
                        "objects": list(task.objects), "rgb": [[sim.encode_png(x) for x in t] for t in rgb],
                        "proprio": libero_env.robomimic_proprio(obs), "actions": actions.float(),
                        "extra": {"states": states.double(), "gripper_states": obs["gripper_states"].double()}})
    return out


def write_hdf5(path: str, episodes, task) -> int:
    """Writes LIBERO's demonstration file of `task` (a libero_env.LiberoTask) from episodes recorded with
    extra=LiberoEnv.robomimic_record (an iterable, written one by one), atomically; returns how many it holds."""
    import libero_env
    h5py = _h5py()
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    tmp = tmp_name(path, ".hdf5")
    total = n = size = 0
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        for n, ep in enumerate(episodes, 1):
            g = data.create_group(f"demo_{n - 1}")
            T, rgb = len(ep["actions"]), sim.decode_rgb(ep).flip(2)                  # upside down, as LIBERO's
            for k, v in libero_env.robomimic_obs(ep["proprio"], ep["extra"]["gripper_states"]).items():
                g.create_dataset(f"obs/{k}", data=v.numpy())
            for v, cam in enumerate(ep["cameras"]):
                g.create_dataset(f"obs/{cam}_rgb", data=rgb[:, v].contiguous().numpy(), compression="gzip")
            end = torch.zeros(T, dtype=torch.uint8)
            end[-1] = 1
            g.create_dataset("actions", data=ep["actions"].numpy())
            g.create_dataset("states", data=ep["extra"]["states"].numpy())
            g.create_dataset("rewards", data=(end * ep["success"]).numpy())
            g.create_dataset("dones", data=end.numpy())
            g.attrs["num_samples"], g.attrs["init_state"] = T, ep["extra"]["states"][0].numpy()
            if ep.get("model_file"):
                g.attrs["model_file"] = ep["model_file"]
            total += T
            size = ep["image_size"]
        cameras = [libero_env.CAMERAS[c] for c in libero_env.CFG.cameras]
        kwargs = {"bddl_file_name": task.bddl, "robots": ["Panda"], "control_freq": 20, "camera_names": cameras,
                  **({"camera_heights": size, "camera_widths": size} if size else {})}
        data.attrs["env_name"] = task.problem
        data.attrs["problem_info"] = json.dumps({"problem_name": task.problem, "domain_name": "robosuite",
                                                 "language_instruction": task.wording})
        data.attrs["macros_image_convention"] = "opengl"
        data.attrs["bddl_file_name"] = task.bddl
        if os.path.exists(task.bddl):
            with open(task.bddl) as b:
                data.attrs["bddl_file_content"] = b.read()
        data.attrs["env_args"] = json.dumps({"type": 1, "env_name": task.problem, "problem_name": task.problem,
                                             "bddl_file": task.bddl, "env_kwargs": kwargs})
        data.attrs["num_demos"], data.attrs["total"] = n, total
    os.replace(tmp, path)
    return n


def hdf5_files(folder: str, suite: str, tasks: list[int], per_task: int) -> list[tuple[str, int]]:
    """("<file>.hdf5#<demo>", task) of the first per_task demonstrations of each task in its LIBERO file in folder
    (or in folder/<suite>, as LIBERO's dataset folder keeps them)."""
    out = []
    for k in tasks:
        task = suite_tasks(suite)[k]
        paths = [hdf5_path(d, task) for d in (folder, os.path.join(folder, suite))]
        path = next((p for p in paths if os.path.exists(p)), None)
        if path is None:
            raise ValueError(f"--hdf5 {folder}: no {os.path.basename(paths[0])} (task {k} of {suite}) there or in "
                             f"{suite}/; name LIBERO's dataset folder of the suite, or write one: "
                             f"python ssi.py collect --suite {suite} --format hdf5 --out {folder}")
        demos = hdf5_demos(path)
        if len(demos) < per_task:
            raise ValueError(f"{path} holds {len(demos)} demonstrations, {per_task} needed (--demos {per_task})")
        out += [(f"{path}#{d}", k) for d in demos[:per_task]]
    return out


def cmd_collect(a) -> int:
    out = a.out or robot_data("data", a.suite, a.robot)
    kept, tried = collect(a.suite, a.robot, task_indices(a.suite, a.tasks), a.episodes, out, a.labels, a.seed,
                          a.image_size, a.format)
    size = sum(os.path.getsize(os.path.join(out, f)) for f in os.listdir(out) if f.endswith((".pt", ".hdf5")))
    print(f"{out}: {size / 2 ** 20:.1f} MiB")
    print(f"expert success: {kept}/{tried}")
    return 0


# ---------------------------------------------------------------------------------------------------------------
# `train`: collect → depth → layout → motion → planner. Perception is trained once per suite, robot, preset, task
# set and demonstration files (it never sees actions, so every planner variant and seed shares it) under
# runs/_perception/, and copied into each run folder.

CACHE_VERSION = 3   # a cache of another version is rebuilt, not misread
PERCEPTION_FIELDS = ("suite", "robot", "preset", "videos", "video_robots", "held_out", "depth_steps", "layout_steps",
                     "motion_steps", "perception_batch", "frame_stride", "motion_stride", "motion_size", "text_backend")


def files_key(files: list[tuple[str, int]]) -> str:
    """The episode files' folders, names and sizes, hashed: re-collected demonstrations get new perception weights
    and SSI caches instead of silently reusing those made from the old ones (the folder names the robot)."""
    names = [(os.path.basename(os.path.dirname(p)), os.path.basename(p), os.path.getsize(demo_ref(p)[0]))
             for p, _ in files]
    return hashlib.sha1(json.dumps(names).encode()).hexdigest()[:10]


def perception_dir(tc: TrainConfig, tasks: list[int], root: str) -> str:
    """One folder per perception setting: what it was trained from and how (a hash of those fields and files),
    named by the suite and the robots whose videos it learnt from."""
    try:
        files = [f for part in perception_files(tc, tasks, root) for f in part]
    except ValueError:    # a planner of RGB only (dp) may run on fewer episodes than perception needs
        files = []
    key = json.dumps([getattr(tc, f) for f in PERCEPTION_FIELDS] + [len(tasks), files_key(files)])
    robots = "+".join(robot for robot, _ in video_split(tc))
    return os.path.join("runs", "_perception", f"{tc.suite}-{robots}-{hashlib.sha1(key.encode()).hexdigest()[:10]}")


def run_perception_stage(stage: str, tc: TrainConfig, cfgs: dict, root: str, tasks: list[int], device) -> None:
    pdir = perception_dir(tc, tasks, root)
    path = os.path.join(pdir, f"{stage}.pt")
    if not build_once(path, lambda: train_perception_stage(stage, tc, cfgs, root, tasks, device, path)):
        print(f"{stage}: reusing {path}")


def train_perception_stage(stage: str, tc: TrainConfig, cfgs: dict, root: str, tasks: list[int], device,
                           path: str) -> None:
    log = RunLog(os.path.join(os.path.dirname(path), "log.jsonl"))
    train_files, test_files = perception_files(tc, tasks, root)
    t0 = time.time()
    if stage in ("depth", "layout"):
        train, test = frame_set(train_files, tc.frame_stride), frame_set(test_files, tc.frame_stride)
        fn = train_depth if stage == "depth" else train_layout
        model, figures = fn(tc, cfgs[stage], train, test, device, log)
    else:
        train, test = track_windows(train_files, tc), track_windows(test_files, tc)
        model, figures = train_motion(tc, cfgs["motion"], train, test, device, log)
        figures["sampling"] = sampling_figures(test_files, tc)
    figures["train_s"] = round(time.time() - t0, 1)
    print(f"{stage}: {json.dumps(figures)}")
    log.write(stage=stage, figures=figures)
    save_module(model.cpu(), cfgs[stage], path)


def composer_of(run: str, cfgs: dict, tc: TrainConfig, device) -> PerceptionComposer | OracleComposer | None:
    """What builds a run's SSI: its trained perception modules, the oracle's labels, or nothing (dp, state)."""
    pcfg = cfgs["planner"]
    if tc.variant == "oracle":
        return OracleComposer(pcfg.n_points, pcfg.depth_size, pcfg.track_horizon, sampling_of(tc.variant))
    return load_perception(run, cfgs, tc, sampling_of(tc.variant), device) if reads_ssi(pcfg) else None


def load_perception(run: str, cfgs: dict, tc: TrainConfig, sampling: str, device) -> PerceptionComposer:
    nets = [load_module(cls, cfgs[name], os.path.join(run, f"{name}.pt"))
            for name, cls in (("depth", depth.DepthNet), ("layout", layout.Localiser), ("motion", motion.TrackTransformer))]
    return PerceptionComposer(*nets, n_points=cfgs["planner"].n_points, sampling=sampling,
                              boxes_per_phrase=tc.boxes_per_phrase, text_backend=tc.text_backend).to(device)


def train_config(a) -> tuple[TrainConfig, dict]:
    """`train`'s flags → the run's TrainConfig and module configs (all stored in its config.json)."""
    tc = TrainConfig(suite=a.suite, robot=a.robot, tasks=a.tasks, demos=a.demos, variant=a.variant,
                     preset=a.preset, seed=a.seed, actions=a.actions, proprio=a.proprio)
    for field in ("steps", "batch", "videos", "curve_every", "curve_episodes"):
        if getattr(a, field):
            setattr(tc, field, getattr(a, field))
    if a.perception_steps:
        tc.depth_steps = tc.layout_steps = tc.motion_steps = a.perception_steps
    if a.video_robots and a.video_robots != [tc.robot]:   # the target's own videos are the default, one setting
        tc.video_robots = ",".join(a.video_robots)
    if a.shift is not None:
        tc.shift = a.shift / 128
    if a.state_shift is not None:
        tc.state_shift = a.state_shift
    cfgs = module_configs(tc)
    if on_libero(tc.suite) and tc.variant == "oracle":
        raise ValueError(f"--variant oracle reads exact tracks of the scripted expert's next steps from any state "
                         f"(env.expert_tracks), which libero_env does not offer; valid on LIBERO suites: "
                         f"{', '.join(v for v in VARIANTS if v != 'oracle')}")
    for flag, v in (("--start-span", a.start_span), ("--start-fit", a.start_fit)):
        if v and tc.variant != "state":
            raise ValueError(f"{flag} {v} scales the privileged state, which --variant {tc.variant} "
                             f"does not read; valid only with --variant state")
    if a.proprio != TrainConfig.proprio and tc.variant == "replay":
        raise ValueError(f"--proprio {a.proprio} sets what a planner reads; --variant replay trains none; valid "
                         f"with {', '.join(v for v in VARIANTS if v != 'replay')}")
    if a.points and not cfgs["planner"].use_tracks:
        tracked = ", ".join(v for v in VARIANTS if VARIANT_INPUTS[v].get("use_tracks"))
        raise ValueError(f"--points {a.points} sets how many points are tracked, which --variant {tc.variant} does "
                         f"not read; valid with {tracked}")
    chosen = {k: v for k, v in (("down_dims", a.unet), ("grid", a.grid), ("keypoints", a.keypoints), ("lr", a.lr),
                                ("n_points", a.points), ("start_span", a.start_span), ("start_fit", a.start_fit))
              if v is not None}
    if a.bf16 is not None:
        chosen["bf16"] = a.bf16
    if chosen:
        cfgs["planner"] = planner.PlannerConfig(**{**asdict(cfgs["planner"]), **chosen})
    return tc, cfgs


# What the variants that read no SSI need beyond RGB, proprio and actions, and LIBERO's HDF5 files lack: its MuJoCo
# states give no object poses without LIBERO's model, and its demonstrations start from no seeded placement.
HDF5_LACKS = {"state": "privileged object state", "replay": "seed (its placement)"}


def cmd_train(a) -> int:
    import shutil
    run = a.out or os.path.join("runs", f"{a.suite}-{a.variant}-{a.seed}")
    if os.path.exists(run) and not os.path.isdir(run):
        raise ValueError(f"--out {run}: a file, not a folder; name a new or existing run folder")
    if a.resume:
        tc, cfgs = load_config(run)
        tc.steps = a.steps or tc.steps
    else:
        if os.path.exists(os.path.join(run, "config.json")) and a.stage in ("all", "planner"):
            raise ValueError(f"run folder {run} exists: pass --resume to continue it, or --out for a new run")
        tc, cfgs = train_config(a)
    if a.hdf5 and not on_libero(tc.suite):
        raise ValueError(f"--hdf5 reads LIBERO's demonstration files; valid suites: "
                         f"{', '.join(s for s in suite_names() if on_libero(s))}")
    if a.hdf5 and tc.variant in HDF5_LACKS:
        raise ValueError(f"--variant {tc.variant} needs each demonstration's {HDF5_LACKS[tc.variant]}, which LIBERO's "
                         f"HDF5 files do not hold; valid with --hdf5: dp (or collect the suite and train without it)")
    device = torch.device(a.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda: no CUDA device is available here; valid: cpu")
    rank, world = distributed()
    tasks = task_indices(tc.suite, tc.tasks)
    files = hdf5_files(a.hdf5, tc.suite, tasks, tc.demos) if a.hdf5 else None   # before a run folder is made
    stages = ["collect", "depth", "layout", "motion", "planner"] if a.stage == "all" else [a.stage]
    if a.stage == "all" and not learns_perception(tc):
        stages = ["collect", "planner"]   # dp reads RGB + proprio, state no image, oracle labels: no perception
    if tc.variant == "replay":
        stages = [s for s in stages if s == "collect"] + ["replay"]
    if a.hdf5:
        stages = [s for s in stages if s != "collect"]
    t_start = time.time()
    if rank == 0:
        os.makedirs(run, exist_ok=True)
        save_config(run, tc, cfgs, a.resume)
        for stage in stages:
            if stage == "collect":
                for robot, n in episodes_needed(tc).items():
                    kept, tried = collect(tc.suite, robot, tasks, n, robot_data(a.data, tc.suite, robot),
                                          labels=needs_labels(tc))
                    print(f"expert success{'' if robot == tc.robot else f' ({robot} videos)'}: {kept}/{tried}")
            elif stage in ("depth", "layout", "motion"):
                run_perception_stage(stage, tc, cfgs, a.data, tasks, device)
            elif stage == "replay":   # the run keeps what it replays: each demonstration's seed and actions
                eps = [load_file(path, "episode")
                       for path, _ in demo_files(a.data, tc.suite, tc.robot, tasks, tc.demos)]
                atomic_save({t.name: [(e["seed"], e["actions"]) for e in eps if e["task"] == t.name]
                             for t in (suite_tasks(tc.suite)[k] for k in tasks)}, os.path.join(run, "replay.pt"))
        if "planner" in stages and learns_perception(tc):
            pdir = perception_dir(tc, tasks, a.data)
            for name in ("depth", "layout", "motion"):
                src = os.path.join(pdir, f"{name}.pt")
                if not os.path.exists(src):
                    raise ValueError(f"{src} is missing: train it first with --stage {name}")
                dst = os.path.join(run, f"{name}.pt")
                tmp = tmp_name(dst)
                shutil.copyfile(src, tmp)
                os.replace(tmp, dst)
    barrier()
    if "planner" in stages:
        pcfg = cfgs["planner"]
        files = files or demo_files(a.data, tc.suite, tc.robot, tasks, tc.demos, labels=needs_labels(tc))
        reads = "oracle" if tc.variant == "oracle" else sampling_of(tc.variant) if reads_ssi(pcfg) else \
            "state" if pcfg.state_dim else "rgb"
        cache_path = os.path.join(perception_dir(tc, tasks, a.data), f"ssi{CACHE_VERSION}-{reads}"
                                  f"-d{tc.demos}-s{tc.seed}-{pcfg.image_size}{f'-p{pcfg.n_points}' if pcfg.use_tracks else ''}"
                                  f"-{files_key(files)}.pt")
        def build_cache():
            atomic_save(build_ssi_cache(composer_of(run, cfgs, tc, device), files, tc.suite, pcfg, device, tc.seed,
                                        tc.text_backend),
                        cache_path)
        if rank == 0:
            build_once(cache_path, build_cache)
        barrier()
        cache = load_file(cache_path, "SSI cache")
        if tc.actions != "delta":   # the cache keeps the recorded deltas: every variant and seed shares it
            cache["actions"] = target_actions(cache["actions"], cache["proprio"],
                                              env_module(tc.suite).CFG.pos_scale)
        log = RunLog(os.path.join(run, "log.jsonl"))
        curve = tc.curve_every and rank == 0
        composer = composer_of(run, cfgs, tc, device) if curve else None
        train_planner(tc, pcfg, cache, run, device, log, a.resume, composer)
        if rank == 0:
            plot_losses(log, os.path.join(run, "loss.png"))
            plot_success(log, os.path.join(run, "success.png"))
            log.write(stage="train", wall_s=round(time.time() - t_start, 1))
            print(f"trained {run} in {time.time() - t_start:.0f} s; evaluate with: python ssi.py eval --run {run}")
    return 0


# ---------------------------------------------------------------------------------------------------------------
# `eval`: the success table, the run's eval files, LeRobot's eval_info.json and the result file.

def _run_commit(run: str) -> str:
    with open(os.path.join(run, "config.json")) as f:
        return json.load(f).get("commit", "nogit")


def _median(v: list) -> float:
    return float(torch.tensor(v).median())


def success_table(result: dict) -> str:
    """Success per task and the mean; with outcomes, the failures by kind and the grasp error (Outcome)."""
    kinds = Outcome.KINDS[1:]
    lines = ["| task | success | " + " | ".join(f"failed: {k}" for k in kinds) + " | grasp xy error cm, success / failed |",
             "|---|---|" + "---|" * (len(kinds) + 1)]
    outcomes, grasp = result.get("outcomes", {}), result.get("grasp_xy_cm_median", {})
    for name, s in result["tasks"].items():
        n = outcomes.get(name, {})
        cm = grasp.get(name, {})
        cm = " / ".join("—" if cm.get(k) is None else f"{cm[k]:.1f}" for k in ("success", "failed"))
        lines.append(f"| {name} | {100 * s:.0f}% | " + " | ".join(str(n.get(k, "—")) for k in kinds) + f" | {cm} |")
    total = {k: sum(n.get(k, 0) for n in outcomes.values()) if outcomes else "—" for k in kinds}
    lines.append(f"| **mean** | **{100 * result['mean']:.1f}%** | " + " | ".join(str(total[k]) for k in kinds) + " | |")
    n = result["episodes"] * len(result["tasks"])
    # rollouts only: the difference of two such means has √2 times this error, and training seeds add their own
    lines.append(f"\n{n} rollouts; standard error of the mean ±{100 * rollout_stderr(result['mean'], n):.1f} points")
    return "\n".join(lines)


def rollout_stderr(p: float, n: int) -> float:
    """The binomial standard error of a success rate p measured over n rollouts."""
    return math.sqrt(p * (1 - p) / n)


def cmd_eval(a) -> int:
    if not os.path.isdir(a.run):
        raise ValueError(f"--run {a.run}: no such run folder (runs are made by python ssi.py train)")
    result = evaluate(a.run, a.episodes, a.seed, torch.device(a.device), a.video, a.sampler, a.action_steps,
                      a.batch, a.suite, a.workers)
    print(success_table(result))
    tc, cfgs = load_config(a.run)
    st, own = result["setting"], result_setting(tc, cfgs["planner"])
    # another suite's, sampler's or action steps' than the run's own: its own file (compare reads eval-<seed>.json)
    tags = "".join(f"-a{v}" if k == "action_steps" else f"-{v}" for k, v in st.items()
                   if k in ("suite", "sampler", "action_steps") and v != own[k])
    base = os.path.join(a.run, f"eval-{a.seed}{tags}")
    atomic_write_text(json.dumps(result, indent=1) + "\n", base + ".json")
    atomic_write_text("task,success\n" + "".join(f"{k},{v}\n" for k, v in result["tasks"].items()), base + ".csv")
    info = os.path.join(a.run, "eval_info.json")
    atomic_write_text(json.dumps(eval_info(result), indent=1) + "\n", info)
    print(f"wrote {base}.json, {base}.csv, {info} and {write_result(result, a.results)}")
    return 0


def eval_info(result: dict) -> dict:
    """The evaluation in LeRobot's eval_info.json schema (per_task, per_group, overall), so tools that read
    LeRobot evaluations read this one."""
    suite, names = result["setting"]["suite"], [t.name for t in suite_tasks(result["setting"]["suite"])]
    per_task = [{"task_group": suite, "task_id": names.index(name),
                 "metrics": {"successes": [c == "1" for c in won]}} for name, won in result["rollouts"].items()]
    n = sum(len(t["metrics"]["successes"]) for t in per_task)
    pc = 100 * sum(sum(t["metrics"]["successes"]) for t in per_task) / n
    return {"per_task": per_task, "per_group": {suite: {"pc_success": pc, "n_episodes": n}},
            "overall": {"pc_success": pc, "n_episodes": n, "eval_s": result["wall_s"],
                        "eval_ep_s": round(result["wall_s"] / n, 3)}}


# ---------------------------------------------------------------------------------------------------------------
# Results: one JSON per (setting, training seed, evaluation seed) under results/. A result stores its whole setting
# — what was trained and how it was evaluated — and is named by the setting's hash, so results of different settings
# never share a file and a changed default renames nothing. Tables are built from these files only, so a protocol
# may be stopped and resumed at any cell, and every cell says how many training seeds and rollouts it holds.

SETTING = ("suite", "variant", "robot", "tasks", "demos", "steps", "batch", "lr", "preset", "actions", "unet",
           "grid", "keypoints", "points", "proprio", "shift", "state_shift", "start_span", "start_fit", "sampler",
           "action_steps", "perception")   # a row's tags read in this order


def unet_name(down_dims) -> str:
    """The planner U-Net's channels per level, as results record them: (32, 64, 128) -> '32-64-128'."""
    return "-".join(map(str, down_dims))


def perception_name(tc: TrainConfig) -> str:
    """The perception training budgets the variant's planner read, e.g. 'depth500-layout750-motion7000', and the
    videos when they are not the target robot's ten ('…-videos:arx5×10,ur5×10'); 'none' for one that reads no SSI
    (dp, state, replay), 'oracle' for the oracle's privileged labels."""
    if tc.variant == "oracle":
        return "oracle"
    if not reads_ssi(module_configs(tc)["planner"]):
        return "none"
    name = f"depth{tc.depth_steps}-layout{tc.layout_steps}-motion{tc.motion_steps}"
    split = video_split(tc)
    if split != [(tc.robot, TrainConfig.videos)]:   # videos other than the target robot's own ten
        name += "-videos:" + ",".join(f"{robot}×{n}" for robot, n in split)
    return name


def result_setting(tc: TrainConfig, pcfg, sampler: str | None = None, action_steps: int | None = None) -> dict:
    """The setting of a run evaluated with `sampler` and `action_steps` (default: the run's own)."""
    st = {"suite": tc.suite, "variant": tc.variant, "robot": tc.robot, "tasks": len(task_indices(tc.suite, tc.tasks)),
          "demos": tc.demos, "steps": tc.steps, "batch": tc.batch, "lr": pcfg.lr, "preset": tc.preset,
          "actions": tc.actions, "unet": unet_name(pcfg.down_dims), "grid": pcfg.grid, "keypoints": pcfg.keypoints,
          "points": pcfg.n_points, "proprio": tc.proprio, "shift": tc.shift, "state_shift": tc.state_shift,
          "start_span": pcfg.start_span, "start_fit": pcfg.start_fit,
          "sampler": sampler or tc.sampler, "action_steps": action_steps or pcfg.n_action_steps,
          "perception": perception_name(tc)}
    return {k: st[k] for k in SETTING}


def default_setting(suite: str, variant: str, preset: str = "cpu") -> dict:
    """What `train` and `eval` run for a suite, variant and preset when given no other flag."""
    tc = TrainConfig(suite=suite, variant=variant, preset=preset)
    return result_setting(tc, module_configs(tc)["planner"])


def setting_key(setting: dict) -> str:
    return hashlib.sha1(json.dumps(setting, sort_keys=True).encode()).hexdigest()[:8]


def result_path(result: dict, folder: str = "results") -> str:
    """<suite>-<variant>-<training seed>-e<evaluation seed>-<setting key>.json"""
    st = result["setting"]
    return os.path.join(folder, f"{st['suite']}-{st['variant']}-{result['seed']}-e{result['eval_seed']}-"
                                f"{setting_key(st)}.json")


def write_result(result: dict, folder: str = "results") -> str:
    path = result_path(result, folder)
    atomic_write_text(json.dumps(result, indent=1) + "\n", path)
    return path


TAG_NAMES = {"tasks": lambda v: f"{v} task{'s' * (v != 1)}", "demos": "{} demos", "steps": "{} steps", "batch": "batch {}",
             "lr": "lr {:g}", "preset": "{} preset", "robot": "{}", "unet": "{} unet", "grid": "{0}×{0} grid",
             "keypoints": "{} keypoints", "points": "{} track points",
             "proprio": lambda v: {"all": "all proprio", "gripper": "gripper-only proprio", "none": "no proprio"}[v],
             "sampler": "{} sampler", "action_steps": "{} actions per chunk", "actions": "{} actions"}


def setting_tags(setting: dict) -> dict[str, str]:
    """What sets a setting apart from its suite's and variant's defaults (those of its preset), by field, e.g.
    {'steps': '10000 steps', 'grid': '8×8 grid'}."""
    default = default_setting(setting["suite"], setting["variant"], setting["preset"])
    name = {**TAG_NAMES, "shift": lambda v: f"{128 * v:g} px image shift",
            "state_shift": lambda v: f"±{100 * v:g} cm state shift",
            "start_span": lambda v: f"positions over the starts (≥ {100 * v:g} cm)" if v else
            "positions over every step",
            "start_fit": lambda v: {"task": "start spread within each task", "suite": "start spread over the suite"}[v],
            "perception": lambda v: f"{v} perception"}
    unread = UNREAD.get(setting["variant"], ("state_shift", "start_span", "start_fit"))
    if not setting["start_span"]:
        unread += ("start_fit",)                 # positions over every step have no start spread
    return {k: (name[k](v) if callable(name[k]) else name[k].format(v)) for k, v in setting.items()
            if k not in ("suite", "variant", *unread) and v != default[k]}


# what a variant never reads, so that it does not tag its rows: replay trains and samples nothing, state reads no
# image, and only state reads the state shift and the start span and fit
UNREAD = {"replay": ("steps", "batch", "lr", "preset", "actions", "unet", "grid", "keypoints", "points", "proprio",
                     "shift", "state_shift", "start_span", "start_fit", "sampler", "action_steps"),
          "state": ("shift",)}


def load_results(folder: str = "results") -> list[dict]:
    """Every result in `folder`, oldest first (by the time it records)."""
    out = []
    for f in sorted(os.listdir(folder)) if os.path.isdir(folder) else []:
        if f.endswith(".json"):
            r = load_json(os.path.join(folder, f))
            if "setting" not in r:
                raise ValueError(f"{folder}/{f} is not a result file (it has no setting); results are written by "
                                 f"python ssi.py eval")
            out.append(r)
    return sorted(out, key=lambda r: r.get("finished", ""))


def load_json(path: str) -> dict:
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({type(e).__name__}: {e})") from None


def _pooled(evals: dict[int, dict], task: str | None = None) -> float:
    """One training seed's success in %, its evaluation seeds' results pooled by rollouts: over all its tasks, or
    over one task's episodes."""
    if task is None:
        return 100 * sum(r["mean"] * len(r["tasks"]) * r["episodes"] for r in evals.values()) / \
            sum(len(r["tasks"]) * r["episodes"] for r in evals.values())
    return 100 * sum(r["tasks"][task] * r["episodes"] for r in evals.values()) / sum(r["episodes"] for r in
                                                                                     evals.values())


def result_cells(results: list[dict]) -> dict[tuple[str, str, str], dict[int, dict[int, dict]]]:
    """(row setting, row variant, suite) -> training seed -> evaluation seed -> result. A row is the tags that set
    a setting apart from the defaults (setting_tags), the perception budgets an SSI planner read named with its
    variant; a seed evaluated twice counts once (its newest result)."""
    cells: dict = {}
    for r in results:
        st = r["setting"]
        if on_libero(st["suite"]):   # the tables' columns are the home suites: LIBERO's would need LIBERO to read
            continue
        tags = setting_tags(st)
        perception = tags.pop("perception", None)
        variant = st["variant"] + (f" ({perception})" if perception else "")
        cells.setdefault((", ".join(tags.values()), variant, st["suite"]), {}).setdefault(r["seed"], {})[
            r["eval_seed"]] = r
    return cells


def _row_order(keys) -> list:
    order = {v: i for i, v in enumerate(VARIANTS)}
    return sorted(keys, key=lambda k: (k[0] != "", k[0], order.get(k[1].split(" ")[0], len(order)), k[1]))


PAPER = {"ssi": 80.4, "dp": 54.5, "atm": 65.7, "motion+depth": 76.9, "motion+layout": 77.1}   # LIBERO, four suites


def cell_stats(evals: list[dict]) -> tuple[float, float, int, int]:
    """(mean, sd over training seeds, training seeds, rollouts) of one cell's training seeds."""
    xs = [_pooled(e) for e in evals]
    m = sum(xs) / len(xs)
    sd = (sum((x - m) ** 2 for x in xs) / max(1, len(xs) - 1)) ** 0.5
    return m, sd, len(xs), sum(len(r["tasks"]) * r["episodes"] for e in evals for r in e.values())


def cell_text(evals: list[dict]) -> str:
    """One cell as the tables print it, e.g. '52.2 ± 3.4 (n=3, 1800 rollouts)'."""
    m, sd, n, rollouts = cell_stats(evals)
    return f"{m:.1f}{f' ± {sd:.1f}' if n > 1 else ''} (n={n}, {rollouts} rollouts)"


def results_table(folder: str = "results", by_task: str | None = None) -> str:
    """Markdown: success per (setting, variant) row and suite, mean ± sd over training seeds, each training seed
    pooled over its evaluation seeds' rollouts; the mean over the four suites where a row has all four, beside the
    paper's LIBERO average. by_task="<suite>": that suite's rows task by task, each task pooled the same way."""
    results = load_results(folder)
    cells = result_cells(results)
    suites = [s for s in sim.SUITES if any(k[2] == s for k in cells) and by_task in (None, s)]
    if not suites:
        return f"no {by_task + ' ' if by_task else ''}results in {folder}/ yet: run python ssi.py protocol" + \
            (f" --suite {by_task}" if by_task else "")
    keys = _row_order({k[:2] for k in cells if k[2] in suites})
    if by_task:
        tasks = [t.name for t in sim.SUITES[by_task]]
        lines = ["| setting | variant | " + " | ".join(t.removeprefix(by_task + "_") for t in tasks) + " | mean |",
                 "|---|---|" + "---|" * (len(tasks) + 1)]
        for setting, v in keys:
            evals = list(cells[(setting, v, by_task)].values())
            row = []
            for t in tasks + [None]:
                xs = [_pooled(e, t) for e in evals if t is None or all(t in r["tasks"] for r in e.values())]
                row.append(f"{sum(xs) / len(xs):.1f}" if xs else "—")
            lines.append(f"| {setting or 'defaults'} | {v} | " + " | ".join(row) + " |")
        return "\n".join(lines)
    four = len(suites) == len(sim.SUITES)
    lines = ["| setting | variant | " + " | ".join(suites) + (" | mean | paper |" if four else " |"),
             "|---|---|" + "---|" * (len(suites) + 2 * four)]
    for setting, v in keys:
        row, means = [], []
        for s in suites:
            evals = list(cells.get((setting, v, s), {}).values())
            if not evals:
                row.append("—")
                continue
            means.append(cell_stats(evals)[0])
            row.append(cell_text(evals))
        if four:
            row.append(f"**{sum(means) / 4:.1f}**" if len(means) == 4 else "—")
            row.append(f"{PAPER[v]:.1f}" if v in PAPER and len(means) == 4 else "—")
        lines.append(f"| {setting or 'defaults'} | {v} | " + " | ".join(row) + " |")
    return "\n".join(lines)


def headline_row(cells: dict) -> str | None:
    """The setting row where ssi and dp both have all four suites, with the most rollouts (None if none has)."""
    def rollouts(setting):
        return sum(cell_stats(list(cells[(setting, v, s)].values()))[3] for v in ("ssi", "dp") for s in sim.SUITES)
    rows = [k[0] for k in cells if k[1] == "ssi" and all((k[0], v, s) in cells for v in ("ssi", "dp")
                                                          for s in sim.SUITES)]
    return max(sorted(set(rows)), key=rollouts) if rows else None


LADDER = ("replay", "state", "oracle", "ssi", "ssi-only", "dp")   # the ceiling ladder, top rung first


def ladder_table(cells: dict, suite: str = "spatial", long_steps: int = 10000) -> str | None:
    """Markdown: the ceiling ladder on all of a suite's tasks, at the default planner budget and at `long_steps` —
    each rung's success, its failures by kind (Outcome) and its paired difference to the nearest rung above it over
    the rollouts both share (training seed, evaluation seed, task and initial state). replay is not paired: it
    starts from the demonstrations' own initial states, not the held-out ones. None if the suite has no rung."""
    default = default_setting(suite, "ssi")["steps"]
    lines = ["| budget | rung | success | failed: lifted its object / another / nothing | against the rung above |",
             "|---|---|---|---|---|"]
    for budget, tag in ((f"default ({default:,} steps)", ""), (f"{long_steps:,} steps",
                                                              TAG_NAMES["steps"].format(long_steps))):
        above = None
        for v in LADDER:
            seeds = cells.get((tag, v, suite))
            if not seeds or (v == "replay" and tag):   # replay trains nothing: one row
                continue
            found = [r for e in seeds.values() for r in e.values()]
            kinds = [sum(o.get(k, 0) for r in found for o in r.get("outcomes", {}).values())
                     for k in Outcome.KINDS[1:4]]
            pooled = {"rollouts": {f"{s}/{e}/{t}": w for s, es in seeds.items() for e, r in es.items()
                                   for t, w in r["rollouts"].items()}}
            against = "—"
            if above is not None:
                p = paired_difference(pooled, above[1])
                against = f"{100 * p['diff']:+.1f} ± {100 * p['paired_se']:.1f} against {above[0]} ({p['rollouts']})"
            lines.append(f"| {budget} | {v} | {cell_text(list(seeds.values()))} | {' / '.join(map(str, kinds))} | "
                         f"{against} |")
            above = None if v == "replay" else (v, pooled)
    return "\n".join(lines) if len(lines) > 2 else None


def results_page(folder: str = "results") -> str:
    """RESULTS.md: the table of every result, the headline comparison with the paper, and the spatial suite task
    by task — all computed from folder/*.json."""
    cells, name = result_cells(load_results(folder)), os.path.basename(os.path.normpath(folder))
    if not cells:
        return f"# Results\n\nNo results in {name}/ yet: run python ssi.py protocol.\n"
    parts = ["# Results", "",
             f"Generated by `python ssi.py table --markdown > RESULTS.md` from the {sum(len(e) for c in cells.values() for e in c.values())} "
             f"files in `{name}/`; `python ssi.py table --chart {name}/suites.png` draws the chart. Home "
             "simulator, 10 demonstrations per task unless a row says otherwise. A cell is success in %: the mean ± sd "
             "over training seeds (n), each training seed pooled over its evaluation seeds' rollouts (20 per task "
             "and seed in the paper's protocol). A row's setting names what differs from today's defaults "
             "(`python ssi.py train` and `eval` with no other flag). The paper's column is its LIBERO average over "
             "the four suites, beside this table's mean of the four.", ""]
    head = headline_row(cells)
    if head is not None:
        m = {v: sum(cell_stats(list(cells[(head, v, s)].values()))[0] for s in sim.SUITES) / 4
             for v in PAPER if all((head, v, s) in cells for s in sim.SUITES)}
        parts += [f"![success per suite]({name}/suites.png)", "",
                  f"Headline ({head or 'defaults'}): averaged over the four suites, "
                  + ", ".join(f"{v} {x:.1f}%" for v, x in m.items()) + " — the paper: "
                  + ", ".join(f"{v} {PAPER[v]:.1f}" for v in m) + ".", ""]
    ladder = ladder_table(cells)
    if ladder is not None:
        parts += ["## The ceiling ladder (spatial, all ten tasks)", "", "Each rung's failures by what the rollout "
                  "lifted; its paired difference (± standard error, over the rollouts in brackets) to the nearest "
                  "rung above it that has run on the same held-out initial states.", "", ladder, ""]
    parts += ["## Every setting", "", results_table(folder), "",
              "## Spatial, task by task", "", results_table(folder, by_task="spatial"), ""]
    return "\n".join(parts)


def draw_chart(folder: str, path: str) -> None:
    """A bar chart of the headline row (headline_row): ssi and dp per suite and their mean beside the paper's."""
    import cv2
    cells = result_cells(load_results(folder))
    head = headline_row(cells)
    if head is None:
        raise ValueError(f"no setting in {folder}/ has ssi and dp on all four suites yet: nothing to chart")
    bars = {s: {v: cell_stats(list(cells[(head, v, s)].values()))[0] for v in ("ssi", "dp")} for s in sim.SUITES}
    bars["mean"] = {v: sum(bars[s][v] for s in sim.SUITES) / 4 for v in ("ssi", "dp")}
    bars["paper avg"] = {v: PAPER[v] for v in ("ssi", "dp")}
    colour = {"ssi": (230, 140, 60), "dp": (120, 120, 120)}   # BGR
    W, H, top, base = 120 * len(bars) + 60, 300, 40, 260
    img = torch.full((H, W, 3), 255, dtype=torch.uint8).numpy()   # cv2 draws on an array (the boundary)
    cv2.putText(img, f"success % ({head or 'defaults'})", (10, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    for y in range(0, 101, 25):
        yy = base - int((base - top) * y / 100)
        cv2.line(img, (40, yy), (W - 10, yy), (225, 225, 225), 1)
        cv2.putText(img, str(y), (8, yy + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (90, 90, 90), 1)
    for i, (group, vals) in enumerate(bars.items()):
        x0 = 60 + 120 * i
        for j, (v, x) in enumerate(vals.items()):
            xa, h = x0 + 42 * j, int((base - top) * x / 100)
            cv2.rectangle(img, (xa, base - h), (xa + 36, base), colour[v], -1)
            cv2.putText(img, f"{x:.0f}", (xa + 4, base - h - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (0, 0, 0), 1)
        cv2.putText(img, group, (x0 + 10, base + 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    for j, v in enumerate(colour):
        cv2.rectangle(img, (W - 150 + 70 * j, 10), (W - 138 + 70 * j, 22), colour[v], -1)
        cv2.putText(img, v, (W - 134 + 70 * j, 21), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1)
    ok, png = cv2.imencode(".png", img)
    atomic_write_bytes(png.tobytes(), path)


def cmd_table(a) -> int:
    if a.chart:
        draw_chart(a.results, a.chart)
        print(f"wrote {a.chart}")
    elif a.markdown:
        print(results_page(a.results), end="")
    else:
        print(results_table(a.results, a.by_task))
    return 0


# ---------------------------------------------------------------------------------------------------------------
# `compare`: two planners evaluated on the same initial states (the same suite and evaluation seeds), rollout by
# rollout. Pairing removes the initial states' own difficulty from the difference's error: the unpaired error of
# a 2–3-point gap at 600 rollouts each (~2.7 points) is as large as the gaps the paper's ablations report.

def evaluations(path: str) -> dict[int, dict]:
    """The evaluations at `path` by evaluation seed: a run folder's eval-<seed>.json (the run's own sampler and
    actions per chunk), one eval JSON file, or a result file with its cell's other evaluation seeds beside it
    (results/ alone pairs whole cells on a fresh clone)."""
    if os.path.isdir(path):
        files = [os.path.join(path, f) for f in sorted(os.listdir(path)) if re.fullmatch(r"eval-\d+\.json", f)]
    elif os.path.isfile(path) and path.endswith(".json"):
        files = [path]
        r = load_json(path)
        folder, name = os.path.split(path)
        if "setting" in r and name == os.path.basename(result_path(r)):
            st = r["setting"]
            pattern = re.escape(f"{st['suite']}-{st['variant']}-{r['seed']}-e") + r"\d+" + re.escape(
                f"-{setting_key(st)}.json")
            files = sorted(os.path.join(folder, f) for f in os.listdir(folder or ".") if re.fullmatch(pattern, f))
    else:
        raise ValueError(f"{path}: neither a run folder nor an eval JSON file (runs are made by python ssi.py train)")
    out = {}
    for f in files:
        r = load_json(f)
        if "setting" not in r or "rollouts" not in r:
            raise ValueError(f"{f}: not an evaluation written by python ssi.py eval")
        out[r["eval_seed"]] = r
    return out


def paired_difference(a: dict, b: dict) -> dict:
    """A − B over the rollouts two evaluations share — the same task and initial state, rollout i of a task at one
    evaluation seed — as success rates and their difference, its standard error from the per-rollout differences
    (paired) and from the two rates alone (unpaired), and how many rollouts only A or only B won."""
    pairs = [(int(x), int(y)) for task, won in a["rollouts"].items()
             for x, y in zip(won, b["rollouts"].get(task, ""))]
    n = len(pairs)
    if not n:
        raise ValueError(f"no rollout in common: tasks {sorted(a['rollouts'])} against {sorted(b['rollouts'])}")
    pa, pb = sum(x for x, _ in pairs) / n, sum(y for _, y in pairs) / n
    d = [x - y for x, y in pairs]
    var = sum((v - (pa - pb)) ** 2 for v in d) / max(1, n - 1)
    return {"rollouts": n, "a": pa, "b": pb, "diff": pa - pb, "paired_se": math.sqrt(var / n),
            "unpaired_se": math.hypot(rollout_stderr(pa, n), rollout_stderr(pb, n)),
            "only_a": sum(v > 0 for v in d), "only_b": sum(v < 0 for v in d)}


def compare_table(path_a: str, path_b: str) -> str:
    """Markdown: A against B per shared evaluation seed and over all their rollouts (paired_difference)."""
    ea, eb = evaluations(path_a), evaluations(path_b)
    suites = {r["setting"]["suite"] for r in (*ea.values(), *eb.values())}
    if len(suites) > 1:
        raise ValueError(f"{path_a} and {path_b} are evaluated on different suites {sorted(suites)}: "
                         f"their initial states differ")
    seeds = sorted(set(ea) & set(eb))
    if not seeds:
        raise ValueError(f"{path_a} (evaluation seeds {sorted(ea)}) and {path_b} ({sorted(eb)}) share no "
                         f"evaluation seed: run python ssi.py eval --seed S on both")
    ra, rb = ea[seeds[0]], eb[seeds[0]]
    lines = [f"A: {path_a} ({ra['setting']['variant']}, training seed {ra['seed']}); "
             f"B: {path_b} ({rb['setting']['variant']}, training seed {rb['seed']})", "",
             "| evaluation seed | rollouts | A | B | A − B | paired s.e. | unpaired s.e. | won by A only / B only |",
             "|---|---|---|---|---|---|---|---|"]
    pooled = [{"rollouts": {f"{s}/{t}": w for s in seeds for t, w in e[s]["rollouts"].items()}} for e in (ea, eb)]
    for s, a, b in [(s, ea[s], eb[s]) for s in seeds] + [("all", *pooled)]:
        p = paired_difference(a, b)
        lines.append(f"| {s} | {p['rollouts']} | {100 * p['a']:.1f}% | {100 * p['b']:.1f}% | "
                     f"{100 * p['diff']:+.1f} | ±{100 * p['paired_se']:.1f} | ±{100 * p['unpaired_se']:.1f} | "
                     f"{p['only_a']} / {p['only_b']} |")
    return "\n".join(lines)


def cmd_compare(a) -> int:
    print(compare_table(a.a, a.b))
    return 0


# ---------------------------------------------------------------------------------------------------------------
# `protocol`: the paper's protocol (10 demos per task, 3 training seeds, 20 rollouts per task) for a set of variants.
# Each cell is a train + eval that leaves results/<suite>-<variant>-<seed>-e0-<setting key>.json; finished cells are
# skipped and an unfinished run is resumed, so the protocol may be stopped and restarted at any point.

def cmd_protocol(a) -> int:
    for variant in a.variants:
        for seed in a.seeds:
            args = ["train", "--suite", a.suite, "--robot", a.robot, "--variant", variant, "--seed", str(seed),
                    "--demos", str(a.demos), "--preset", a.preset, "--device", a.device, "--actions", a.actions]
            args += ["--proprio", a.proprio] if variant != "replay" else []
            args += ["--steps", str(a.steps)] if a.steps else []
            args += ["--tasks", str(a.tasks)] if a.tasks else []
            args += ["--unet", unet_name(a.unet)] if a.unet else []
            args += ["--grid", str(a.grid)] if a.grid else []
            args += ["--keypoints", str(a.keypoints)] if a.keypoints else []
            args += ["--points", str(a.points)] if a.points and VARIANT_INPUTS[variant].get("use_tracks") else []
            args += ["--lr", f"{a.lr:g}"] if a.lr else []
            args += ["--videos", str(a.videos)] if a.videos else []
            args += ["--video-robots", ",".join(a.video_robots)] if a.video_robots else []
            tc, cfgs = train_config(build_parser().parse_args(args))
            setting = result_setting(tc, cfgs["planner"])   # what its eval will write
            if os.path.exists(result_path({"setting": setting, "seed": seed, "eval_seed": 0})):
                print(f"{a.suite} {variant} seed {seed}: measured already")
                continue
            run = os.path.join("runs", f"{a.suite}-{variant}-{seed}-{setting_key(setting)}")
            if os.path.exists(os.path.join(run, "config.json")):
                args = ["train", "--out", run, "--resume", "--device", a.device]
            else:
                args += ["--out", run]
            t0 = time.time()
            if main(args) or main(["eval", "--run", run, "--episodes", str(a.episodes), "--device", a.device]):
                return 2
            print(f"{a.suite} {variant} seed {seed}: {time.time() - t0:.0f} s")
    print(results_table())
    return 0


# ---------------------------------------------------------------------------------------------------------------
# `bench`: every module's speed and one action chunk end to end, the last line a JSON object.

def machine() -> str:
    """The CPU, cores, the vector kernels torch dispatches to and the torch build the figures were measured on:
    machines whose model names read alike can differ ~2× in speed by their vector kernels alone."""
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), "")
    except OSError:
        cpu = ""
    return (f"{cpu or platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
            f"{torch.backends.cpu.get_cpu_capability()}, torch {torch.__version__}")


def cmd_bench(a) -> int:
    torch.set_num_threads(a.threads)
    every = not (a.sim or a.planner or a.perception or a.eval)
    out = {"machine": machine(), "threads": a.threads}
    print(f"machine: {out['machine']}, {a.threads} threads")
    if a.sim or a.eval or every:
        r = sim.bench()
        print(f"sim: {r['sim_steps_per_s']:.0f} control steps/s with both cameras at 128², "
              f"{r['mj_steps_per_s']:.0f} mj_step/s")
        out.update(sim_steps_per_s=r["sim_steps_per_s"], mj_steps_per_s=r["mj_steps_per_s"])
    cfgs = module_configs(TrainConfig())
    if a.planner or every:
        for preset in ("paper", "cpu"):
            feat = (depth.DepthConfig.paper() if preset == "paper" else depth.DepthConfig.cpu()).feat_dim
            # one repeat of the paper preset: a DDPM-100 chunk alone takes seconds on this CPU
            r = planner.bench(preset_planner(preset, proprio_dim=sim.PROPRIO_DIM, depth_channels=feat),
                              repeats=1 if preset == "paper" else 5)
            print(f"planner {preset}: {r['params'] / 1e6:.2f} M params, {r['train_samples_per_s']:.0f} train samples/s "
                  f"(batch 64), chunk {r['chunk_ms_ddim16']:.1f} ms DDIM-16, {r['chunk_ms_ddpm100']:.1f} ms DDPM-100")
            prefix = "planner_" if preset == "cpu" else "planner_paper_"
            out.update({prefix + "params": r["params"], prefix + "train_samples_per_s": r["train_samples_per_s"],
                        prefix + "chunk_ms_ddim16": r["chunk_ms_ddim16"],
                        prefix + "chunk_ms_ddpm100": r["chunk_ms_ddpm100"]})
    if a.perception or every:
        out["depth_ms"] = depth.bench(depth.DepthNet(cfgs["depth"]), batch=1, threads=a.threads)
        out["layout_ms"] = layout.bench(cfgs["layout"], threads=a.threads)["ms_per_frame"]
        out["motion_ms"] = motion.bench(cfgs["motion"], views=2, points=64, threads=a.threads)
        print(f"perception per 128² frame: depth {out['depth_ms']:.2f} ms, layout {out['layout_ms']:.2f} ms (one "
              f"phrase); motion {out['motion_ms']:.2f} ms for 2 views × 64 points")
    if a.eval:
        # the whole evaluation as `eval` runs it by default (one process per thread), and one process alone
        out["eval_steps_per_s"] = eval_steps_per_s(a.batch, a.threads)
        out["eval_steps_per_s_one_process"] = eval_steps_per_s(a.batch, 1) if a.threads > 1 else \
            out["eval_steps_per_s"]
        print(f"eval: {out['eval_steps_per_s']:.0f} control steps/s over 20 rollouts, {a.batch} in lockstep, in "
              f"{a.threads} process(es) ({out['eval_steps_per_s'] / out['sim_steps_per_s']:.2f}× the simulator's "
              f"own); one process: {out['eval_steps_per_s_one_process']:.0f}")
    if every:
        out["ssi_chunk_ms"] = chunk_ms(cfgs, a.threads)
        print(f"one plan end to end (perception of the newest frame, 2 views, + DDIM-16): "
              f"{out['ssi_chunk_ms']:.1f} ms")
    print(json.dumps({k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}))
    return 0


@torch.no_grad()
def chunk_ms(cfgs: dict, threads: int, repeats: int = 20) -> float:
    """What a plan waits for in a rollout: perceive() on its newest frame (planner.Policy perceives the older
    frames it reads as they arrive), then one DDIM-16 sample (the issue's figure; eval's DDPM-16 makes the same
    16 U-Net passes)."""
    torch.set_num_threads(threads)
    tc = TrainConfig()
    composer = PerceptionComposer(depth.DepthNet(cfgs["depth"]), layout.Localiser(cfgs["layout"]),
                                  motion.TrackTransformer(cfgs["motion"]), cfgs["planner"].n_points)
    model = planner.DAP(cfgs["planner"]).eval()
    obs = {"rgb": torch.randint(0, 256, (2, 128, 128, 3), dtype=torch.uint8),
           "proprio": torch.zeros(sim.PROPRIO_DIM), "instruction": sim.SUITES[tc.suite][0].instruction}
    phrases = task_phrases(tc.suite, 0)
    g = [torch.Generator().manual_seed(0)]
    older = [perceive(composer, [obs], phrases, model.cfg, g, "cpu")[0]] * (model.cfg.n_obs_steps - 1)
    times = []
    for _ in range(repeats + 2):
        t0 = time.perf_counter()
        steps = older + [perceive(composer, [obs], phrases, model.cfg, g, "cpu")[0]]
        model.predict_action({k: torch.stack([s[k] for s in steps], 1) for k in steps[0]}, 16, "ddim")
        times.append(1000 * (time.perf_counter() - t0))
    return sorted(times[2:])[len(times[2:]) // 2]


@torch.no_grad()
def eval_steps(task: int, batch: int, episodes: int) -> tuple[int, float]:
    """(control steps, seconds) of `episodes` rollouts of the default variant on spatial task `task`, `batch` in
    lockstep, on one thread: the default planner and perception at random weights (their cost does not depend on
    them), the default sampler, both cameras at 128²."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    tc = TrainConfig()
    cfgs = module_configs(tc)
    torch.manual_seed(0)
    composer = PerceptionComposer(depth.DepthNet(cfgs["depth"]), layout.Localiser(cfgs["layout"]),
                                  motion.TrackTransformer(cfgs["motion"]), cfgs["planner"].n_points)
    model = planner.DAP(cfgs["planner"]).eval()
    envs = [sim.make_env(tc.suite, task, image_size=128) for _ in range(min(batch, episodes))]
    steps, t0 = 0, time.perf_counter()
    for first in range(0, episodes, len(envs)):
        seeds = [eval_seed(task, i) for i in range(first, min(first + len(envs), episodes))]
        steps += sum(n for _, n, _ in rollouts(envs[:len(seeds)], task, composer, model, tc, seeds, "cpu"))
    seconds = time.perf_counter() - t0
    for env in envs:
        env.close()
    torch.set_num_threads(threads)
    return steps, seconds


def eval_steps_per_s(batch: int, workers: int, episodes: int = 20) -> float:
    """Control steps per second of an evaluation of `episodes` rollouts spread as `eval` spreads tasks: over
    `workers` processes of one thread each, each rolling out its share on a task of its own (the seconds are each
    process's own rollouts, not its start-up)."""
    if workers == 1:
        steps, seconds = eval_steps(0, batch, episodes)
        return steps / seconds
    import torch.multiprocessing as mp
    shares = [episodes // workers + (w < episodes % workers) for w in range(workers)]
    with mp.get_context("spawn").Pool(workers) as pool:
        out = pool.starmap(eval_steps, [(w, batch, n) for w, n in enumerate(shares)])
    return sum(s for s, _ in out) / max(t for _, t in out)


def cmd_tracks(a) -> int:
    if not os.path.exists(a.video):
        raise ValueError(f"--video {a.video}: no such file")
    out = motion.video_tracks(a.video)
    atomic_save(out, a.out)
    print(f"{a.out}: {out['tracks'].shape[1]} tracks over {out['num_frames']} frames "
          f"({int(out['vis'].all(0).sum())} visible throughout)")
    return 0


# `show`: one frame of each embodiment's expert episode with the SSI a run's perception composes from it drawn over
# it (layout tint, boxes, tracks, depth inset), side by side: what "other arms" and "a hand" are to the perception
# modules (the paper's §IV-C), and how well a perception trained on some embodiments reads the others.

def cmd_show(a) -> int:
    import cv2
    tc, cfgs = load_config(a.run)
    if not learns_perception(tc):
        raise ValueError(f"--run {a.run}: a {tc.variant} run has no perception modules to show; valid: a run of a "
                         f"variant that reads the learned SSI")
    embodiments = list(env_module(tc.suite).ROBOTS)
    robots = a.robots or embodiments
    bad = [r for r in robots if r not in embodiments]
    if bad:
        raise ValueError(f"--robots {bad[0]}: not an embodiment of {tc.suite}; valid: {', '.join(embodiments)}")
    n_tasks = len(suite_tasks(tc.suite))
    if a.task >= n_tasks:
        raise ValueError(f"--task {a.task}: {tc.suite} has tasks 0-{n_tasks - 1}")
    # a run that trained its planner holds its modules; one trained by --stage only, its perception folder
    src = a.run if os.path.exists(os.path.join(a.run, "motion.pt")) else \
        perception_dir(tc, task_indices(tc.suite, tc.tasks), a.data)
    composer = load_perception(src, cfgs, tc, sampling_of(tc.variant), torch.device("cpu"))
    tiles = []
    for robot in robots:
        env = env_module(tc.suite).make_env(tc.suite, a.task, robot=robot)
        # an unseen layout, the same for every embodiment; on LIBERO its first fixed initial state, as eval's
        obs, _ = env.reset(options={"init_state": 0}) if on_libero(tc.suite) else env.reset(seed=eval_seed(a.task, 0))
        for _ in range(a.step):
            obs, _, terminated, truncated, _ = env.step(env.expert_action())
            if terminated or truncated:
                break
        _, ssi = perceive(composer, [obs], task_phrases(tc.suite, a.task), cfgs["planner"],
                          [torch.Generator().manual_seed(0)], "cpu", tc.text_backend)
        tile = draw_ssi(obs["rgb"][0], {k: v[0, 0] for k, v in ssi.items()}).numpy().copy()
        cv2.putText(tile, robot, (4, tile.shape[0] - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(torch.from_numpy(tile))
        env.close()
    img = torch.cat(tiles, 1)
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    tmp = tmp_name(a.out, ".png")                   # cv2 picks the format from the extension
    cv2.imwrite(tmp, cv2.cvtColor(img.numpy(), cv2.COLOR_RGB2BGR))
    os.replace(tmp, a.out)
    print(f"{a.out}: {', '.join(robots)} on {tc.suite} task {a.task}, step {a.step}, perception of {src}")
    return 0


COMMANDS = {"collect": cmd_collect, "train": cmd_train, "eval": cmd_eval, "protocol": cmd_protocol,
            "table": cmd_table, "compare": cmd_compare, "bench": cmd_bench, "tracks": cmd_tracks, "show": cmd_show}


# ---------------------------------------------------------------------------------------------------------------
# The command line. Bad input is one line naming the bad value and the valid choices, exit code 2, no traceback.

class _Parser(argparse.ArgumentParser):
    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}\n")


def _positive(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        v = 0
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{s!r} is not a positive integer")
    return v


def _unet(s: str) -> tuple[int, ...]:
    try:
        dims = tuple(int(d) for d in s.split("-"))
    except ValueError:
        dims = ()
    if not dims or min(dims) <= 0:
        raise argparse.ArgumentTypeError(f"{s!r} is not a U-Net's channels per level, e.g. 32-64-128")
    return dims


def _robots(s: str) -> list[str]:
    robots = s.split(",")
    bad = [r for r in robots if r not in sim.ROBOTS]
    if bad or len(set(robots)) < len(robots):
        what = f"unknown robot {bad[0]!r}" if bad else f"{s!r} names a robot twice"
        raise argparse.ArgumentTypeError(f"{what}; valid: comma-separated {', '.join(sim.ROBOTS)}")
    return robots


def _lr(s: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = 0.0
    if not 0 < v < 1:
        raise argparse.ArgumentTypeError(f"{s!r} is not a learning rate between 0 and 1, e.g. 2e-3")
    return v


def _sampler(s: str) -> str:
    try:
        parse_sampler(s)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    return s


def _float_in(s: str, hi: float, what: str) -> float:
    try:
        v = float(s)
    except ValueError:
        v = -1.0
    if not 0 <= v <= hi:
        raise argparse.ArgumentTypeError(f"{s!r} is not {what} from 0 to {hi:g}")
    return v


def _shift_px(s: str) -> float:
    return _float_in(s, 32, "a shift in pixels")


def _metres(s: str) -> float:
    return _float_in(s, 1, "a length in metres")


def _nonneg(s: str) -> int:
    try:
        v = int(s)
    except ValueError:
        v = -1
    if v < 0:
        raise argparse.ArgumentTypeError(f"{s!r} is not a non-negative integer")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="ssi.py", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)

    def common(q, seed=0, seed_help="training seed"):
        q.add_argument("--suite", default="spatial", choices=suite_names())
        q.add_argument("--robot", default="panda", choices=list(sim.ROBOTS))
        q.add_argument("--seed", type=_nonneg, default=seed, help=seed_help)

    q = sub.add_parser("collect", help="record scripted-expert demonstrations")
    common(q, None, "demonstration seed stream (default: the robot's own, as train collects them)")
    q.add_argument("--episodes", type=_positive, default=50, help="episodes per task")
    q.add_argument("--tasks", type=_positive, default=None, help="first N tasks of the suite (default: all)")
    q.add_argument("--out", default=None, help="folder (default data/<suite>_<robot>)")
    q.add_argument("--labels", action="store_true", help="also record privileged labels (depth, boxes, tracks)")
    q.add_argument("--image-size", type=_positive, default=128)
    q.add_argument("--format", default="pt", choices=FORMATS,
                   help="pt: one episode file each (default); hdf5: LIBERO's demonstration files (robomimic's "
                        "layout, one <task>_demo.hdf5 per task; LIBERO suites, needs h5py)")

    q = sub.add_parser("train", help="the main job: demonstrations, perception, planner")
    common(q)
    q.add_argument("--tasks", type=_positive, default=None, help="first N tasks of the suite (default: all)")
    q.add_argument("--demos", type=_positive, default=10, help="demonstrations per task for the planner")
    q.add_argument("--steps", type=_positive, default=None, help="planner training steps (default: the preset's)")
    q.add_argument("--variant", default="ssi", choices=VARIANTS)
    q.add_argument("--preset", default="cpu", choices=PRESETS)
    q.add_argument("--stage", default="all", choices=STAGES)
    q.add_argument("--device", default="cpu")
    q.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    q.add_argument("--out", default=None, help="run folder (default runs/<suite>-<variant>-<seed>)")
    q.add_argument("--data", default="data", help="where demonstrations are kept")
    q.add_argument("--hdf5", default=None, metavar="DIR",
                   help="train on the LIBERO demonstration files in DIR (LIBERO's released datasets of the suite, or "
                        "collect --format hdf5) instead of collecting; LIBERO suites, variant dp; needs h5py")
    q.add_argument("--batch", type=_positive, default=None, help="planner batch size (default 64)")
    q.add_argument("--unet", type=_unet, default=None, help="planner U-Net channels per level, e.g. 64-128-256 "
                                                              "(default: the preset's)")
    q.add_argument("--lr", type=_lr, default=None, help="the planner's peak learning rate (default: the preset's)")
    q.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                   help="train the planner under bfloat16 autocast where the device supports it (default: on for "
                        "the paper preset and the state variant, off otherwise)")
    q.add_argument("--grid", type=_positive, default=None, help="the planner's n×n spatial tokens per view and "
                                                                 "modality (default: the preset's, cpu 4, paper 8)")
    q.add_argument("--keypoints", type=_positive, default=None,
                   help="K spatial-softmax keypoints per view and image modality, read straight into the U-Net's "
                        "condition (default: none)")
    q.add_argument("--points", type=_positive, default=None,
                   help="ICMP query points per view, one track token each (default: the preset's, cpu 8, paper 64); "
                        "variants that read tracks")
    q.add_argument("--actions", default=TrainConfig.actions, choices=ACTIONS,
                   help="what the planner predicts: the tool positions the demonstrations commanded (default), "
                        "their delta actions, or the positions relative to the tool when the chunk is planned")
    q.add_argument("--proprio", default=TrainConfig.proprio, choices=tuple(PROPRIO_READ),
                   help="the proprio the planner reads: all of it (default: tool pose, gripper, joints), the gripper "
                        "opening alone, or none")
    q.add_argument("--videos", type=_positive, default=None,
                   help=f"action-free videos per task that depth/layout/motion learn from, shared evenly over "
                        f"--video-robots (default {TrainConfig.videos})")
    q.add_argument("--video-robots", type=_robots, default=None, metavar="R1,R2,...",
                   help="whose videos: embodiments, comma-separated, e.g. arx5,ur5,xarm7,kinova,viperx or hand "
                        "(default: the target --robot's own); the planner's demonstrations stay the target's")
    q.add_argument("--perception-steps", type=_positive, default=None,
                   help="training steps of each perception module (default: the config's)")
    q.add_argument("--shift", type=_shift_px, default=None, metavar="PX",
                   help="the planner's random image shift in pixels at 128² (default 4; 0 = none), the same on RGB, "
                        "D, B and T")
    q.add_argument("--state-shift", type=_metres, default=None, metavar="M",
                   help="the state variant's augmentation: objects and tool translated together by up to ±M metres "
                        "in x and y (default 0)")
    q.add_argument("--start-span", type=_metres, default=None, metavar="M",
                   help="the state variant's normaliser: object positions scaled by their spread over the episodes' "
                        "first states, at least M metres (default 0.02; 0: by their span over every training step)")
    q.add_argument("--start-fit", default=None, choices=planner.START_FITS,
                   help="that spread: within each task's first states, averaged over the tasks (default), or over "
                        "all the suite's at once")
    q.add_argument("--curve-every", type=_positive, default=None,
                   help="every N planner steps, evaluate the EMA weights on a few fixed held-out initial states "
                        "and plot success.png in the run folder (default: off)")
    q.add_argument("--curve-episodes", type=_positive, default=None,
                   help=f"held-out initial states per task for each curve point (default {TrainConfig.curve_episodes})")

    q = sub.add_parser("eval", help="roll a trained run out on unseen initial states")
    q.add_argument("--run", required=True)
    q.add_argument("--episodes", type=_positive, default=20, help="rollouts per task")
    q.add_argument("--seed", type=_nonneg, default=0)
    q.add_argument("--video", action="store_true", help="write MP4s with the SSI drawn over the frames")
    q.add_argument("--sampler", type=_sampler, default=None,
                   help="ddim<N> or ddpm<N> (default ddpm16; ddim16 is the paper's robot setting, ddpm100 "
                        "its simulation one)")
    q.add_argument("--action-steps", type=_positive, default=None,
                   help="actions executed per predicted chunk before the next plan (default the run's: 12 in "
                        "the cpu preset, 8 in the paper's)")
    q.add_argument("--batch", type=_positive, default=None,
                   help=f"rollouts of a task stepped in lockstep, one planner call for all (default {EVAL_BATCH}, "
                        f"on LIBERO {LIBERO_EVAL_BATCH}); the outcomes do not depend on it")
    q.add_argument("--workers", type=_positive, default=None,
                   help="processes the tasks are spread over, one thread each (default: torch's threads, "
                        "OMP_NUM_THREADS); the outcomes do not depend on it")
    q.add_argument("--device", default="cpu")
    q.add_argument("--results", default="results", help="where the result JSON goes")
    q.add_argument("--suite", default=None, help="a LIBERO-PRO perturbation of a LIBERO run's suite, e.g. "
                                                 "libero_spatial_lan (default: the run's own suite)")

    q = sub.add_parser("protocol", help="the paper's protocol: variants × seeds, train + eval, results/*.json")
    q.add_argument("--suite", default="spatial", choices=suite_names())
    q.add_argument("--robot", default="panda", choices=list(sim.ROBOTS))
    q.add_argument("--variants", nargs="+", default=["ssi", "dp"], choices=VARIANTS)
    q.add_argument("--seeds", nargs="+", type=_nonneg, default=[0, 1, 2])
    q.add_argument("--demos", type=_positive, default=10)
    q.add_argument("--steps", type=_positive, default=None)
    q.add_argument("--episodes", type=_positive, default=20)
    q.add_argument("--tasks", type=_positive, default=None)
    q.add_argument("--preset", default="cpu", choices=PRESETS)
    q.add_argument("--unet", type=_unet, default=None, help="planner U-Net channels per level (default: the preset's)")
    q.add_argument("--grid", type=_positive, default=None, help="planner tokens per view side (default: the preset's)")
    q.add_argument("--keypoints", type=_positive, default=None, help="planner keypoints (default: none)")
    q.add_argument("--points", type=_positive, default=None,
                   help="query points per view for the variants that read tracks (default: the preset's)")
    q.add_argument("--lr", type=_lr, default=None, help="planner peak learning rate (default: the preset's)")
    q.add_argument("--actions", default=TrainConfig.actions, choices=ACTIONS)
    q.add_argument("--proprio", default=TrainConfig.proprio, choices=tuple(PROPRIO_READ))
    q.add_argument("--videos", type=_positive, default=None, help="perception's videos per task (default 10)")
    q.add_argument("--video-robots", type=_robots, default=None, metavar="R1,R2,...",
                   help="whose videos perception learns from (default: the target robot's own)")
    q.add_argument("--device", default="cpu")

    q = sub.add_parser("table", help="the results table from results/*.json")
    q.add_argument("--results", default="results")
    q.add_argument("--markdown", action="store_true", help="the whole results page: RESULTS.md is this output")
    q.add_argument("--chart", default=None, metavar="PNG",
                   help="draw the headline setting's success per suite, ssi and dp beside the paper's, as a PNG")
    q.add_argument("--by-task", default=None, choices=list(sim.SUITES), metavar="SUITE",
                   help="that suite's rows task by task, each task pooled like a cell (and the row's mean)")

    q = sub.add_parser("compare", help="two evaluations on the same initial states, rollout by rollout")
    q.add_argument("a", help="a run folder (its eval-<seed>.json files), an eval JSON file, or a result file "
                             "(with its cell's other evaluation seeds in the same folder)")
    q.add_argument("b", help="the same, for the planner A is compared with")

    q = sub.add_parser("bench", help="speed of the modules and of one chunk end to end")
    q.add_argument("--sim", action="store_true")
    q.add_argument("--planner", action="store_true")
    q.add_argument("--perception", action="store_true")
    q.add_argument("--eval", action="store_true",
                   help="control steps/s of a 20-rollout evaluation (the default planner, random weights) over "
                        "--threads processes, as eval spreads tasks, and in one, beside the simulator's own")
    q.add_argument("--batch", type=_positive, default=EVAL_BATCH, help="--eval's rollouts in lockstep")
    q.add_argument("--threads", type=_positive, default=2)

    q = sub.add_parser("tracks", help="Lucas–Kanade point tracks for any video")
    q.add_argument("--video", required=True)
    q.add_argument("--out", required=True)

    q = sub.add_parser("show", help="a frame of each embodiment with the SSI a run's perception draws on it")
    q.add_argument("--run", required=True, help="a run that reads the learned SSI (or one trained by --stage only)")
    q.add_argument("--robots", nargs="+", help="embodiments to show (default: all of the run's suite; LIBERO: panda)")
    q.add_argument("--task", type=_nonneg, default=0)
    q.add_argument("--step", type=_nonneg, default=40, help="expert steps into the episode (default 40)")
    q.add_argument("--data", default="data", help="where demonstrations are kept (finds a --stage run's modules)")
    q.add_argument("--out", required=True, metavar="PNG")
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        rc = COMMANDS[args.cmd](args) or 0
        sys.stdout.flush()  # inside the try, so a closed pipe is caught here and not at interpreter exit
        return rc
    except ValueError as e:  # bad input found past argparse: one line, exit 2
        print(f"ssi.py {args.cmd}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # the reader left early (`ssi.py compare … | head`): stop quietly, as Unix tools do
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


if __name__ == "__main__":
    sys.exit(main())
