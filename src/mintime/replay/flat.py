"""The flat replay buffer: a preallocated NumPy ring of float32 transitions (vector observations).

One transition is ``(obs, action, reward, next_obs, terminated)``, each stored whole (pixel
observations go to :class:`mintime.replay.PixelReplayBuffer`, which stores each frame once).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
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

#: The stored arrays, in the order of :class:`Batch` (and their state-dict keys).
FIELDS = ("obs", "action", "reward", "next_obs", "terminated")


class ReplayBuffer:
    """A fixed-capacity ring buffer; once full, each ``add`` overwrites the oldest transition.

    Args:
        obs_shape: shape of one observation, e.g. ``(6,)``.
        act_dim: size of the (flat, continuous) action.
        capacity: number of transitions kept (Appendix A.1 of the paper: 100K).
        seed: seed of the buffer's own sampling RNG (it never touches NumPy's global RNG). A
            sequence of N seeds makes a *stack* of N buffers (stacked seeds): every array has a
            leading seed axis, ``add`` takes N transitions at once (the N envs step in
            lockstep, so the write position and size are shared) and ``sample`` gives a batch
            of ``(N, B, ...)`` in which seed k drew its own indices from its own generator,
            exactly what ``ReplayBuffer(seed=seeds[k])`` draws.
        device: where :meth:`sample` puts the batch.

    Everything is float32 (observations are cast on ``add``). All storage is allocated up front,
    so running out of memory happens at construction and not hours into a run. The slots fill
    from 0, so the valid transitions are always slots ``0 .. len - 1``.
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        act_dim: int,
        capacity: int,
        seed: int | Sequence[int] = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        obs_shape = tuple(int(d) for d in obs_shape)
        if act_dim <= 0 or any(d <= 0 for d in obs_shape):
            raise ValueError(f"bad replay shapes: obs_shape={obs_shape}, act_dim={act_dim}")
        self.stacked = not isinstance(seed, int | np.integer)
        seeds = [int(s) for s in seed] if self.stacked else [int(seed)]  # type: ignore[union-attr]
        if not seeds:
            raise ValueError("a stack of replay buffers needs at least one seed")
        self.n_seeds = n = len(seeds)
        self.capacity = check_capacity(capacity)
        self.obs_shape = obs_shape
        self.act_dim = int(act_dim)
        self.device = torch.device(device)
        self._obs = np.zeros((n, self.capacity, *obs_shape), dtype=np.float32)
        self._next_obs = np.zeros((n, self.capacity, *obs_shape), dtype=np.float32)
        self._action = np.zeros((n, self.capacity, self.act_dim), dtype=np.float32)
        self._reward = np.zeros((n, self.capacity), dtype=np.float32)
        # Stored as float32 0/1 so that sampling needs no conversion for the (1 - terminated) term.
        self._terminated = np.zeros((n, self.capacity), dtype=np.float32)
        self._pos = 0  # index the next add writes
        self._size = 0
        self._rngs = [np.random.default_rng(s) for s in seeds]
        self._lanes = np.arange(n)[:, None]  # (N, 1): gathers (N, B) indices lane by lane

    def __len__(self) -> int:
        return self._size

    def add(
        self,
        obs: np.ndarray,
        action: np.ndarray,
        reward: float,
        next_obs: np.ndarray,
        terminated: bool,
    ) -> None:
        """Store one transition (called every env step: kept to plain array writes); a stack
        takes one per seed, ``(N, ...)`` each.

        ``terminated`` is Gymnasium's ``terminated`` (the MDP ended), NOT ``terminated or
        truncated``. ``next_obs`` is the observation returned by the step, which at a timeout is
        the one before the reset.
        """
        i = self._pos
        k = slice(None) if self.stacked else 0
        # NumPy casts on assignment (e.g. float64 obs into the float32 buffer) and raises if a
        # shape does not broadcast, so a wrong obs shape fails here and not in the learner.
        self._obs[k, i] = obs
        self._next_obs[k, i] = next_obs
        self._action[k, i] = action
        self._reward[k, i] = reward
        self._terminated[k, i] = terminated
        i += 1
        self._pos = 0 if i == self.capacity else i
        if self._size < self.capacity:
            self._size += 1

    def sample(self, batch_size: int) -> Batch:
        """A batch drawn uniformly with replacement from the stored transitions.

        The indices come from the buffer's own seeded RNG (a stack: each seed's own), so the
        sequence of batches is a function of the seed and of the sequence of ``add`` calls alone.
        """
        # Offsets = slots: they fill from 0.
        idx = np.stack([draw_offsets(rng, self._size, batch_size) for rng in self._rngs])

        def rows(array: np.ndarray) -> torch.Tensor:
            # A gather makes a fresh array, so from_numpy shares nothing with the buffer itself.
            taken = array[self._lanes, idx] if self.stacked else array[0].take(idx[0], axis=0)
            return to_device(torch.from_numpy(taken), self.device)

        return Batch(obs=rows(self._obs), action=rows(self._action), reward=rows(self._reward),
                     next_obs=rows(self._next_obs), terminated=rows(self._terminated))

    # ----------------------------------------------------------------------------- resume
    def _layout(self) -> dict[str, Any]:
        # "obs_dtype": always float32 now; kept so that checkpoints keep their layout.
        return {"capacity": self.capacity, "obs_shape": self.obs_shape,
                "act_dim": self.act_dim, "obs_dtype": np.dtype(np.float32).str}

    def state_dict(self, copy: bool = True) -> dict[str, Any]:
        """Everything needed to resume exactly: contents, write position, size, RNG state.

        Arrays are returned as CPU torch tensors (plus plain Python values), so that the dict
        round-trips through ``torch.save`` / ``torch.load`` with the default ``weights_only=True``
        (NumPy arrays would need ``weights_only=False``). Only the filled part is included.

        With ``copy=False`` the tensors are views of the live storage (no extra memory) and are
        only valid until the next :meth:`add`: save them right away. A stack has no state dict
        of its own: each seed's is an ordinary one (:meth:`seed_state_dict`).
        """
        if self.stacked:
            raise TypeError("a stack of replay buffers saves one state per seed: seed_state_dict")
        return self.seed_state_dict(0, copy)

    def seed_state_dict(self, k: int, copy: bool = True) -> dict[str, Any]:
        """Seed k's buffer as an ordinary (unstacked) buffer's :meth:`state_dict`."""
        n = self._size
        return {
            **{name: saved_rows(getattr(self, "_" + name)[k], n, copy) for name in FIELDS},
            "pos": self._pos,
            "size": n,
            **self._layout(),
            "rng_state": self._rngs[k].bit_generator.state,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a :meth:`state_dict` (tensors or NumPy arrays) into this buffer.

        Raises :class:`~mintime.errors.UserError` if the saved buffer has another capacity,
        shape or dtype (silently resizing would change which transitions get overwritten and so
        the resumed run), or is corrupt.
        """
        self.load_seed_state_dicts([state])

    def load_seed_state_dicts(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Restore one ordinary :meth:`state_dict` per seed (a UserError if they do not fit this
        buffer or, in a stack, were not saved at the same position: the envs step in lockstep)."""
        if len(states) != self.n_seeds:
            raise UserError(f"{len(states)} replay states for a stack of {self.n_seeds}")
        positions = set()
        for k, state in enumerate(states):
            saved = {
                "capacity": int(state["capacity"]),
                "obs_shape": tuple(int(d) for d in state["obs_shape"]),
                "act_dim": int(state["act_dim"]),
                "obs_dtype": np.dtype(state.get("obs_dtype", np.float32)).str,
            }
            check_layout(saved, self._layout())
            n, pos = int(state["size"]), int(state["pos"])
            if not (0 <= n <= self.capacity and 0 <= pos < self.capacity):
                raise UserError(f"corrupt replay state: size={n}, pos={pos}")
            positions.add((n, pos))
            for name in FIELDS:
                restore_rows(getattr(self, "_" + name)[k], state[name], n, name)
        if len(positions) != 1:
            raise UserError(f"the seeds' replay states were saved at different positions "
                            f"{sorted(positions)}: they are not one stack")
        self._size, self._pos = positions.pop()
        for rng, state in zip(self._rngs, states, strict=True):
            rng.bit_generator.state = state["rng_state"]
