"""`--mode async` (a real learner process) and `--mode eval`, and their bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mintime.cli import main
from mintime.loops.learner_process import SharedPolicy
from tests import helpers
from tests.helpers import (
    TOKEN,
    initial_policy_returns,
    one_line_error,
    read_rows,
    spawn,
    wait_for,
)

# The shared fast run with a one-thread learner process.
FAST = [*helpers.FAST, "--learner-threads", "1"]


def test_shared_policy_copies_only_new_complete_versions():
    source = [torch.randn(3, 4), torch.randn(4)]
    shared = SharedPolicy(source)
    target = [torch.zeros(3, 4), torch.zeros(4)]
    assert shared.read_into(target, 0) == 0 and not target[0].any()  # nothing published
    shared.publish(source)
    version = shared.read_into(target, 0)
    assert version == 2 and torch.equal(target[0], source[0]) and torch.equal(target[1],
                                                                             source[1])
    shared.version += 1  # a writer in the middle of a copy: the reader keeps what it has
    source[0].add_(1.0)
    shared.flat[:12] = source[0].reshape(-1)
    assert shared.read_into(target, version) == version
    assert not torch.equal(target[0], source[0])


@pytest.fixture(scope="module")
def async_run(tmp_path_factory) -> Path:
    run = tmp_path_factory.mktemp("async") / "run"
    assert main(["train", *FAST, "--mode", "async", "--steps", "2000",
                 "--checkpoint-every", "1000", "--save-every", "1000", "--log-every", "250",
                 "--run-dir", str(run)]) == 0
    return run


def test_async_training_updates_in_the_learner_with_finite_losses(async_run):
    summary = json.loads((async_run / "summary.json").read_text())
    assert summary["mode"] == "async"
    assert summary["transitions_received"] == summary["env_steps"]
    # The learner's cap: at most 0.5 updates per transition after the warm-up.
    assert 0 < summary["updates"] <= 0.5 * (summary["env_steps"] - 100 + 1)
    assert summary["learner_updates_per_second"] > 0
    trained = [r for r in read_rows(async_run / "metrics.csv") if r["critic_loss"]]
    assert trained and all(np.isfinite(float(r[k])) for r in trained
                           for k in ("critic_loss", "actor_loss", "alpha"))
    # The actor acts with the learner's weights: the snapshot's actor is no longer the
    # initial one (whose output layer is zero).
    snapshot = torch.load(async_run / "snapshots" / f"step_{summary['step']}.pt",
                          weights_only=False)
    last_weight = [v for k, v in snapshot["policy"]["actor"].items() if "weights" in k][-1]
    assert last_weight.abs().sum() > 0
    assert len(read_rows(async_run / "timing.csv")) == summary["env_steps"]


def test_async_resume_continues_the_learner_state(async_run, tmp_path):
    import shutil

    run = tmp_path / "resumed"
    shutil.copytree(async_run, run)
    before = json.loads((run / "summary.json").read_text())
    assert main(["train", "--resume", str(run), "--steps", "3000", "--quiet"]) == 0
    after = json.loads((run / "summary.json").read_text())
    assert after["step"] >= 3000 and after["env_steps"] > before["env_steps"]
    # The buffer's history and the update count went on from the checkpoint.
    assert after["transitions_received"] == after["env_steps"]
    assert after["updates"] > before["updates"]
    steps = [int(r["step"]) for r in read_rows(run / "episodes.csv")]
    assert steps == sorted(steps)


def test_eval_mode_acts_with_a_snapshot_and_learns_nothing(async_run, tmp_path):
    snapshot = sorted((async_run / "snapshots").glob("*.pt"))[-1]
    run = tmp_path / "eval"
    assert main(["train", *FAST, "--mode", "eval", "--policy", str(snapshot), "--steps", "400",
                 "--realtime", "--dt", "0.002", "--run-dir", str(run)]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["updates"] == 0 and summary["policy"] == str(snapshot)
    for name in ("episodes.csv", "timing.csv", "summary.json"):
        assert (run / name).is_file()
    assert len(read_rows(run / "timing.csv")) == summary["env_steps"]
    assert not list((run / "checkpoints").glob("*.pt"))


@pytest.mark.parametrize(("args", "message"), [
    (["--mode", "fast"], "unknown mode"),
    (["--mode", "remote"], "needs --remote"),
    (["--mode", "remote-local"], "needs --remote"),
    (["--mode", "remote-local", "--remote", "localhost:5555"], "tcp://HOST:PORT"),
    (["--mode", "remote-local", "--remote", "tcp://127.0.0.1:1"], "--token"),
    (["--mode", "remote-local", "--remote", "tcp://127.0.0.1:1", "--token", TOKEN,
      "--on-learner-loss", "wait"], "on_learner_loss"),
    (["--mode", "eval"], "needs --policy"),
    (["--mode", "eval", "--policy", "/nonexistent/step_1.pt"], "no such snapshot"),
    (["--mode", "async", "--max-updates-per-step", "0"], "max_updates_per_step"),
    (["--mode", "async", "--learner-threads", "0"], "learner_threads"),
])
def test_bad_mode_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    run = tmp_path / "r"
    assert main(["train", *FAST, *args, "--run-dir", str(run)]) == 2
    assert message in one_line_error(capsys)
    assert not run.exists()


def test_eval_policy_that_does_not_fit_the_task_exit_2(async_run, tmp_path, capsys):
    snapshot = sorted((async_run / "snapshots").glob("*.pt"))[-1]
    run = tmp_path / "r"
    assert main(["train", "--env", "reacher-easy", "--mode", "eval", "--policy",
                 str(snapshot), "--quiet", "--run-dir", str(run)]) == 2
    assert "do not fit" in capsys.readouterr().err
    assert not run.exists()


def test_sigterm_checkpoints_the_learner_and_the_run_resumes(tmp_path):
    import signal

    import mintime.rundir as rundir

    run = tmp_path / "r"
    process = spawn("train", *FAST, "--mode", "async", "--steps", "1000000",
                    "--checkpoint-every", "100000", "--run-dir", str(run))
    wait_for(lambda: process.poll() is not None or (
        (run / "episodes.csv").is_file() and len(read_rows(run / "episodes.csv")) > 30))
    assert process.poll() is None
    process.send_signal(signal.SIGTERM)
    # The checkpoint waits for the learner's state, which comes after every transition queued
    # before it: on a busy machine that backlog takes a while (the learner's own bound: 300 s).
    assert process.wait(timeout=360) == 0
    assert "checkpoint saved" in process.stderr.read()
    state = rundir.RunDir(run).load_checkpoint()
    assert state["learner"]["received"] == state["counters"]["env_steps"]
    assert len(state["buffer"]["reward"]) == state["counters"]["env_steps"]
    step = state["counters"]["step"]
    assert main(["train", "--resume", str(run), "--steps", str(step + 300), "--quiet"]) == 0
    summary = json.loads((run / "summary.json").read_text())
    assert summary["step"] >= step + 300
    assert summary["transitions_received"] == summary["env_steps"]


#: The updates the synchronous learning test makes in its 12000-step budget (about 3,850:
#: 0.5 per env step after the warm-up), which the async test waits for.
SYNC_UPDATES = 3800
#: Resumes the async test may need on a busy machine (the wait's bound), each sized for the
#: missing updates at the rate the learner kept so far, 4000 to 100000 steps.
MAX_RESUMES = 10


def test_async_sac_learns_minimum_time_dot_reacher(tmp_path):
    """Async SAC at 250 Hz (dt 4 ms) improves clearly over the initial policy once its learner
    has made the synchronous learning test's updates (its threshold; about 35 s when idle).

    How many updates the learner fits into a step budget depends on the machine, not on the
    code: it runs niced beside the actor's real-time loop, and with other processes on the
    cores it made 730 to 3,500 updates in 12000 steps; below about 3,000 the policy had not
    learned yet, which read as "the actor never took up the learner's weights" (it did: the
    policy reads equal the updates). So the run is resumed, for as many steps as the missing
    updates need at the rate so far, until the learner has made them: the test waits for the
    event it needs instead of assuming a speed."""
    import math

    run = tmp_path / "learn"
    assert main(["train", "--env", "dot-reacher-easy", "--time-limit", "50", "--hidden",
                 "64,64", "--steps", "12000", "--threads", "1", "--learner-threads", "1",
                 "--quiet", "--seed", "0", "--mode", "async", "--realtime", "--dt", "0.004",
                 "--run-dir", str(run)]) == 0
    first = summary = json.loads((run / "summary.json").read_text())
    reads = first["policy_reads"]  # new weights taken up (each session counts its own)
    for _ in range(MAX_RESUMES):
        if summary["updates"] >= SYNC_UPDATES:
            break
        rate = max(summary["updates"] / summary["step"], 1e-3)  # updates per step so far
        more = min(max(math.ceil(1.2 * (SYNC_UPDATES - summary["updates"]) / rate), 4000),
                   100_000)
        assert main(["train", "--resume", str(run), "--steps", str(summary["step"] + more),
                     "--quiet"]) == 0
        summary = json.loads((run / "summary.json").read_text())
        reads += summary["policy_reads"]
    assert summary["updates"] >= SYNC_UPDATES, summary
    initial = initial_policy_returns(steps=12000, time_limit=50, reset_penalty=20, seed=1)
    learned = [float(r["return"]) for r in read_rows(run / "episodes.csv")][-20:]
    assert summary["updates"] > 1000
    assert reads > 100, (reads, first)  # the actor acts with the learner's weights
    assert np.mean(learned) > 0.25 * np.mean(initial), (np.mean(learned), np.mean(initial),
                                                        summary)


def _children(pid: int) -> list[int]:
    """The processes whose parent is `pid` (from /proc)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def test_the_learner_process_ends_when_its_actor_is_killed(tmp_path):
    """SIGKILL of the actor: its learner process must not go on updating for no one (it had
    a backlog of allowed updates to work through first: minutes of a core, starving the next
    run on the machine)."""
    import os
    import signal

    run = tmp_path / "r"
    # A cap far above what the learner can do: it always has an update allowed.
    process = spawn("train", *FAST, "--mode", "async", "--steps", "1000000",
                    "--max-updates-per-step", "1000", "--log-every", "100", "--run-dir", str(run))
    try:
        wait_for(lambda: (run / "metrics.csv").is_file() and any(
            r["updates"] not in ("", "0") for r in read_rows(run / "metrics.csv")),
            timeout=600, what="the learner's first updates", process=process)
        learners = _children(process.pid)
        assert learners, "no learner process"
    finally:
        process.send_signal(signal.SIGKILL)
        process.wait()

    def ended(pid: int) -> bool:
        try:
            return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
        except OSError:
            return True

    try:
        wait_for(lambda: all(ended(pid) for pid in learners), timeout=120,
                 what="the orphaned learner to end")
    finally:
        for pid in learners:
            if not ended(pid):
                os.kill(pid, signal.SIGKILL)


