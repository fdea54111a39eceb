"""Stacked seeds (`mintime.training.train_stacked`): seed k of a stack is the single run with
seed k (initial weights, env stream, warm-up transitions, losses, learning curve), a killed
group resumes exactly, a diverging seed stops alone, and bad input changes nothing."""

from __future__ import annotations

import json
import random
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mintime.config import TrainConfig
from mintime.errors import UserError
from mintime.learner import Learner, StackedLearner, seeds
from mintime.registry import make
from mintime.rundir import RunDir
from mintime.training import resume, train, train_stacked
from tests.helpers import read_rows, wait_for, without_clock

SEEDS = (0, 1, 2)
#: Short dot-reacher runs with small networks; seeds time out at different moments, so their
#: `step` counters (env steps + the reset penalty) part and their budgets end apart.
CONFIG = TrainConfig().replace(
    env="dot-reacher-easy", env_kwargs={"pos_tolerance": 0.5, "vel_tolerance": 0.3},
    formulation="min-time", time_limit=20, hidden=(16, 16), warmup=100, batch_size=32,
    threads=1, steps=900, log_every=100, checkpoint_every=100, save_every=300)


def no_clock(path: Path) -> list[dict[str, str]]:
    return without_clock(read_rows(path))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> Path:
    """One stack of three seeds, and each seed alone, to the same budget."""
    out = tmp_path_factory.mktemp("stacked")
    statuses = train_stacked(CONFIG, SEEDS, [out / f"stack-{s}" for s in SEEDS], quiet=True)
    assert statuses == {s: 0 for s in SEEDS}
    for s in SEEDS:
        assert train(CONFIG.replace(seed=s), out / f"single-{s}", quiet=True) == 0
    return out


def checkpoint(run: Path) -> dict:
    state = RunDir.open(run).load_checkpoint()
    assert state is not None
    return state


# -- equivalence --------------------------------------------------------------------------
def test_a_stacked_seed_starts_from_the_single_runs_weights():
    env = make(CONFIG.env, formulation="min-time", **CONFIG.env_options())
    spaces = (env.observation_space, env.action_space)
    stack = StackedLearner(CONFIG, list(SEEDS), *spaces, torch.device("cpu"))
    for k, s in enumerate(SEEDS):
        alone = Learner(CONFIG.replace(seed=s), *spaces, torch.device("cpu")).agent.state_dict()
        mine = stack.agent.seed_state_dict(k)
        for net in ("actor", "critic", "target_critic"):
            for name, value in alone[net].items():
                assert torch.equal(mine[net][name], value), (s, net, name)
        assert torch.equal(mine["log_alpha"], alone["log_alpha"])
    assert seeds(1)["agent"] != seeds(2)["agent"]  # (the seeds do differ)


def test_each_seed_of_a_stack_repeats_its_single_run(runs):
    curves = set()
    for s in SEEDS:
        stacked, single = runs / f"stack-{s}", runs / f"single-{s}"
        episodes = no_clock(stacked / "episodes.csv")
        assert len(episodes) >= 3
        assert episodes == no_clock(single / "episodes.csv")  # the learning curve, exactly
        curves.add(tuple(e["length"] for e in episodes))
        mine, alone = read_rows(stacked / "metrics.csv"), read_rows(single / "metrics.csv")
        assert [r["step"] for r in mine] == [r["step"] for r in alone]
        for a, b in zip(mine, alone, strict=True):  # the first updates' losses and on
            for key in ("critic_loss", "actor_loss", "alpha", "entropy", "q_mean"):
                if b[key]:
                    assert float(a[key]) == pytest.approx(float(b[key]), rel=1e-5), key
        # The environment stream and the warm-up transitions: the final buffers are equal.
        end_mine, end_alone = checkpoint(stacked), checkpoint(single)
        assert end_mine["step"] == end_alone["step"]
        for field in ("obs", "action", "reward", "next_obs", "terminated"):
            assert torch.equal(end_mine["buffer"][field], end_alone["buffer"][field]), field
        summary = json.loads((stacked / "summary.json").read_text())
        assert summary["seed"] == s and summary["stack"]["seeds"] == list(SEEDS)
    assert len(curves) == len(SEEDS)  # three different seeds, three different curves


def test_stack_json_names_the_group_and_its_throughput(runs):
    files = [json.loads((runs / f"stack-{s}" / "stack.json").read_text()) for s in SEEDS]
    assert files[0] == files[1] == files[2]
    data = files[0]
    assert data["seeds"] == list(SEEDS) and data["stack"] == 3 and data["device"] == "cpu"
    assert data["run_dirs"] == [f"stack-{s}" for s in SEEDS] and data["stopped"] == {}
    assert data["throughput"]["env_steps_per_second"] > 0
    assert data["throughput"]["updates_per_second"] > 0


def test_a_rerun_of_a_finished_stack_changes_nothing(runs):
    before = [(runs / f"stack-{s}" / "episodes.csv").read_bytes() for s in SEEDS]
    assert train_stacked(CONFIG, SEEDS, [runs / f"stack-{s}" for s in SEEDS]) == {
        s: 0 for s in SEEDS}
    assert before == [(runs / f"stack-{s}" / "episodes.csv").read_bytes() for s in SEEDS]


