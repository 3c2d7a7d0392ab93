import json
import os
import subprocess
import sys

import pytest
import torch

import sim
import ssi

ROOT = os.path.dirname(os.path.abspath(__file__))
TINY = ["--suite", "goal", "--tasks", "2", "--demos", "2", "--perception-demos", "3", "--perception-steps", "20"]


def _cli(args, cwd, timeout=600, module=("ssi.py",)):
    env = {**os.environ, "OMP_NUM_THREADS": "2", "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    return subprocess.run([sys.executable, *[os.path.join(ROOT, m) if m.endswith(".py") else m for m in module],
                           *args], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def _ssi_tiny_run(tmp_path_factory):
    """The issue's tiny end-to-end run through the CLI: train (all stages) then eval."""
    cwd = tmp_path_factory.mktemp("e2e")
    r = _cli(["train", *TINY, "--steps", "20", "--out", "runs/tiny"], cwd)
    assert r.returncode == 0, r.stderr[-3000:]
    return cwd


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


@pytest.mark.parametrize("args, needle", [
    (["collect", "--suite", "nope"], "'nope'"),
    (["collect", "--episodes", "-3"], "'-3'"),
    (["train", "--variant", "bad"], "'bad'"),
    (["collect", "--robot", "r2d2"], "'r2d2'"),
    (["eval", "--run", "runs/missing"], "runs/missing"),
])
def test_ssi_cli_bad_input_is_one_line_exit_2(args, needle, tmp_path):
    r = _cli(args, tmp_path, timeout=120)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in r.stderr


def test_ssi_bad_choice_names_valid_choices(tmp_path):
    r = _cli(["collect", "--suite", "nope"], tmp_path, timeout=120)
    assert all(s in r.stderr for s in sim.SUITES)


def test_ssi_end_to_end_train_and_eval(_ssi_tiny_run):
    run = _ssi_tiny_run / "runs" / "tiny"
    for f in ("config.json", "depth.pt", "layout.pt", "motion.pt", "planner.pt", "log.jsonl", "loss.png"):
        assert (run / f).exists(), f
    cfg = json.loads((run / "config.json").read_text())
    assert {"train", "depth", "layout", "motion", "planner", "commit"} <= set(cfg)
    r = _cli(["eval", "--run", "runs/tiny", "--episodes", "1"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "| **mean** |" in r.stdout
    res = json.loads((run / "eval-0.json").read_text())
    assert len(res["tasks"]) == 2 and 0.0 <= res["mean"] <= 1.0 and res["episodes"] == 1
    assert any(f.startswith("goal-ssi-0-") for f in os.listdir(_ssi_tiny_run / "results"))


def test_ssi_resume_continues_where_it_stopped(_ssi_tiny_run):
    run = _ssi_tiny_run / "runs" / "tiny"
    before = ssi.load_file(str(run / "checkpoint.pt"))
    assert before["step"] == 20
    r = _cli(["train", "--out", "runs/tiny", "--resume", "--steps", "30"], _ssi_tiny_run)
    assert r.returncode == 0, r.stderr[-3000:]
    after = ssi.load_file(str(run / "checkpoint.pt"))
    assert after["step"] == 30 and after["ema_updates"] == before["ema_updates"] + 10
    steps = [row["step"] for row in ssi.RunLog(str(run / "log.jsonl")).rows() if row.get("stage") == "planner"]
    assert steps == [0, 19, 29]              # logged every 50 steps and at the end; nothing was redone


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


def test_ssi_ddp_smoke_two_gloo_processes(_ssi_tiny_run):
    r = _cli(["--nproc_per_node", "2", os.path.join(ROOT, "ssi.py"), "train", *TINY, "--stage", "planner",
              "--steps", "4", "--batch", "8", "--out", "runs/ddp"], _ssi_tiny_run,
             module=("-m", "torch.distributed.run", "--standalone"))
    assert r.returncode == 0, r.stderr[-3000:]
    ck = ssi.load_file(str(_ssi_tiny_run / "runs" / "ddp" / "checkpoint.pt"))
    assert ck["step"] == 4


def test_ssi_results_table_marks_missing_cells(tmp_path):
    for variant, seed, mean in (("ssi", 0, 0.9), ("ssi", 1, 0.8), ("dp", 0, 0.5)):
        ssi.write_result({"suite": "goal", "variant": variant, "seed": seed, "commit": "abc", "mean": mean},
                         str(tmp_path))
    ssi.write_result({"suite": "spatial", "variant": "ssi", "seed": 0, "commit": "abc", "mean": 0.7}, str(tmp_path))
    table = ssi.results_table(str(tmp_path))
    assert "| ssi | 70.0 (n=1) | 85.0 ± 7.1 (n=2) |" in table
    assert "| dp | — | 50.0 (n=1) |" in table
