"""`mintime sweep`: expansion and validation, a local sweep, resume after SIGINT, a failed run
among good ones, a Ray sweep, and `--batched` (the stacks' plan, their worker, a batched sweep
against the same seeds trained alone). The sweeps train for real, tiny runs on dot-reacher."""

from __future__ import annotations

import json
import re
import signal
from pathlib import Path

import pytest
import torch
import yaml

from mintime.cli import main
from mintime.config import TrainConfig, dump_config, load_config
from mintime.errors import UserError
from mintime.sweep import (
    OnDisk,
    SweepRun,
    expand,
    format_table,
    load_sweep,
    plan_units,
    read_index,
    run_stack,
    run_sweep,
)
from mintime.sweep import worker as sweep_worker
from mintime.sweep.backends import ray_resources
from tests.helpers import (
    one_line_error,
    read_rows,
    spawn,
    tree_digest,
    wait_for,
    without_clock,
)

# Tiny runs: a few hundred steps, small networks, a large goal region (many task episodes).
BASE = {"env": "dot-reacher-easy", "env_kwargs": {"pos_tolerance": 0.5, "vel_tolerance": 0.3},
        "steps": 300, "warmup": 100, "batch_size": 32, "hidden": [16, 16], "time_limit": 20,
        "episode_length": 100}


def write_spec(path: Path, grid: dict, **base) -> Path:
    path.write_text(yaml.safe_dump({"base": {**BASE, **base}, "grid": grid}, sort_keys=False))
    return path


def sweep(*args: str) -> int:
    return main(["sweep", *args])


def statuses(out: Path) -> dict[str, str]:
    return {row["name"]: row["status"] for row in read_index(out)}


# -- expansion ----------------------------------------------------------------------------
def test_grid_expands_to_the_product_in_grid_order():
    runs = expand({"base": {"env": "reacher-easy", "steps": 100000, "time_limit": 1000},
                   "grid": {"formulation": ["min-time", "guiding", "contact"],
                            "seed": [0, 1, 2]}})
    assert [r.name for r in runs] == [f"formulation={f},seed={s}"
                                      for f in ("min-time", "guiding", "contact")
                                      for s in (0, 1, 2)]
    assert [(r.config.formulation, r.config.seed) for r in runs][:4] == [
        ("min-time", 0), ("min-time", 1), ("min-time", 2), ("guiding", 0)]
    assert all(r.config.steps == 100000 and r.config.env == "reacher-easy" for r in runs)
    assert runs[4].values == {"formulation": "guiding", "seed": 1}


def test_values_a_formulation_ignores_make_one_run_not_several():
    runs = expand({"base": {"time_limit": 50},
                   "grid": {"formulation": ["min-time", "guiding"], "time_limit": [10, 20],
                            "seed": [0, 1]}})
    assert [r.name for r in runs] == [
        "formulation=min-time,time_limit=10,seed=0", "formulation=min-time,time_limit=10,seed=1",
        "formulation=min-time,time_limit=20,seed=0", "formulation=min-time,time_limit=20,seed=1",
        "formulation=guiding,seed=0", "formulation=guiding,seed=1"]
    guiding = [r.config for r in runs if r.config.formulation == "guiding"]
    assert all(c.time_limit == 50 for c in guiding)  # the base's value, not a grid cell's
    # episode_length belongs to guiding and contact only
    runs = expand({"base": {}, "grid": {"formulation": ["min-time", "contact"],
                                        "episode_length": [100, 200]}})
    assert [r.name for r in runs] == ["formulation=min-time",
                                      "formulation=contact,episode_length=100",
                                      "formulation=contact,episode_length=200"]