def test_a_copied_learner_state_shares_no_memory_with_the_learner():
    """The learner process answers a checkpoint request with `state_dict(copy=True)`, which its
    queue's feeder thread pickles later (moving each tensor's storage into shared memory) while
    updates go on. A tensor shared with the live learner is then written by one thread while
    another moves it: heap corruption ("malloc_consolidate(): unaligned fastbin chunk detected"
    and a dead learner, seen once under load). So no storage may be shared."""
    import torch

    from mintime.config import TrainConfig
    from mintime.learner import Learner, resolve_device
    from mintime.registry import make

    config = TrainConfig.from_dict({"env": "dot-reacher-easy", "hidden": [16, 16],
                                    "warmup": 40, "batch_size": 32, "steps": 100}, "the test")
    env = make(config.env)
    learner = Learner(config, env.observation_space, env.action_space, resolve_device("cpu"))
    obs, _ = env.reset(seed=0)
    for _ in range(64):
        action = env.action_space.sample()
        next_obs, reward, terminated, truncated, _ = env.step(action)
        learner.add(obs, action, reward, next_obs, terminated)
        obs = next_obs if not (terminated or truncated) else env.reset()[0]
    learner.update(step=64)

    def pointers(value) -> set[int]:
        if isinstance(value, torch.Tensor):
            return {value.untyped_storage().data_ptr()} if value.numel() else set()
        if isinstance(value, dict):
            return set().union(*map(pointers, value.values())) if value else set()
        if isinstance(value, list | tuple):
            return set().union(*map(pointers, value)) if value else set()
        return set()

    # Both states stay alive while compared: a freed temporary's address may be reused.
    live_state, copied_state = learner.state_dict(copy=False), learner.state_dict(copy=True)
    live = pointers(live_state) | pointers(learner.metric_sum)
    copied = pointers(copied_state)
    assert copied and not (copied & live)
