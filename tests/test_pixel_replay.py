"""Behaviour of the frame-deduplicating pixel replay buffer (src/mintime/replay/pixels.py)."""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from gymnasium import spaces

from mintime.errors import UserError
from mintime.replay import Batch, PixelReplayBuffer, Replay, ReplayBuffer

H, W, K = 6, 5, 3  # tiny frames, stacks of 3 RGB frames


def obs_space(h: int = H, w: int = W, proprio: int = 2) -> spaces.Dict:
    return spaces.Dict(
        {
            "pixels": spaces.Box(0, 255, (3 * K, h, w), np.uint8),
            "proprio": spaces.Box(-np.inf, np.inf, (proprio,), np.float32),
        }
    )


ACT_SPACE = spaces.Box(-1.0, 1.0, (2,), np.float32)


class StackingEnv:
    """Frame stacking as the visual envs do it: after a reset the first frame three times.

    Every rendered frame is unique (random content from its own number), so a reconstruction
    that picks a wrong frame cannot pass. ``episode`` steps per episode (the loop resets after a
    termination or a minimum-time timeout alike).
    """

    def __init__(self, episode: int, still_every: int = 0) -> None:
        self.episode, self.still_every = episode, still_every
        self.frame_id, self.t = 0, 0
        self.stack: list[np.ndarray] = []

    def render(self) -> np.ndarray:
        self.frame_id += 1
        # A still scene now and then: the same image twice in a row.
        if self.still_every and self.frame_id % self.still_every == 0 and self.stack:
            return self.stack[-1].copy()
        rng = np.random.default_rng(self.frame_id)
        return rng.integers(0, 256, (3, H, W), dtype=np.uint8)

    def obs(self) -> dict[str, np.ndarray]:
        return {
            "pixels": np.concatenate(self.stack, axis=0),
            "proprio": np.array([self.frame_id, self.t], dtype=np.float32),
        }

    def reset(self) -> dict[str, np.ndarray]:
        self.t = 0
        frame = self.render()
        self.stack = [frame, frame, frame]
        return self.obs()

    def step(self) -> tuple[dict[str, np.ndarray], bool]:
        self.t += 1
        self.stack = [*self.stack[1:], self.render()]
        return self.obs(), self.t >= self.episode


def run(buf: PixelReplayBuffer, env: StackingEnv, steps: int, start: int = 0, obs=None):
    """The training loop's calls; transition i has reward i. Returns the inserted transitions
    (by id) and the obs to continue from."""
    inserted = {}
    obs = env.reset() if obs is None else obs
    for i in range(start, start + steps):
        next_obs, done = env.step()
        action = np.array([i / 1000.0, -i / 1000.0])
        terminated = done and i % 2 == 0  # even ids: goal reached; odd: a timeout (bootstraps)
        buf.add(obs, action, float(i), next_obs, terminated)
        inserted[i] = (obs, action, next_obs, terminated)
        obs = env.reset() if done else next_obs
    return inserted, obs


def check_batch(batch: Batch, inserted: dict) -> np.ndarray:
    """Every sampled transition equals what was inserted under its id; returns the ids."""
    ids = batch.reward.numpy().astype(int)
    for row, i in enumerate(ids):
        obs, action, next_obs, terminated = inserted[i]
        np.testing.assert_array_equal(batch.obs["pixels"][row].numpy(), obs["pixels"])
        np.testing.assert_array_equal(batch.next_obs["pixels"][row].numpy(), next_obs["pixels"])
        np.testing.assert_array_equal(batch.obs["proprio"][row].numpy(), obs["proprio"])
        np.testing.assert_array_equal(batch.next_obs["proprio"][row].numpy(), next_obs["proprio"])
        np.testing.assert_array_equal(batch.action[row].numpy(), action.astype(np.float32))
        assert batch.terminated[row].item() == float(terminated)
    return ids