def test_run_names_come_from_the_checked_values_and_are_filesystem_safe():
    # YAML reads 3e-4 as a string; the config reads it as 0.0003: one run.
    runs = expand({"base": {}, "grid": {"actor_lr": ["3e-4", 0.0003, 0.001],
                                        "hidden": [[64, 64]], "device": ["cuda:0"]}})
    assert [r.name for r in runs] == ["actor_lr=0.0003,hidden=64-64,device=cuda_0",
                                      "actor_lr=0.001,hidden=64-64,device=cuda_0"]
    assert runs[0].config.hidden == (64, 64)
    assert expand({"base": {"seed": 3}, "grid": {}})[0].name == "base"
    for run in runs:
        assert re.fullmatch(r"[A-Za-z0-9._+=,-]+", run.name)
    with pytest.raises(UserError, match="both be named env=a_b"):
        expand({"base": {}, "grid": {"env": ["a/b", "a_b"]}})


def test_a_file_and_a_dict_give_the_same_runs(tmp_path):
    grid = {"formulation": ["min-time", "guiding"], "seed": [0, 1]}
    from_file = expand(load_sweep(write_spec(tmp_path / "s.yaml", grid)))
    from_dict = expand({"base": BASE, "grid": grid})
    assert [(r.name, r.config) for r in from_file] == [(r.name, r.config) for r in from_dict]


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("base: {steps: [unclosed\n", "not valid YAML at line 2"),
        ("base: {stpes: 10}\n", "unknown config field(s) in base: stpes"),
        ("grid: {sede: [0, 1]}\n", "unknown config field(s) in grid: sede"),
        ("grid: {seed: []}\n", "grid.seed must be a non-empty list"),
        ("grid: {seed: 3}\n", "grid.seed must be a non-empty list"),
        ("base: [1, 2]\n", "base must be a mapping"),
        ("grids: {seed: [0]}\n", "unknown key(s) grids"),
        ("- 1\n", "expected a mapping with base and grid"),
        ("grid: {seed: [0, x]}\n", "seed must be an integer, got 'x'"),
        ("grid: {steps: [100, -5]}\n", "steps must be positive"),
        ("grid: {env: [dot-reacher-easy, reacher-medium]}\n", "unknown env"),
        ("grid: {formulation: [min-time, dense]}\n", "unknown formulation"),
    ],
)
def test_bad_sweep_files_are_one_line_and_exit_2(tmp_path, capsys, text, message):
    spec = tmp_path / "s.yaml"
    spec.write_text(text)
    out = tmp_path / "out"
    assert sweep(str(spec), "--out", str(out)) == 2
    assert message in one_line_error(capsys)
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--workers", "0"], "--workers must be a positive integer"),
        (["--workers", "two"], "--workers must be a positive integer"),
        (["--backend", "slurm"], "unknown backend 'slurm'"),
        (["--address", "auto"], "--backend ray"),
        (["--batched", "--max-stack", "0"], "--max-stack must be a positive integer"),
        (["--batched", "--max-stack", "x"], "--max-stack must be a positive integer"),
        (["--max-stack", "2"], "--max-stack is for --batched"),
        (["--device", "tpu"], "--device must be cpu, cuda, cuda:N or auto"),
    ],
)
def test_bad_flags_are_one_line_and_exit_2(tmp_path, capsys, args, message):
    spec = write_spec(tmp_path / "s.yaml", {"seed": [0]})
    assert sweep(str(spec), "--out", str(tmp_path / "out"), *args) == 2
    assert message in one_line_error(capsys)
    assert not (tmp_path / "out").exists()
    assert sweep(str(tmp_path / "missing.yaml")) == 2
    assert "sweep file not found" in capsys.readouterr().err


# -- a local sweep ------------------------------------------------------------------------
GRID = {"formulation": ["min-time", "guiding"], "time_limit": [20, 40]}


@pytest.fixture(scope="module")
def local_sweep(tmp_path_factory):
    """Three runs (guiding ignores time_limit), two at a time, through the Python API."""
    out = tmp_path_factory.mktemp("sweep") / "out"
    result = run_sweep({"base": BASE, "grid": GRID}, out, workers=2, quiet=True)
    return out, result