# -- resume and divergence ----------------------------------------------------------------
STACK_SCRIPT = """
import sys
from pathlib import Path
from mintime.config import TrainConfig
from mintime.training import train_stacked
config = TrainConfig().replace(**{config!r})
statuses = train_stacked(config, {seeds!r}, [Path(p) for p in {dirs!r}], quiet=True)
sys.exit(max(statuses.values()))
"""


def spawn_stack(dirs: list[Path]) -> subprocess.Popen:
    fields = {k: getattr(CONFIG, k) for k in ("env", "env_kwargs", "formulation", "time_limit",
                                              "hidden", "warmup", "batch_size", "threads",
                                              "steps", "log_every", "checkpoint_every",
                                              "save_every")}
    code = STACK_SCRIPT.format(config=fields, seeds=list(SEEDS), dirs=[str(d) for d in dirs])
    return subprocess.Popen([sys.executable, "-c", code], stderr=subprocess.PIPE, text=True)


def test_a_killed_stack_resumes_exactly_and_a_diverging_seed_stops_alone(runs, tmp_path):
    dirs = [tmp_path / f"stack-{s}" for s in SEEDS]
    process = spawn_stack(dirs)
    records = dirs[0] / "stack.json"
    # Kill it at a random moment after the group's second checkpoint.
    wait_for(lambda: records.is_file() and (json.loads(records.read_text())["checkpoint"]
                                            or {}).get("env_steps", 0) >= 200,
             timeout=300, what="the group's second checkpoint", process=process)
    wait_for(lambda: random.random() < 0.05, timeout=5)
    process.kill()
    process.wait()
    assert not (dirs[1] / "summary.json").exists()
    copies = {}  # the killed group as it stands, twice: for one member alone, for a divergence
    for name in ("alone", "poisoned"):
        copies[name] = tmp_path / name
        copies[name].mkdir()
        for d in dirs:
            subprocess.run(["cp", "-r", str(d), str(copies[name])], check=True)

    # The group resumes (here, in this process): every seed's episodes.csv is the
    # uninterrupted stack's.
    assert train_stacked(CONFIG, SEEDS, dirs, quiet=True) == {s: 0 for s in SEEDS}
    for s, d in zip(SEEDS, dirs, strict=True):
        assert no_clock(d / "episodes.csv") == no_clock(runs / f"stack-{s}" / "episodes.csv")

    # One member continued alone (`mintime train --resume`'s resume, from its newest
    # checkpoint) is its single run.
    alone = copies["alone"] / "stack-1"
    assert resume(alone, quiet=True) == 0
    assert no_clock(alone / "episodes.csv") == no_clock(runs / "single-1" / "episodes.csv")

    # Seed 1's critic poisoned in the checkpoint the group resumes from: seed 1 is stopped
    # and reported, seeds 0 and 2 go on exactly as before.
    group = [copies["poisoned"] / f"stack-{s}" for s in SEEDS]
    record = json.loads((group[1] / "stack.json").read_text())["checkpoint"]
    run = RunDir.open(group[1])
    step = record["steps"]["1"]
    state = run.load_checkpoint(step=step)
    weights = state["agent"]["critic"]["weights.0"]
    state["agent"]["critic"]["weights.0"] = torch.full_like(weights, float("nan"))
    del state["step"], state["format"]
    run.save_checkpoint(step, state)
    for later in run.checkpoint_steps():
        if later > step:
            (run.checkpoints / f"step_{later}.pt").unlink()
    statuses = train_stacked(CONFIG, SEEDS, group, quiet=False)  # (with its progress bar)
    assert statuses == {0: 0, 1: 1, 2: 0}
    summary = json.loads((group[1] / "summary.json").read_text())
    assert "non-finite critic_loss" in summary["diverged"]
    stack = json.loads((group[0] / "stack.json").read_text())
    assert list(stack["stopped"]) == ["1"] and "diverged" in stack["stopped"]["1"]
    for s in (0, 2):
        assert no_clock(group[s] / "episodes.csv") == no_clock(
            runs / f"stack-{s}" / "episodes.csv")


# -- bad input ----------------------------------------------------------------------------
def test_what_cannot_be_stacked_is_refused_before_anything_is_written(runs, tmp_path):
    ordinary = RunDir.create(tmp_path / "ordinary", CONFIG).path  # started, not finished
    with pytest.raises(UserError, match="ordinary run"):
        train_stacked(CONFIG, [0, 1], [ordinary, tmp_path / "new"])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ordinary"]
    subprocess.run(["rm", "-r", str(ordinary)], check=True)
    with pytest.raises(UserError, match="--mode sync"):
        train_stacked(CONFIG.replace(mode="async"), [0], [tmp_path / "a"])
    with pytest.raises(UserError, match="vector-observation"):
        train_stacked(CONFIG.replace(env="visual-reacher-easy", env_kwargs={}), [0],
                      [tmp_path / "b"])
    with pytest.raises(UserError, match="own seed"):
        train_stacked(CONFIG, [0, 0], [tmp_path / "c", tmp_path / "d"])
    assert not list(tmp_path.iterdir())
