"""Behaviour of the flat replay buffer (src/mintime/replay/flat.py)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch

from mintime.errors import UserError
from mintime.replay import Batch, Replay, ReplayBuffer


def fill(buf: ReplayBuffer, start: int, stop: int) -> None:
    """Transition i: obs all i, next_obs all i + 0.5, action i/100, reward -i, terminated i%3==0."""
    for i in range(start, stop):
        buf.add(
            np.full(buf.obs_shape, i, dtype=np.float64),
            np.full(buf.act_dim, i / 100.0),
            -float(i),
            np.full(buf.obs_shape, i + 0.5),
            i % 3 == 0,
        )


def ids(batch: Batch) -> np.ndarray:
    return batch.obs[:, 0].numpy().astype(int)


def test_sample_shapes_and_dtypes() -> None:
    buf = ReplayBuffer((6,), 2, capacity=100)
    fill(buf, 0, 10)
    b = buf.sample(256)
    assert isinstance(b, Batch)
    assert b.obs.shape == b.next_obs.shape == (256, 6)
    assert b.action.shape == (256, 2)
    assert b.reward.shape == b.terminated.shape == (256,)
    assert all(t.dtype == torch.float32 and t.device.type == "cpu" for t in b)


def test_transitions_stay_paired_and_terminated_is_stored_as_given() -> None:
    buf = ReplayBuffer((3,), 2, capacity=50)
    fill(buf, 0, 30)
    b = buf.sample(500)
    i = ids(b)
    np.testing.assert_array_equal(b.next_obs[:, 0].numpy(), i + 0.5)
    np.testing.assert_allclose(b.action[:, 1].numpy(), i / 100.0, rtol=1e-6)
    np.testing.assert_array_equal(b.reward.numpy(), -i)
    np.testing.assert_array_equal(b.terminated.numpy(), (i % 3 == 0).astype(np.float32))
    assert set(np.unique(b.terminated.numpy())) == {0.0, 1.0}


def test_ring_wraps_around_keeping_the_newest_capacity_transitions() -> None:
    buf = ReplayBuffer((2,), 1, capacity=5)
    fill(buf, 0, 3)
    assert len(buf) == 3
    assert set(ids(buf.sample(300))) == {0, 1, 2}  # never the zero-filled empty slots
    fill(buf, 3, 12)
    assert len(buf) == 5
    seen = ids(buf.sample(1000))
    assert set(seen) == {7, 8, 9, 10, 11}
    b = buf.sample(1000)
    np.testing.assert_array_equal(b.reward.numpy(), -ids(b))  # rows overwritten whole


def test_sampling_is_uniform_with_replacement() -> None:
    buf = ReplayBuffer((1,), 1, capacity=10, seed=3)
    fill(buf, 0, 10)
    counts = np.bincount(np.concatenate([ids(buf.sample(250)) for _ in range(80)]), minlength=10)
    assert counts.sum() == 20_000
    assert np.all(np.abs(counts - 2000) < 250)  # ~6 standard deviations
    assert buf.sample(40).obs.shape[0] == 40  # with replacement: more than stored is fine


def test_sampling_is_seeded_by_the_buffer() -> None:
    a, b, c = (ReplayBuffer((2,), 1, 100, seed=s) for s in (1, 1, 2))
    for buf in (a, b, c):
        fill(buf, 0, 100)
    np.random.seed(0)
    sa = ids(a.sample(64))
    np.random.seed(1)  # the global NumPy RNG plays no part
    np.testing.assert_array_equal(sa, ids(b.sample(64)))
    assert not np.array_equal(sa, ids(c.sample(64)))


def test_state_dict_round_trip_reproduces_future_samples() -> None:
    src = ReplayBuffer((4,), 2, capacity=20, seed=5)
    fill(src, 0, 27)  # wrapped: pos != 0
    src.sample(32)  # advance the RNG
    blob = io.BytesIO()
    torch.save(src.state_dict(), blob)
    blob.seek(0)
    state = torch.load(blob)  # default weights_only=True load works

    dst = ReplayBuffer((4,), 2, capacity=20, seed=999)
    dst.load_state_dict(state)
    assert len(dst) == len(src) == 20
    for _ in range(3):
        x, y = src.sample(64), dst.sample(64)
        assert all(torch.equal(p, q) for p, q in zip(x, y, strict=True))
    # The write position came back too: new adds overwrite the same slots.
    fill(src, 100, 105)
    fill(dst, 100, 105)
    x, y = src.sample(200), dst.sample(200)
    assert all(torch.equal(p, q) for p, q in zip(x, y, strict=True))
    assert set(ids(x)) >= {100, 104} and 7 not in set(ids(x))


def test_state_dict_of_a_partly_filled_buffer() -> None:
    src = ReplayBuffer((2,), 1, capacity=100)
    fill(src, 0, 7)
    state = src.state_dict()
    assert state["obs"].shape == (7, 2) and state["size"] == 7 and state["pos"] == 7
    fill(src, 7, 9)
    assert state["obs"].shape == (7, 2)  # a copy: later adds do not change it
    dst = ReplayBuffer((2,), 1, capacity=100)
    fill(dst, 50, 100)  # stale contents must not survive the load
    dst.load_state_dict(state)
    assert len(dst) == 7 and set(ids(dst.sample(200))) == set(range(7))


def test_state_dict_keeps_the_checkpoint_layout() -> None:
    """Checkpoints written before the replay package load unchanged: the same keys."""
    buf = ReplayBuffer((2,), 1, capacity=10)
    assert isinstance(buf, Replay)
    fill(buf, 0, 3)
    state = buf.state_dict()
    assert set(state) == {"obs", "action", "reward", "next_obs", "terminated", "pos", "size",
                          "capacity", "obs_shape", "act_dim", "obs_dtype", "rng_state"}
    assert state["obs_dtype"] == "<f4"
    dst = ReplayBuffer((2,), 1, capacity=10, seed=4)
    dst.load_state_dict({k: v.numpy() if isinstance(v, torch.Tensor) else v
                         for k, v in state.items()})  # NumPy arrays are accepted too
    assert torch.equal(dst.sample(20).obs, buf.sample(20).obs)


def test_load_rejects_a_mismatched_buffer() -> None:
    state = ReplayBuffer((2,), 1, capacity=10).state_dict()
    with pytest.raises(UserError, match="does not match"):
        ReplayBuffer((2,), 1, capacity=11).load_state_dict(state)
    with pytest.raises(UserError, match="does not match"):
        ReplayBuffer((3,), 1, capacity=10).load_state_dict(state)
    with pytest.raises(UserError, match="does not match"):  # a buffer that stored uint8
        ReplayBuffer((2,), 1, capacity=10).load_state_dict({**state, "obs_dtype": "|u1"})
    with pytest.raises(UserError, match="corrupt"):
        ReplayBuffer((2,), 1, capacity=10).load_state_dict({**state, "size": 11})


def test_errors() -> None:
    buf = ReplayBuffer((2,), 1, capacity=4)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    with pytest.raises(ValueError):
        buf.add(np.zeros(3), np.zeros(1), 0.0, np.zeros(2), False)  # wrong obs shape
    with pytest.raises(UserError, match="capacity"):  # the user's buffer_size
        ReplayBuffer((2,), 1, capacity=0)
