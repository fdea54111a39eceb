"""The real-time clock (real time, real sleeps) and `mintime train --realtime`'s timing.csv."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from mintime.cli import main
from mintime.realtime import TIMING_COLUMNS, Rate, TimingStats
from tests.helpers import FAST, one_line_error, read_rows


def assert_on_the_grid(scheduled, actual, dt: float, tol: float = 1e-9) -> None:
    """The clock's rule, which holds at any machine speed: no cycle starts early, and each is
    scheduled one period after the previous one's schedule, or, when a whole period was
    missed, one period after the previous one's actual start (re-anchored: no catch-up
    burst). How late cycles start on a busy machine is a benchmark figure (bench/realtime.py),
    not a test's."""
    scheduled, actual = np.asarray(scheduled), np.asarray(actual)
    assert np.all(actual >= scheduled - tol)
    kept = actual[:-1] < scheduled[:-1] + dt
    expected = np.where(kept, scheduled[:-1] + dt, actual[:-1] + dt)
    np.testing.assert_allclose(scheduled[1:], expected, rtol=0, atol=tol)


def test_rate_holds_a_10ms_period():
    rate, stats = Rate(0.01), TimingStats(0.01)
    ticks = [rate.wait_next() for _ in range(200)]
    for tick in ticks:
        stats.add(tick, 0.0)
    summary = stats.summary()
    assert summary["cycles"] == 200 and [t.index for t in ticks] == list(range(200))
    # The grid: every cycle is scheduled dt after the previous one (re-anchored after a
    # missed period), never started early; the over-runs are the cycles > tolerance late.
    assert_on_the_grid([t.scheduled for t in ticks], stats.actual, 0.01)
    assert rate.overruns == summary["overruns"] == sum(t.lateness > 0.001 for t in ticks)
    # 199 periods at least (a late cycle only delays the ones after it). How late cycles
    # start (the median, the p99 tail) depends on the machine: bench/realtime.py measures it.
    total = stats.actual[-1] - stats.actual[0]
    assert total >= 199 * 0.01 - 1e-9


def test_an_injected_sleep_is_an_overrun_and_the_grid_reanchors():
    rate, stats = Rate(0.01), TimingStats(0.01)
    ticks = []
    for i in range(30):
        tick = rate.wait_next()
        ticks.append(tick)
        stats.add(tick, 0.0)
        if i in (10, 20):
            time.sleep(0.035)  # misses three and a half periods
    assert rate.overruns >= 2
    late = np.asarray(stats.lateness)
    assert late[11] > 0.02 and late[21] > 0.02
    # No catch-up burst: the cycle after a late one is scheduled a full period after it
    # started (the grid re-anchors there), not on the old grid.
    for k in (11, 21):
        assert ticks[k + 1].scheduled == pytest.approx(ticks[k].actual + 0.01, abs=1e-9)
    assert_on_the_grid([t.scheduled for t in ticks], stats.actual, 0.01)
    assert stats.summary()["overruns"] == rate.overruns


def test_rate_rejects_a_non_positive_period():
    with pytest.raises(ValueError, match="dt"):
        Rate(0.0)


def test_realtime_training_writes_timing_csv_and_summary(tmp_path, capsys):
    run = tmp_path / "rt"
    assert main(["train", *FAST, "--steps", "300", "--realtime", "--dt", "0.01",
                 "--run-dir", str(run)]) == 0
    out = capsys.readouterr().out
    assert "cycle time (ms)" in out and "over-runs" in out
    rows = read_rows(run / "timing.csv")
    assert tuple(rows[0]) == TIMING_COLUMNS
    summary = json.loads((run / "summary.json").read_text())
    assert len(rows) == summary["env_steps"] == summary["timing"]["cycles"]
    scheduled = np.array([float(r["scheduled"]) for r in rows])
    actual = np.array([float(r["actual"]) for r in rows])
    latency = np.array([float(r["latency"]) for r in rows])
    assert np.all(actual >= scheduled - 1e-6) and np.all(latency > 0)
    assert_on_the_grid(scheduled, actual, 0.01, tol=2e-6)  # (CSV rounds to 1 us)
    overruns = int((actual - scheduled > 0.001 + 1e-6).sum())
    assert abs(summary["timing"]["overruns"] - overruns) <= 1  # (CSV rounds to 1 us)
    assert summary["timing"]["dt"] == 0.01 and summary["updates"] > 0


def test_realtime_sync_training_makes_the_same_episodes_as_plain_sync(tmp_path):
    """The real-time loop changes when cycles start, not what is computed."""
    args = [*FAST, "--steps", "400"]
    assert main(["train", *args, "--run-dir", str(tmp_path / "plain")]) == 0
    assert main(["train", *args, "--realtime", "--dt", "0.002",
                 "--run-dir", str(tmp_path / "rt")]) == 0

    def episodes(name):
        return [{k: v for k, v in r.items() if k != "wall_time"}
                for r in read_rows(tmp_path / name / "episodes.csv")]

    assert episodes("plain") == episodes("rt") and len(episodes("plain")) > 3


def test_action_repeat_steps_the_env_k_times_per_cycle(tmp_path):
    run = tmp_path / "repeat"
    assert main(["train", *FAST, "--steps", "300", "--action-repeat", "3",
                 "--run-dir", str(run)]) == 0
    rows = read_rows(run / "timing.csv")
    summary = json.loads((run / "summary.json").read_text())
    # Three env steps per cycle, fewer when an episode (or sub-episode) ends first.
    assert summary["env_steps"] / 3 <= len(rows) < summary["env_steps"]
    assert summary["timing"]["dt"] is None and summary["timing"]["overruns"] == 0


@pytest.mark.parametrize(("args", "message"), [
    (["--dt", "0"], "dt must be positive"),
    (["--dt", "-0.04", "--realtime"], "dt must be positive"),
    (["--action-repeat", "0"], "action_repeat"),
])
def test_bad_timing_input_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    run = tmp_path / "r"
    assert main(["train", *FAST, *args, "--run-dir", str(run)]) == 2
    assert message in one_line_error(capsys)
    assert not run.exists()


def test_realtime_priority_is_asked_for_reported_and_given_back(tmp_path):
    import os

    run = tmp_path / "prio"
    assert main(["train", "--env", "dot-reacher-easy", "--time-limit", "20", "--hidden", "16,16",
                 "--warmup", "100", "--batch-size", "32", "--steps", "60", "--threads", "1",
                 "--quiet", "--realtime", "--dt", "0.002", "--run-dir", str(run)]) == 0
    scheduler = json.loads((run / "summary.json").read_text())["timing"]["scheduler"]
    assert scheduler == "fifo" or scheduler.startswith("normal (")
    assert os.sched_getscheduler(0) == os.SCHED_OTHER  # this (test) thread got it back
    assert main(["train", "--env", "dot-reacher-easy", "--time-limit", "20", "--hidden", "16,16",
                 "--warmup", "100", "--batch-size", "32", "--steps", "60", "--threads", "1",
                 "--quiet", "--realtime", "--dt", "0.002", "--no-realtime-priority",
                 "--run-dir", str(tmp_path / "n")]) == 0
    summary = json.loads((tmp_path / "n" / "summary.json").read_text())
    assert summary["timing"]["scheduler"] == "normal"