# ------------------------------------------------------------------------------ format
def test_sample_shapes_and_dtypes() -> None:
    buf = PixelReplayBuffer(50, obs_space(), ACT_SPACE)
    run(buf, StackingEnv(episode=7), 20)
    b = buf.sample(16)
    assert isinstance(b, Batch) and isinstance(buf, Replay)
    obs, action, reward, next_obs, terminated = b  # unpacks like the flat buffer's Batch
    for o in (obs, next_obs):
        assert set(o) == {"pixels", "proprio"}
        assert o["pixels"].shape == (16, 3 * K, H, W) and o["pixels"].dtype == torch.uint8
        assert o["pixels"].is_contiguous()
        assert o["proprio"].shape == (16, 2) and o["proprio"].dtype == torch.float32
    assert action.shape == (16, 2) and action.dtype == torch.float32
    assert reward.shape == terminated.shape == (16,)
    assert reward.dtype == terminated.dtype == torch.float32
    assert len(buf) == 20


def test_empty_buffer_and_bad_input_raise() -> None:
    buf = PixelReplayBuffer(10, obs_space(), ACT_SPACE)
    with pytest.raises(ValueError, match="empty"):
        buf.sample(1)
    good = StackingEnv(episode=5).reset()
    bad = {**good, "pixels": good["pixels"].astype(np.float32)}
    with pytest.raises(ValueError, match="uint8"):
        buf.add(bad, np.zeros(2), 0.0, good, False)
    with pytest.raises(ValueError, match="uint8"):
        buf.add(good, np.zeros(2), 0.0, {**good, "pixels": good["pixels"][:, :-1]}, False)
    with pytest.raises(ValueError, match="k \\* 3"):
        PixelReplayBuffer(10, spaces.Dict({"pixels": spaces.Box(0, 255, (4, 5, 5), np.uint8)}), 2)


