"""The frame replay buffer for pixel observations: every frame stored once, frame stacks
rebuilt by index.

A pixel observation is a stack of the last ``k`` frames (``pixels``: uint8 ``(k * 3, H, W)``,
oldest first) plus small vectors (``proprio``, ...). Consecutive observations share ``k - 1``
frames, and a transition's ``next_obs`` is the next transition's ``obs``, so storing both stacks
per transition (as the flat :class:`mintime.replay.ReplayBuffer` would) keeps every frame ``2k``
times.
:class:`PixelReplayBuffer` keeps each frame once, in a ring of single frames, and each
transition keeps ``2k`` frame numbers; :meth:`PixelReplayBuffer.sample` gathers the stacks.

Sharing is decided by content, so it is correct whatever the episode structure: ``obs`` reuses
the previous ``next_obs``'s frames only if it equals that stack (it does not after a reset, a
new episode or a minimum-time timeout, whose ``next_obs`` was the observation *before* the
reset); ``next_obs`` reuses ``obs``'s frames ``1..k-1`` only if they are its frames
``0..k-2``; a frame equal to the one before it in its stack (the repeated first frame after a
reset, a still scene) reuses that frame's slot. Anything else is written as new frames.

Ring wrap-around: frames carry absolute numbers (slot = number % frame_capacity). Writing frame
``n`` overwrites frame ``n - frame_capacity``, so before each frame write every transition that
references a frame that old is evicted. Transitions reference non-decreasing frame numbers in
insertion order, so evicting is dropping the oldest transitions: the valid transitions are
always a contiguous run of the transition ring, and a stack whose frames were overwritten can
never be sampled.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from mintime.errors import UserError
from mintime.replay.protocol import (
    Batch,
    check_capacity,
    check_layout,
    draw_offsets,
    restore_rows,
    saved_rows,
    to_device,
)

PIXELS_KEY = "pixels"


def _shape(space: Any) -> tuple[int, ...]:
    return tuple(int(d) for d in (space if isinstance(space, int | tuple) else space.shape))


class PixelReplayBuffer:
    """A preallocated uint8 ring buffer of frames plus a ring of transitions (see module doc).

    Args:
        capacity: number of transitions kept (Appendix A.1 of the paper: 100K).
        observation_space: a Gymnasium ``Dict`` with ``pixels`` (uint8 ``(k * C, H, W)``) and
            any vector entries (``proprio``, ``prev_action``, ...), stored as float32.
        action_space: a ``Box`` (or the action size as an int).
        seed: seed of the buffer's own sampling RNG.
        device: where :meth:`sample` puts the batch.
        frame_channels: channels of one frame (3: RGB).
        frame_capacity: single frames kept; default ``capacity + capacity // 20 + 8 k``. Each
            transition adds one frame, plus one at every reset (the reset stack's repeated
            frame): with this default, episodes (or minimum-time attempts) of 20 or more steps
            leave room for ``capacity`` transitions; shorter ones make frames, not
            ``capacity``, the limit (``len()`` stays below ``capacity``).

    ``nbytes`` is the memory of every preallocated array. For 100K transitions of
    ``(9, 100, 100)`` observations it is 1.05x one copy of the frames (100K frames), against 6x
    for storing both stacks of every transition. All storage is allocated up front (NumPy
    zeros: the OS maps pages as they are first written).
    """

    def __init__(
        self,
        capacity: int,
        observation_space: Any,
        action_space: Any,
        seed: int = 0,
        device: str | torch.device = "cpu",
        frame_channels: int = 3,
        frame_capacity: int | None = None,
    ) -> None:
        capacity = check_capacity(capacity)
        spaces = dict(observation_space.spaces)
        if PIXELS_KEY not in spaces:
            raise ValueError(f"observation_space has no {PIXELS_KEY!r} entry: {list(spaces)}")
        pixel_space = spaces.pop(PIXELS_KEY)
        pixel_shape = _shape(pixel_space)
        if np.dtype(getattr(pixel_space, "dtype", np.uint8)) != np.uint8:
            raise ValueError(f"pixels must be uint8, got {pixel_space.dtype}")
        if len(pixel_shape) != 3 or pixel_shape[0] % frame_channels or min(pixel_shape) <= 0:
            raise ValueError(
                f"pixels must be (k * {frame_channels}, H, W) for a stack of k frames, "
                f"got {pixel_shape}"
            )
        self.capacity = capacity
        self.pixel_shape = pixel_shape
        self.frame_channels = int(frame_channels)
        self.stack = pixel_shape[0] // frame_channels  # k: frames per observation
        self.frame_shape = (frame_channels, pixel_shape[1], pixel_shape[2])
        self.vector_shapes = {key: _shape(space) for key, space in sorted(spaces.items())}
        self.act_dim = int(np.prod(_shape(action_space)))
        k = self.stack
        if frame_capacity is None:
            frame_capacity = self.capacity + self.capacity // 20 + 8 * k
        # A transition holds at most 2k frames; the runtime check in _write_frame guards the rest.
        if frame_capacity < 4 * k:
            raise ValueError(f"frame_capacity must be >= {4 * k}, got {frame_capacity}")
        self.frame_capacity = int(frame_capacity)
        self.device = torch.device(device)

        self._frames = np.zeros((self.frame_capacity, *self.frame_shape), dtype=np.uint8)
        # Absolute frame numbers of each transition's obs and next_obs stacks, oldest first.
        self._obs_frames = np.zeros((self.capacity, k), dtype=np.int64)
        self._next_frames = np.zeros((self.capacity, k), dtype=np.int64)
        self._oldest = np.zeros(self.capacity, dtype=np.int64)  # min frame number referenced
        self._vectors = {
            key: np.zeros((self.capacity, int(np.prod(s))), dtype=np.float32)
            for key, s in self.vector_shapes.items()
        }
        self._next_vectors = {key: np.zeros_like(a) for key, a in self._vectors.items()}
        self._action = np.zeros((self.capacity, self.act_dim), dtype=np.float32)
        self._reward = np.zeros(self.capacity, dtype=np.float32)
        self._terminated = np.zeros(self.capacity, dtype=np.float32)
        self._frames_t = torch.from_numpy(self._frames)  # shares memory: for index_select

        self._head = 0  # transition slot the next add writes
        self._size = 0  # valid transitions: slots head - size .. head - 1 (mod capacity)
        self._rows = 0  # transition rows ever written (for state_dict)
        self._frames_written = 0  # absolute number of the next frame
        self._last_next: list[int] | None = None  # frame numbers of the last next_obs
        self._rng = np.random.default_rng(seed)

    # ----------------------------------------------------------------------------- sizes
    def __len__(self) -> int:
        return self._size

    @property
    def nbytes(self) -> int:
        """Bytes of all preallocated storage (frames, indices, vectors, actions, ...)."""
        arrays = [
            self._frames,
            self._obs_frames,
            self._next_frames,
            self._oldest,
            self._action,
            self._reward,
            self._terminated,
            *self._vectors.values(),
            *self._next_vectors.values(),
        ]
        return sum(a.nbytes for a in arrays)

    @property
    def frame_copy_nbytes(self) -> int:
        """Bytes of one copy of ``capacity`` frames: the reference for :attr:`nbytes`."""
        return self.capacity * int(np.prod(self.frame_shape))

    @property
    def _tail(self) -> int:
        return (self._head - self._size) % self.capacity

    # ----------------------------------------------------------------------------- adding
    def _write_frame(self, frame: np.ndarray, keep_from: int) -> int:
        """Store one frame, evicting what referenced the slot's old frame; its number.

        ``keep_from``: the oldest frame number the transition being assembled references
        (it must survive this write).
        """
        n = self._frames_written
        gone = n - self.frame_capacity  # the frame this write overwrites
        if keep_from <= gone:
            raise RuntimeError(
                f"frame_capacity={self.frame_capacity} is too small for one transition's frames"
            )
        while self._size and self._oldest[self._tail] <= gone:
            self._size -= 1
        self._frames[n % self.frame_capacity] = frame
        self._frames_written = n + 1
        return n

    def _stored_equals(self, number: int, frame: np.ndarray) -> bool:
        return np.array_equal(self._frames[number % self.frame_capacity], frame)

    def _write_stack(
        self, stack: np.ndarray, first: list[int] | None = None, keep: list[int] | None = None
    ) -> list[int]:
        """Frame numbers for ``stack`` (k frames), writing the frames not already stored.

        ``first``: numbers already known for its leading frames. Each further frame equal to the
        one before it reuses that number. ``keep``: other frames of the same transition.
        """
        numbers = list(first or [])
        for j in range(len(numbers), self.stack):
            if j and np.array_equal(stack[j], stack[j - 1]):
                numbers.append(numbers[-1])
            else:
                kept = numbers + (keep or [])
                oldest = min(kept) if kept else self._frames_written
                numbers.append(self._write_frame(stack[j], oldest))
        return numbers

    def add(
        self,
        obs: Mapping[str, Any],
        action: Any,
        reward: float,
        next_obs: Mapping[str, Any],
        terminated: bool,
        new_episode: bool | None = None,
    ) -> None:
        """Store one transition (the loop's call: ``add(obs, action, reward, next_obs,
        terminated)``).

        ``terminated`` is Gymnasium's (a timeout is not terminal); ``next_obs`` the observation
        the step returned (at a timeout: the one before the reset). ``new_episode``: None
        (default) decides by content whether ``obs`` is the previous ``next_obs``; True never
        shares ``obs``'s frames with it, False requires that it is (checked).
        """
        k = self.stack
        stack = self._as_stack(obs, "obs")
        next_stack = self._as_stack(next_obs, "next_obs")

        # obs: the previous next_obs again (within an episode), or new frames (after a reset).
        last = self._last_next
        continues = (
            last is not None
            and new_episode is not True
            and all(self._stored_equals(last[j], stack[j]) for j in range(k))
        )
        if new_episode is False and not continues:
            raise ValueError("add(new_episode=False): obs is not the previous next_obs")
        obs_ids = list(last) if continues else self._write_stack(stack)

        # next_obs: obs shifted by one frame plus a new one, or (any other env) new frames.
        shifted = all(np.array_equal(next_stack[j], stack[j + 1]) for j in range(k - 1))
        next_ids = self._write_stack(next_stack, obs_ids[1:] if shifted else None, obs_ids)

        # The transition itself; a full ring drops its oldest transition.
        if self._size == self.capacity:
            self._size -= 1
        i = self._head
        self._obs_frames[i] = obs_ids
        self._next_frames[i] = next_ids
        self._oldest[i] = min(*obs_ids, *next_ids)
        for key, store in self._vectors.items():
            store[i] = np.asarray(obs[key], dtype=np.float32).reshape(-1)
            self._next_vectors[key][i] = np.asarray(next_obs[key], dtype=np.float32).reshape(-1)
        self._action[i] = np.asarray(action, dtype=np.float32).reshape(-1)
        self._reward[i] = reward
        self._terminated[i] = bool(terminated)
        self._head = (i + 1) % self.capacity
        self._size += 1
        self._rows = max(self._rows, i + 1)
        self._last_next = next_ids

    def _as_stack(self, obs: Mapping[str, Any], name: str) -> np.ndarray:
        pixels = np.asarray(obs[PIXELS_KEY])
        if pixels.shape != self.pixel_shape or pixels.dtype != np.uint8:
            raise ValueError(
                f"{name}[{PIXELS_KEY!r}] must be uint8 {self.pixel_shape}, "
                f"got {pixels.dtype} {pixels.shape}"
            )
        return pixels.reshape(self.stack, *self.frame_shape)

    # ----------------------------------------------------------------------------- sampling
    def sample(self, batch_size: int) -> Batch:
        """A batch drawn uniformly with replacement from the valid transitions.

        The indices come from the buffer's own seeded RNG: the sequence of batches is a
        function of the seed and of the sequence of ``add`` calls alone. ``obs`` / ``next_obs``
        are dicts: ``pixels`` uint8 ``(B, k * 3, H, W)`` (contiguous, values as stored) and each
        vector key float32 ``(B, *shape)``.
        """
        offsets = draw_offsets(self._rng, self._size, batch_size)
        idx = (self._tail + offsets) % self.capacity  # valid slots: tail .. head - 1, wrapping
        obs = self._gather(idx, self._obs_frames, self._vectors)
        next_obs = self._gather(idx, self._next_frames, self._next_vectors)
        return Batch(
            obs=obs,
            action=to_device(torch.from_numpy(self._action.take(idx, axis=0)), self.device),
            reward=to_device(torch.from_numpy(self._reward.take(idx)), self.device),
            next_obs=next_obs,
            terminated=to_device(torch.from_numpy(self._terminated.take(idx)), self.device),
        )

    def _gather(
        self, idx: np.ndarray, frame_numbers: np.ndarray, vectors: dict[str, np.ndarray]
    ) -> dict[str, torch.Tensor]:
        slots = torch.from_numpy(frame_numbers[idx] % self.frame_capacity).reshape(-1)
        pixels = self._frames_t.index_select(0, slots).view(len(idx), *self.pixel_shape)
        out = {PIXELS_KEY: to_device(pixels, self.device)}  # index_select / take copy
        for key, store in vectors.items():
            vec = torch.from_numpy(store.take(idx, axis=0)).view(len(idx), *self.vector_shapes[key])
            out[key] = to_device(vec, self.device)
        return out

    # ----------------------------------------------------------------------------- resume
    def _layout(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity,
            "frame_capacity": self.frame_capacity,
            "pixel_shape": self.pixel_shape,
            "frame_channels": self.frame_channels,
            "vector_shapes": self.vector_shapes,
            "act_dim": self.act_dim,
        }

    def state_dict(self, copy: bool = True) -> dict[str, Any]:
        """Everything to resume exactly: frames, transitions, positions, RNG state.

        Arrays are CPU torch tensors (``torch.save``/``torch.load`` with ``weights_only=True``),
        only the written part. ``copy=False`` returns views of the live storage (no extra memory
        for a big buffer), valid until the next :meth:`add`: save them right away.
        """
        frames = min(self._frames_written, self.frame_capacity)
        rows = self._rows

        def arr(a: np.ndarray, n: int) -> torch.Tensor:
            return saved_rows(a, n, copy)

        return {
            **self._layout(),
            "frames": arr(self._frames, frames),
            "obs_frames": arr(self._obs_frames, rows),
            "next_frames": arr(self._next_frames, rows),
            "oldest": arr(self._oldest, rows),
            "vectors": {k: arr(v, rows) for k, v in self._vectors.items()},
            "next_vectors": {k: arr(v, rows) for k, v in self._next_vectors.items()},
            "action": arr(self._action, rows),
            "reward": arr(self._reward, rows),
            "terminated": arr(self._terminated, rows),
            "head": self._head,
            "size": self._size,
            "rows": rows,
            "frames_written": self._frames_written,
            "last_next": None if self._last_next is None else list(self._last_next),
            "rng_state": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` (tensors or NumPy arrays) into this buffer.

        Raises :class:`~mintime.errors.UserError` for a buffer of another layout (capacity,
        frame capacity, shapes: resizing would change what gets overwritten, and so the resumed
        run) or a corrupt state.
        """
        saved = {
            "capacity": int(state["capacity"]),
            "frame_capacity": int(state["frame_capacity"]),
            "pixel_shape": tuple(int(d) for d in state["pixel_shape"]),
            "frame_channels": int(state["frame_channels"]),
            "vector_shapes": {
                k: tuple(int(d) for d in s) for k, s in dict(state["vector_shapes"]).items()
            },
            "act_dim": int(state["act_dim"]),
        }
        check_layout(saved, self._layout())
        rows, size, head = int(state["rows"]), int(state["size"]), int(state["head"])
        written = int(state["frames_written"])
        frames = min(written, self.frame_capacity)
        if not (0 <= size <= rows <= self.capacity and 0 <= head < self.capacity and written >= 0):
            raise UserError(f"corrupt replay state: rows={rows}, size={size}, head={head}")

        restore_rows(self._frames, state["frames"], frames, "frames")
        for name in ("obs_frames", "next_frames", "oldest", "action", "reward", "terminated"):
            restore_rows(getattr(self, "_" + name), state[name], rows, name)
        for key in self._vectors:
            restore_rows(self._vectors[key], state["vectors"][key], rows, key)
            restore_rows(self._next_vectors[key], state["next_vectors"][key], rows, key)
        self._rows, self._size, self._head, self._frames_written = rows, size, head, written
        last = state["last_next"]
        self._last_next = None if last is None else [int(x) for x in last]
        self._rng.bit_generator.state = state["rng_state"]