def test_local_sweep_trains_every_run_into_a_normal_run_directory(local_sweep):
    out, result = local_sweep
    expected = expand({"base": BASE, "grid": GRID})
    assert [r.name for r in result.runs] == [r.name for r in expected] == [
        "formulation=min-time,time_limit=20", "formulation=min-time,time_limit=40",
        "formulation=guiding"]
    assert [r.status for r in result.runs] == ["done"] * 3 and result.exit_status() == 0
    for run, want in zip(result.runs, expected, strict=True):
        assert run.run_dir == out / "runs" / run.name
        summary = json.loads((run.run_dir / "summary.json").read_text())
        assert summary["step"] >= 300 and summary["formulation"] == want.config.formulation
        assert load_config(run.run_dir / "config.yaml") == want.config  # threads left unset
        # ...and the worker ran it with one torch thread, its output in logs/NAME.log
        log = (out / "logs" / f"{run.name}.log").read_text()
        assert "torch threads: 1" in log and "starting" in log
    assert load_config(out / "runs" / "formulation=guiding" / "config.yaml").time_limit == 20
    assert load_sweep(out / "sweep.yaml").grid == GRID
    assert statuses(out) == {r.name: "done" for r in expected}
    assert not list((out / "errors").iterdir())


def test_rerun_of_a_finished_sweep_skips_every_run_untouched(local_sweep, capsys):
    out, _ = local_sweep
    before = tree_digest(out / "runs")
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*/summary.json")}
    spec = write_spec(out.parent / "same.yaml", GRID)
    assert sweep(str(spec), "--out", str(out), "--quiet") == 0
    assert "3 runs: 3 skipped" in capsys.readouterr().out
    assert tree_digest(out / "runs") == before
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert set(statuses(out).values()) == {"skipped"}


def test_a_different_spec_or_a_foreign_directory_is_refused(local_sweep, tmp_path, capsys):
    out, _ = local_sweep
    before = tree_digest(out)
    other = write_spec(tmp_path / "other.yaml", {**GRID, "seed": [0, 1]})
    assert sweep(str(other), "--out", str(out)) == 2
    assert "holds a different sweep" in one_line_error(capsys)
    assert tree_digest(out) == before
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    assert sweep(str(other), "--out", str(foreign)) == 2
    assert "not a sweep directory" in capsys.readouterr().err
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]


# -- failures -----------------------------------------------------------------------------
def test_a_failed_run_is_reported_and_the_others_finish(tmp_path, capsys):
    # An absurd critic step size passes the config's checks and diverges at its first update.
    spec = write_spec(tmp_path / "s.yaml", {"critic_lr": [1e30, 3e-4]})
    out = tmp_path / "out"
    assert sweep(str(spec), "--out", str(out), "--workers", "2", "--quiet") == 1
    table = capsys.readouterr().out
    bad, good = "critic_lr=1e+30", "critic_lr=0.0003"
    assert re.search(rf"{re.escape(bad)}\s+failed .*non-finite", table)
    assert re.search(rf"{re.escape(good)}\s+done", table)
    assert statuses(out) == {bad: "failed", good: "done"}
    assert "non-finite" in read_index(out)[0]["error"]
    assert (out / "runs" / good / "summary.json").is_file()
    assert not (out / "runs" / bad / "summary.json").exists()
    assert "TrainingDiverged" in (out / "errors" / f"{bad}.txt").read_text()
    assert not (out / "errors" / f"{good}.txt").exists()


def test_a_run_directory_holding_another_run_fails_that_run_only(tmp_path):
    spec = {"base": BASE, "grid": {"seed": [0, 1]}}
    out = tmp_path / "out"
    (out / "runs" / "seed=0").mkdir(parents=True)
    (out / "sweep.yaml").write_text(yaml.safe_dump(spec))
    stranger = TrainConfig(env="dot-reacher-hard")
    (out / "runs" / "seed=0" / "config.yaml").write_text(dump_config(stranger))
    # seed=1 is given a finished-looking directory of its own config: skipped, not trained.
    (out / "runs" / "seed=1").mkdir()
    (out / "runs" / "seed=1" / "config.yaml").write_text(
        dump_config(expand(spec)[1].config))
    (out / "runs" / "seed=1" / "summary.json").write_text("{}")
    result = run_sweep(spec, out, quiet=True)
    assert [(r.name, r.status) for r in result.runs] == [("seed=0", "failed"),
                                                          ("seed=1", "skipped")]
    assert "another config" in result.runs[0].error and result.exit_status() == 1
    assert load_config(out / "runs" / "seed=0" / "config.yaml") == stranger
    assert "another config" in (out / "errors" / "seed=0.txt").read_text()