# ------------------------------------------------------------------------------ reconstruction
@pytest.mark.parametrize("episode", [1, 2, 5, 40])
def test_reconstruction_equals_inserted_across_episodes_and_timeouts(episode) -> None:
    buf = PixelReplayBuffer(500, obs_space(), ACT_SPACE, seed=1)
    inserted, _ = run(buf, StackingEnv(episode=episode), 120)
    ids = check_batch(buf.sample(600), inserted)
    assert set(ids) == set(range(120))  # nothing lost before the ring is full
    # One frame per step plus one per reset (the reset stack stores its frame once).
    resets = -(-120 // episode)
    assert buf._frames_written == 120 + resets


def test_frames_are_stored_once() -> None:
    """Within an episode each step writes exactly one frame; a still scene writes none."""
    buf = PixelReplayBuffer(100, obs_space(), ACT_SPACE)
    inserted, _ = run(buf, StackingEnv(episode=1000, still_every=4), 40)
    # 1 reset frame + 40 new frames, minus the repeated ones (every 4th rendered frame).
    rendered = 41
    assert buf._frames_written == rendered - rendered // 4
    check_batch(buf.sample(300), inserted)


def test_ring_wraparound_never_samples_overwritten_frames() -> None:
    """Small rings (transitions and frames) over many laps, episodes of several lengths."""
    for episode, frame_capacity in [(3, 12), (1, 16), (7, 20), (50, 12)]:
        buf = PixelReplayBuffer(10, obs_space(), ACT_SPACE, seed=2, frame_capacity=frame_capacity)
        env, obs, inserted = StackingEnv(episode=episode), None, {}
        for lap in range(12):
            new, obs = run(buf, env, 9, start=9 * lap, obs=obs)
            inserted.update(new)
            newest = 9 * lap + 8
            ids = check_batch(buf.sample(200), inserted)
            # The valid transitions are the newest len(buf), and all of them get sampled.
            assert 1 <= len(buf) <= 10
            assert set(ids) == set(range(newest - len(buf) + 1, newest + 1))
            # Every frame referenced by a valid transition is among the last frame_capacity.
            tail = np.arange(buf._tail, buf._tail + len(buf)) % buf.capacity
            assert buf._oldest[tail].min() > buf._frames_written - 1 - frame_capacity


@pytest.mark.parametrize("seed", range(6))
def test_random_episode_structure_and_ring_sizes(seed) -> None:
    """Random episode lengths, still frames and ring sizes: every valid transition is intact,
    the valid ones are the newest, and the frame ring holds all of their frames."""
    rng = np.random.default_rng(seed)
    capacity, frame_capacity = int(rng.integers(3, 16)), int(rng.integers(12, 40))
    buf = PixelReplayBuffer(capacity, obs_space(), ACT_SPACE, seed=seed,
                            frame_capacity=frame_capacity)
    env = StackingEnv(episode=1, still_every=int(rng.integers(0, 4)))
    obs, inserted, start = None, {}, 0
    while start < 300:
        env.episode = int(rng.integers(1, 8))  # the current episode's length changes at random
        steps = int(rng.integers(1, 12))
        new, obs = run(buf, env, steps, start=start, obs=obs)
        inserted.update(new)
        start += steps
        ids = check_batch(buf.sample(4 * capacity + 20), inserted)
        assert ids.max() == start - 1 and ids.min() >= start - len(buf)
        assert 1 <= len(buf) <= capacity
        tail = np.arange(buf._tail, buf._tail + len(buf)) % buf.capacity
        assert buf._oldest[tail].min() >= buf._frames_written - frame_capacity


def test_frames_limit_the_size_when_episodes_are_short() -> None:
    # Episodes of 1 step take 2 frames per transition: 16 frames hold 8 transitions.
    buf = PixelReplayBuffer(10, obs_space(), ACT_SPACE, frame_capacity=16)
    run(buf, StackingEnv(episode=1), 50)
    assert len(buf) == 8
    # The default frame ring: episodes of 20 steps fill the capacity, 1-step ones about half.
    for episode, expected in [(20, 200), (1, (200 + 10 + 24) // 2)]:
        buf = PixelReplayBuffer(200, obs_space(), ACT_SPACE)
        assert buf.frame_capacity == 200 + 200 // 20 + 8 * K
        run(buf, StackingEnv(episode=episode), 1000)
        assert len(buf) == expected


def test_non_stacking_observations_are_stored_fresh() -> None:
    """An env whose next_obs shares no frames with obs (or obs != previous next_obs): six new
    frames per transition, so 120 frames for 20 transitions."""
    buf = PixelReplayBuffer(20, obs_space(), ACT_SPACE, frame_capacity=120)
    rng = np.random.default_rng(0)
    inserted = {}

    def random_obs():
        return {"pixels": rng.integers(0, 256, (3 * K, H, W), dtype=np.uint8),
                "proprio": rng.normal(size=2).astype(np.float32)}

    for i in range(30):
        obs, next_obs, action = random_obs(), random_obs(), np.zeros(2)
        buf.add(obs, action, float(i), next_obs, False)
        inserted[i] = (obs, action, next_obs, False)
    ids = check_batch(buf.sample(200), inserted)
    assert set(ids) == set(range(10, 30))


def test_new_episode_flag() -> None:
    env = StackingEnv(episode=100)
    obs = env.reset()
    buf = PixelReplayBuffer(20, obs_space(), ACT_SPACE)
    next_obs, _ = env.step()
    buf.add(obs, np.zeros(2), 0.0, next_obs, False)
    written = buf._frames_written
    later, _ = env.step()
    buf.add(next_obs, np.zeros(2), 1.0, later, False, new_episode=False)  # shares: +1 frame
    assert buf._frames_written == written + 1
    buf.add(later, np.zeros(2), 2.0, env.step()[0], False, new_episode=True)  # stores afresh
    assert buf._frames_written == written + 1 + 3 + 1
    with pytest.raises(ValueError, match="previous next_obs"):
        buf.add(obs, np.zeros(2), 3.0, next_obs, False, new_episode=False)


# ------------------------------------------------------------------------------ memory
def test_memory_for_100k_transitions_is_within_1_1_copies_of_the_frames() -> None:
    space = obs_space(100, 100, proprio=4)
    buf = PixelReplayBuffer(100_000, space, ACT_SPACE)  # NumPy zeros: pages mapped lazily
    one_copy = 100_000 * 3 * 100 * 100
    assert buf.frame_copy_nbytes == one_copy
    assert buf.nbytes <= 1.1 * one_copy
    assert buf.nbytes >= buf._frames.nbytes >= one_copy
    # Storing both stacks of every transition would take six copies of the frames.
    naive = 2 * 100_000 * 9 * 100 * 100
    assert naive / buf.nbytes > 5.5


# ------------------------------------------------------------------------------ seeding, resume
def test_seeded_sampling_is_reproducible_and_matches_replay_buffer_draws() -> None:
    a = PixelReplayBuffer(64, obs_space(), ACT_SPACE, seed=7)
    b = PixelReplayBuffer(64, obs_space(), ACT_SPACE, seed=7)
    c = PixelReplayBuffer(64, obs_space(), ACT_SPACE, seed=8)
    for buf in (a, b, c):
        run(buf, StackingEnv(episode=6), 40)
    for _ in range(3):
        ba, bb, bc = a.sample(32), b.sample(32), c.sample(32)
        assert torch.equal(ba.reward, bb.reward)
        assert torch.equal(ba.obs["pixels"], bb.obs["pixels"])
        assert not torch.equal(ba.reward, bc.reward)
    # The same index stream as ReplayBuffer with the same seed (before the ring wraps).
    plain = ReplayBuffer((1,), 2, capacity=64, seed=3)
    pixel = PixelReplayBuffer(64, obs_space(), ACT_SPACE, seed=3)
    run(pixel, StackingEnv(episode=6), 40)
    for i in range(40):
        plain.add(np.zeros(1), np.zeros(2), float(i), np.zeros(1), False)
    assert torch.equal(plain.sample(50).reward, pixel.sample(50).reward)


def test_state_dict_round_trip_resumes_exactly() -> None:
    env = StackingEnv(episode=4)
    straight = PixelReplayBuffer(12, obs_space(), ACT_SPACE, seed=5, frame_capacity=16)
    inserted, obs = run(straight, env, 25)
    straight.sample(8)
    blob = io.BytesIO()
    torch.save(straight.state_dict(copy=False), blob)
    env_state = (env.frame_id, env.t, [f.copy() for f in env.stack])

    def continue_run(buf: PixelReplayBuffer, obs) -> list[Batch]:
        env.frame_id, env.t, env.stack = env_state[0], env_state[1], list(env_state[2])
        out = []
        for lap in range(4):  # through several wrap-arounds
            new, obs = run(buf, env, 7, start=25 + 7 * lap, obs=obs)
            inserted.update(new)
            out.append(buf.sample(20))
        return out

    obs_copy = {k: v.copy() for k, v in obs.items()}
    expected = continue_run(straight, obs)
    blob.seek(0)
    resumed = PixelReplayBuffer(12, obs_space(), ACT_SPACE, seed=99, frame_capacity=16)
    resumed.load_state_dict(torch.load(blob))
    got = continue_run(resumed, obs_copy)
    for e, g in zip(expected, got, strict=True):
        for key in ("pixels", "proprio"):
            assert torch.equal(e.obs[key], g.obs[key])
            assert torch.equal(e.next_obs[key], g.next_obs[key])
        assert torch.equal(e.reward, g.reward) and torch.equal(e.action, g.action)
        assert torch.equal(e.terminated, g.terminated)
        check_batch(g, inserted)
    assert resumed._frames_written == straight._frames_written


def test_load_state_dict_rejects_another_layout() -> None:
    buf = PixelReplayBuffer(12, obs_space(), ACT_SPACE)
    run(buf, StackingEnv(episode=4), 5)
    state = buf.state_dict()
    assert set(state) == {  # the layout of existing checkpoints, unchanged
        "capacity", "frame_capacity", "pixel_shape", "frame_channels", "vector_shapes", "act_dim",
        "frames", "obs_frames", "next_frames", "oldest", "vectors", "next_vectors", "action",
        "reward", "terminated", "head", "size", "rows", "frames_written", "last_next",
        "rng_state"}
    with pytest.raises(UserError, match="layout"):
        PixelReplayBuffer(13, obs_space(), ACT_SPACE).load_state_dict(state)
    with pytest.raises(UserError, match="layout"):
        PixelReplayBuffer(12, obs_space(proprio=3), ACT_SPACE).load_state_dict(state)
    with pytest.raises(UserError, match="corrupt"):
        PixelReplayBuffer(12, obs_space(), ACT_SPACE).load_state_dict(
            {**state, "frames": state["frames"][:-1]})
