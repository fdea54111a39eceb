"""bench/stacked.py's arithmetic (no timings): the FLOP floor counts the products the update
does, and the aggregate rate is read from the updating phase of each run's metrics.csv."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mintime.agents.sac import SAC, SACConfig
from mintime.files import write_csv
from mintime.replay import ReplayBuffer

BENCH = Path(__file__).resolve().parents[1] / "bench"


@pytest.fixture
def stacked(monkeypatch):
    """bench/stacked.py as a module (it imports its neighbour bench/sac_updates.py)."""
    monkeypatch.syspath_prepend(str(BENCH))
    spec = importlib.util.spec_from_file_location("bench_stacked", BENCH / "stacked.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("n", [1, 3])
def test_floor_counts_the_updates_products(stacked, monkeypatch, n):
    """update_flops (the floor's numerator) equals the FLOPs of the batched matrix products one
    SAC.update calls (counted at the torch.bmm / torch.baddbmm calls), at a small size; a wrong
    count would put the floor in the wrong place. (torch's FlopCounterMode would agree, but
    its first use imports torch._dynamo: seconds.)"""
    obs_dim, act_dim, hidden, batch = 6, 2, (32, 32), 16
    seed = 0 if n == 1 else list(range(n))  # a single agent, or a stack of n seeds
    lead = () if n == 1 else (n,)
    agent = SAC(obs_dim, act_dim, SACConfig(hidden=hidden), seed=seed)
    buffer = ReplayBuffer((obs_dim,), act_dim, 100, seed=seed)
    rng = np.random.default_rng(0)
    for _ in range(32):
        buffer.add(rng.standard_normal((*lead, obs_dim)).astype(np.float32),
                   rng.uniform(-1, 1, (*lead, act_dim)).astype(np.float32),
                   np.full(lead, -1.0), rng.standard_normal((*lead, obs_dim)).astype(np.float32),
                   np.zeros(lead, bool))
    sample = buffer.sample(batch)
    agent.update(sample)  # the workspace is allocated here, outside the count
    flops = []

    def counting(product, first):
        def counted(*args, **kwargs):
            x, w = args[first], args[first + 1]
            flops.append(2 * x.shape[0] * x.shape[1] * x.shape[2] * w.shape[2])
            return product(*args, **kwargs)
        return counted

    monkeypatch.setattr(torch, "bmm", counting(torch.bmm, 0))
    monkeypatch.setattr(torch, "baddbmm", counting(torch.baddbmm, 1))
    agent.update(sample)
    expected = stacked.update_flops(obs=obs_dim, act=act_dim, hidden=hidden, batch=batch)
    assert sum(flops) == n * expected["total"]


def _run_dir(path: Path, rows: list[tuple[int, int, float]], env_steps: int) -> Path:
    path.mkdir(parents=True)
    write_csv(path / "metrics.csv", ["step", "env_steps", "updates", "wall_time"],
              [{"step": s, "env_steps": s, "updates": u, "wall_time": w} for s, u, w in rows])
    (path / "summary.json").write_text(json.dumps({"env_steps": env_steps, "wall_time": 9.0}))
    return path


def test_aggregate_is_the_updating_phase_times_concurrency(stacked, tmp_path):
    """Rows before the first update (the warm-up) are left out; the rate is concurrency x
    total env steps over total seconds of the updating phase."""
    a = _run_dir(tmp_path / "a", [(50, 0, 0.1), (100, 1, 0.5), (150, 26, 2.5), (200, 51, 4.5)],
                 200)
    b = _run_dir(tmp_path / "b", [(50, 0, 0.1), (100, 1, 1.0), (200, 51, 7.0)], 200)
    assert stacked.updating_phase(a) == (100, 4.0, 200, 9.0)
    assert stacked.aggregate([a, b], concurrency=2) == pytest.approx(2 * 200 / 10.0)
    lone = _run_dir(tmp_path / "c", [(50, 0, 0.1), (100, 1, 0.5)], 100)
    with pytest.raises(SystemExit, match="fewer than two metrics rows"):
        stacked.updating_phase(lone)