# -- resume -------------------------------------------------------------------------------
def test_interrupted_sweep_resumes_skipping_done_runs(tmp_path):
    """SIGINT the sweep while its second run trains: the first stays as it is, the second is
    checkpointed and later resumed (not restarted)."""
    spec = write_spec(tmp_path / "s.yaml", {"steps": [300, 3000]}, checkpoint_every=100)
    out = tmp_path / "out"
    short, long = out / "runs" / "steps=300", out / "runs" / "steps=3000"
    process = spawn("sweep", str(spec), "--out", str(out), "--workers", "1", "--quiet",
                    stdout=True)
    # Two runs' start-up and the first one's training: minutes on a busy machine.
    wait_for(lambda: (short / "summary.json").is_file()
             and any((long / "checkpoints").glob("*.sha256")), timeout=600, process=process)
    process.send_signal(signal.SIGINT)
    assert process.wait(timeout=300) == 128 + signal.SIGINT, process.stderr.read()
    assert "stopped by SIGINT" in process.stdout.read()
    assert statuses(out) == {"steps=300": "done", "steps=3000": "interrupted"}
    assert not (long / "summary.json").exists()
    stopped_at = max(int(p.stem.split("_")[1]) for p in (long / "checkpoints").glob("*.pt"))
    assert 100 <= stopped_at < 3000
    rows_before = read_rows(long / "episodes.csv")
    summary_before = (short / "summary.json").read_bytes()
    mtime_before = (short / "summary.json").stat().st_mtime_ns

    assert sweep(str(spec), "--out", str(out), "--workers", "1", "--quiet") == 0
    assert statuses(out) == {"steps=300": "skipped", "steps=3000": "resumed"}
    assert (short / "summary.json").read_bytes() == summary_before
    assert (short / "summary.json").stat().st_mtime_ns == mtime_before
    assert json.loads((long / "summary.json").read_text())["step"] >= 3000
    # Resumed, not restarted: the rows written before the stop are kept as they were, wall
    # times included (a restart would have written them again, at other times).
    rows_after = read_rows(long / "episodes.csv")
    assert rows_before and len(rows_after) > len(rows_before)
    assert rows_after[:len(rows_before)] == rows_before
    log = (out / "logs" / "steps=3000.log").read_text()
    assert "resuming" in log and "from step 0" not in log


# -- Ray ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def ray_sweep(tmp_path_factory):
    """Seeds 0 and 1 (time limit 20), each run a Ray task; seed 1 is also the batched
    sweep's ordinary twin."""
    root = tmp_path_factory.mktemp("ray")
    spec = write_spec(root / "s.yaml", {"seed": [0, 1]}, threads=1)
    out = root / "out"
    process = spawn("sweep", str(spec), "--out", str(out), "--backend", "ray", "--workers", "2",
                    "--quiet", stdout=True)
    stdout, stderr = process.communicate(timeout=300)
    return spec, out, process, stdout, stderr


def test_ray_backend_runs_a_sweep_on_a_local_ray_instance(ray_sweep):
    spec, out, process, stdout, stderr = ray_sweep
    assert process.returncode == 0, stderr
    assert "2 runs: 2 done" in stdout
    assert statuses(out) == {"seed=0": "done", "seed=1": "done"}
    for run in expand(load_sweep(spec)):
        assert (out / "runs" / run.name / "summary.json").is_file()
        assert load_config(out / "runs" / run.name / "config.yaml") == run.config
    # The runs ran in Ray's worker processes, not in the sweep's.
    pids = {re.search(r"\(pid (\d+)\)", (out / "logs" / f"seed={s}.log").read_text()).group(1)
            for s in (0, 1)}
    assert str(process.pid) not in pids


# -- --batched: the plan ------------------------------------------------------------------
def _runs(grid: dict, **base) -> list[SweepRun]:
    return expand({"base": {**BASE, **base}, "grid": grid})


def _plan(runs, disk=None, batched=True, max_stack=None, refusal=lambda config: None):
    disk = {r.name: OnDisk("new") for r in runs} | (disk or {})
    units, warnings = plan_units(runs, disk, batched, max_stack, refusal)
    return [(u.name, u.seeds, u.stacked) for u in units], warnings


def test_thirty_seeds_with_max_stack_8_are_stacks_of_8_8_8_6_in_seed_order():
    runs = _runs({"seed": list(range(29, -1, -1))})  # the grid lists them backwards
    units, warnings = _plan(runs, max_stack=8)
    assert units == [("seed=0-7", tuple(range(8)), True), ("seed=8-15", tuple(range(8, 16)), True),
                     ("seed=16-23", tuple(range(16, 24)), True),
                     ("seed=24-29", tuple(range(24, 30)), True)] and warnings == []
    assert _plan(runs)[0] == [("seed=0-29", tuple(range(30)), True)]  # default: all of a group
    assert _plan(runs) == _plan(runs)  # the same sweep, the same stacks


def test_runs_that_differ_only_in_seed_form_a_group_in_grid_order():
    runs = _runs({"time_limit": [20, 40], "seed": [0, 2, 5], "formulation": ["min-time",
                                                                             "guiding"]})
    units, _ = _plan(runs)
    assert units == [
        ("time_limit=20,seed=0+2+5,formulation=min-time", (0, 2, 5), True),
        ("seed=0+2+5,formulation=guiding", (0, 2, 5), True),  # guiding ignores time_limit
        ("time_limit=40,seed=0+2+5,formulation=min-time", (0, 2, 5), True)]
    # without --batched every run is its own unit, in grid order
    assert _plan(runs, batched=False)[0] == [(r.name, (r.config.seed,), False) for r in runs]


def test_a_rerun_keeps_recorded_stacks_resumes_old_runs_alone_and_skips_done_ones():
    runs = _runs({"seed": list(range(8))})
    names = [r.name for r in runs]
    group = tuple(names[2:5])  # an earlier --batched sweep's stack.json: seeds 2-4
    disk = {names[0]: OnDisk("done"),  # finished: in no unit
            names[1]: OnDisk("partial"),  # interrupted, without --batched: alone
            **{n: OnDisk("partial", group) for n in group},
            names[5]: OnDisk("done", group=tuple(names[5:7])),  # a finished stack's member
            names[6]: OnDisk("partial", tuple(names[5:7]))}  # ...whose other one is not
    units, _ = _plan(runs, disk, max_stack=2)
    assert units == [("seed=1", (1,), False),
                     ("seed=2-4", (2, 3, 4), True),  # as recorded, whatever max_stack says
                     ("seed=5-6", (5, 6), True),  # the group resumes (train_stacked skips 5)
                     ("seed=7", (7,), True)]
    # without --batched the recorded groups still resume as groups
    assert _plan(runs, disk, batched=False)[0] == [
        ("seed=1", (1,), False), ("seed=2-4", (2, 3, 4), True), ("seed=5-6", (5, 6), True),
        ("seed=7", (7,), False)]
    # the stacks of a group are the same when some of its stacks started before
    fresh = _runs({"seed": list(range(10))})
    first, _ = _plan(fresh, max_stack=4)
    started = {n: OnDisk("partial", tuple(n for n in (r.name for r in fresh[4:8])))
               for n in (r.name for r in fresh[4:8])}
    assert _plan(fresh, started, max_stack=4)[0] == first


def test_runs_that_cannot_be_stacked_train_alone_with_one_warning_line():
    runs = _runs({"time_limit": [20, 40], "seed": [0, 1]})
    units, warnings = _plan(runs, refusal=lambda c: "mode async" if c.time_limit == 40 else None)
    assert units == [("time_limit=20,seed=0-1", (0, 1), True),
                     ("time_limit=40,seed=0", (0,), False), ("time_limit=40,seed=1", (1,), False)]
    assert warnings == ["time_limit=40,seed=0-1: cannot be stacked (mode async); trained one "
                        "run at a time"]
    assert "--mode async" in sweep_worker.stack_refusal(runs[0].config.replace(mode="async"))
    assert sweep_worker.stack_refusal(runs[0].config) is None
    assert "pixel task" in sweep_worker.stack_refusal(
        TrainConfig(env="visual-reacher-easy", formulation="guiding"))


def test_ray_places_a_stack_on_cuda_on_one_gpu():
    task = {"name": "seed=0-1", "config": TrainConfig(device="cuda").to_dict(),
            "members": [{"name": "seed=0"}, {"name": "seed=1"}]}
    assert ray_resources(task) == {"num_cpus": 1, "num_gpus": 1}
    assert ray_resources({**task, "config": TrainConfig(device="cpu").to_dict()}) == {
        "num_cpus": 1}
    assert ray_resources({"name": "seed=0", "config": task["config"]}) == {"num_cpus": 1}


def test_a_stack_that_raises_fails_its_unfinished_seeds_and_a_diverged_seed_fails_alone(
        tmp_path, monkeypatch):
    runs = _runs({"seed": [0, 1, 2]}, threads=1)
    members = [{"name": r.name, "run_dir": str(tmp_path / r.name), "seed": r.config.seed}
               for r in runs]
    task = {"name": "seed=0-2", "log": str(tmp_path / "stack.log"),
            "config": runs[0].config.to_dict(), "members": members}

    class Broken:
        @staticmethod
        def train_stacked(config, seeds, run_dirs, quiet=False, own_process=True):
            for path in run_dirs:  # new runs: train_stacked makes their directories
                Path(path).mkdir(exist_ok=True)
            (Path(run_dirs[0]) / "summary.json").write_text(
                json.dumps({"diverged": "non-finite critic loss at step 120"}))
            if len(seeds) == 3:
                raise RuntimeError("CUDA error: out of memory")
            return {0: 1, 1: 0, 2: 0}

    monkeypatch.setattr(sweep_worker, "trainer", lambda: Broken)
    monkeypatch.setattr(sweep_worker, "run_state", lambda path, config: "new")
    result = run_stack(task)["runs"]
    assert result["seed=0"]["status"] == "failed"
    assert result["seed=0"]["error"] == "diverged: non-finite critic loss at step 120"
    for name in ("seed=1", "seed=2"):
        assert result[name]["status"] == "failed"
        assert result[name]["error"] == "RuntimeError: CUDA error: out of memory"
    assert "RuntimeError: CUDA error: out of memory" in result["seed=1"]["traceback"]
    # returned normally: the diverged seed fails alone, the others stopped by a signal
    result = run_stack({**task, "members": members[:2]})["runs"]
    assert result["seed=0"]["status"] == "failed"
    assert result["seed=1"] == {"status": "interrupted", "error": None, "traceback": None}


# -- --batched: a real sweep ---------------------------------------------------------------
BATCHED = {"time_limit": [20, 40], "seed": [0, 1]}


@pytest.fixture(scope="module")
def batched_sweep(tmp_path_factory):
    """Two stacks of seeds 0 and 1 (time limits 20 and 40), on CPU, two at a time."""
    out = tmp_path_factory.mktemp("batched") / "out"
    result = run_sweep({"base": BASE, "grid": BATCHED}, out, workers=2, quiet=True,
                       batched=True, device="cpu")
    return out, result


def test_batched_sweep_trains_stacks_into_ordinary_run_directories(batched_sweep):
    out, result = batched_sweep
    expected = expand({"base": {**BASE, "device": "cpu"}, "grid": BATCHED})
    assert [(r.name, r.status, r.stack) for r in result.runs] == [
        (f"time_limit={t},seed={s}", "done", f"time_limit={t},seed=0-1")
        for t in (20, 40) for s in (0, 1)] and result.exit_status() == 0
    for run, want in zip(result.runs, expected, strict=True):
        assert load_config(run.run_dir / "config.yaml") == want.config  # device: cpu
        assert json.loads((run.run_dir / "summary.json").read_text())["step"] >= 300
        stack = json.loads((run.run_dir / "stack.json").read_text())
        t = want.config.time_limit
        assert stack["seeds"] == [0, 1] and stack["stack"] == 2 and stack["device"] == "cpu"
        assert [Path(p).name for p in stack["run_dirs"]] == [
            f"time_limit={t},seed=0", f"time_limit={t},seed=1"]
        assert (out / "logs" / f"time_limit={t},seed=0-1.log").is_file()
    assert {row["stack"] for row in read_index(out)} == {"time_limit=20,seed=0-1",
                                                         "time_limit=40,seed=0-1"}
    table = format_table(result)
    assert re.search(r"time_limit=20,seed=0-1\s+stack of 2 seeds \(0-1\): done in [\d,]+ s, "
                     r"[\d,]+ env steps/s", table), table


def test_each_seed_of_a_stack_learns_exactly_as_it_does_alone(local_sweep, ray_sweep,
                                                            batched_sweep):
    """The issue's promise: seed k of a stack is the ordinary run with seed k (here: the
    local sweep's runs of seed 0 at time limits 20 and 40, the Ray sweep's of seed 1 at 20,
    each trained alone in its own process)."""
    single, _ = local_sweep
    out, _ = batched_sweep
    pairs = [(out / "runs" / "time_limit=20,seed=0", single / "runs" /
              "formulation=min-time,time_limit=20"),
             (out / "runs" / "time_limit=40,seed=0", single / "runs" /
              "formulation=min-time,time_limit=40"),
             (out / "runs" / "time_limit=20,seed=1", ray_sweep[1] / "runs" / "seed=1")]
    clock = {"wall_time", "steps_per_second", "stack"}
    for stacked, ordinary in pairs:
        assert without_clock(read_rows(stacked / "episodes.csv")) == without_clock(
            read_rows(ordinary / "episodes.csv"))
        summaries = [{k: v for k, v in json.loads((d / "summary.json").read_text()).items()
                      if k not in clock} for d in (stacked, ordinary)]
        assert summaries[0] == summaries[1] and summaries[0]["updates"] > 0
        # ...and the policy it learnt: the newest snapshot's weights, tensor for tensor
        policies = [_tensors(torch.load(sorted((d / "snapshots").glob("step_*.pt"))[-1],
                                        map_location="cpu", weights_only=False)["policy"])
                    for d in (stacked, ordinary)]
        assert policies[0].keys() == policies[1].keys() and len(policies[0]) > 4
        for key, value in policies[0].items():
            other = policies[1][key]
            assert torch.equal(value, other) if torch.is_tensor(value) else value == other, key
    assert any(read_rows(stacked / "episodes.csv") for stacked, _ in pairs)


def _tensors(tree, path=""):
    """A nested state dict as {path: leaf}, the config left out (its device differs)."""
    if isinstance(tree, dict):
        return {k: v for key, sub in tree.items() if key != "config"
                for k, v in _tensors(sub, f"{path}/{key}").items()}
    return {path: tree}


def test_rerun_of_a_batched_sweep_skips_every_run(batched_sweep, capsys):
    out, _ = batched_sweep
    before = tree_digest(out / "runs")
    spec = write_spec(out.parent / "again.yaml", BATCHED)
    assert sweep(str(spec), "--out", str(out), "--batched", "--device", "cpu", "--quiet") == 0
    assert "4 runs: 4 skipped" in capsys.readouterr().out
    assert tree_digest(out / "runs") == before
    # the device is part of each run's config: another --device is another sweep
    assert sweep(str(spec), "--out", str(out), "--batched", "--quiet") == 2
    assert "differs in device only: rerun with --device cpu" in one_line_error(capsys)
