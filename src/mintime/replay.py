"""Replay buffer: a preallocated NumPy ring buffer of transitions.

One transition is ``(obs, action, reward, next_obs, terminated)``.

Pitfalls this module is shaped around (see DESIGN.md, "Known pitfalls"):

* It stores ``terminated``, never ``done``. A transition cut by a time limit (``truncated``) is
  stored with ``terminated=False`` so the critic bootstraps through it; the minimum-time task's
  time limit is a property of the solution, not of the MDP.
* ``next_obs`` must be the observation the step reached. At a timeout that is the observation
  *before* the reset (Gymnasium's ``step`` return value), never the first observation of the next
  attempt.
* Resume must restore the contents *and* the sampling RNG, otherwise the resumed run draws other
  batches than the uninterrupted one: :meth:`ReplayBuffer.state_dict` holds both.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np
import torch


class Batch(NamedTuple):
    """A minibatch of transitions as torch tensors on the buffer's device.

    ``obs``/``next_obs`` are float32 of shape ``(B, *obs_shape)`` (uint8 pixels are converted to
    float32 *without* scaling: the pixel encoder scales), ``action`` float32 ``(B, act_dim)``,
    ``reward`` and ``terminated`` float32 ``(B,)`` (``terminated`` is 0.0 or 1.0).
    """

    obs: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: torch.Tensor
    terminated: torch.Tensor


class ReplayBuffer:
    """A fixed-capacity ring buffer; once full, each ``add`` overwrites the oldest transition.

    Args:
        obs_shape: shape of one observation, e.g. ``(6,)`` or ``(3, 84, 84)``.
        act_dim: size of the (flat, continuous) action.
        capacity: number of transitions kept (Appendix A.1 of the paper: 100K).
        obs_dtype: storage dtype of observations; ``np.uint8`` for pixels (4x smaller).
        seed: seed of the buffer's own sampling RNG (it never touches NumPy's global RNG).
        device: where :meth:`sample` puts the batch.

    All storage is allocated up front, so running out of memory happens at construction and not
    hours into a run.
    """

    def __init__(
        self,
        obs_shape: tuple[int, ...],
        act_dim: int,
        capacity: int,
        obs_dtype: Any = np.float32,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        obs_shape = tuple(int(d) for d in obs_shape)
        if capacity <= 0:
            raise ValueError(f"replay capacity must be positive, got {capacity}")
        if act_dim <= 0 or any(d <= 0 for d in obs_shape):
            raise ValueError(f"bad replay shapes: obs_shape={obs_shape}, act_dim={act_dim}")
        self.obs_shape = obs_shape
        self.act_dim = int(act_dim)
        self.capacity = int(capacity)
        self.obs_dtype = np.dtype(obs_dtype)
        self.device = torch.device(device)
        self._obs = np.zeros((self.capacity, *obs_shape), dtype=self.obs_dtype)
        self._next_obs = np.zeros((self.capacity, *obs_shape), dtype=self.obs_dtype)
        self._action = np.zeros((self.capacity, self.act_dim), dtype=np.float32)
        self._reward = np.zeros(self.capacity, dtype=np.float32)
        # Stored as float32 0/1 so that sampling needs no conversion for the (1 - terminated) term.
        self._terminated = np.zeros(self.capacity, dtype=np.float32)
        self._pos = 0  # index the next add writes
        self._size = 0
        self._rng = np.random.default_rng(seed)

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
        """Store one transition (called every env step: kept to plain array writes).

        ``terminated`` is Gymnasium's ``terminated`` (the MDP ended), NOT ``terminated or
        truncated``. ``next_obs`` is the observation returned by the step, which at a timeout is
        the one before the reset.
        """
        i = self._pos
        # NumPy casts on assignment (e.g. float64 obs into a float32 buffer) and raises if a
        # shape does not broadcast, so a wrong obs shape fails here and not in the learner.
        self._obs[i] = obs
        self._next_obs[i] = next_obs
        self._action[i] = action
        self._reward[i] = reward
        self._terminated[i] = bool(terminated)
        i += 1
        self._pos = 0 if i == self.capacity else i
        if self._size < self.capacity:
            self._size += 1

    def sample(self, batch_size: int) -> Batch:
        """A batch drawn uniformly with replacement from the stored transitions.

        The indices come from the buffer's own seeded RNG, so the sequence of batches is a
        function of the seed and of the sequence of ``add`` calls alone.
        """
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        idx = self._rng.integers(0, self._size, size=batch_size)
        return Batch(
            obs=self._to_tensor(self._obs.take(idx, axis=0)),
            action=self._to_tensor(self._action.take(idx, axis=0)),
            reward=self._to_tensor(self._reward.take(idx)),
            next_obs=self._to_tensor(self._next_obs.take(idx, axis=0)),
            terminated=self._to_tensor(self._terminated.take(idx)),
        )

    def _to_tensor(self, array: np.ndarray) -> torch.Tensor:
        # `take` returned a fresh array, so from_numpy shares nothing with the buffer itself.
        t = torch.from_numpy(array)
        if self.device.type != "cpu":
            # Move first, convert on the device: uint8 pixels cross the bus 4x smaller.
            t = t.to(self.device, non_blocking=True)
        return t if t.dtype == torch.float32 else t.float()

    # ----------------------------------------------------------------------------- resume
    def state_dict(self, copy: bool = True) -> dict[str, Any]:
        """Everything needed to resume exactly: contents, write position, size, RNG state.

        Arrays are returned as CPU torch tensors (plus plain Python values), so that the dict
        round-trips through ``torch.save`` / ``torch.load`` with the default ``weights_only=True``
        (NumPy arrays would need ``weights_only=False``). Only the filled part is included.

        With ``copy=False`` the tensors are views of the live storage (no extra memory for a big
        pixel buffer) and are only valid until the next :meth:`add`: save them right away.
        """
        n = self._size

        def arr(a: np.ndarray) -> torch.Tensor:
            t = torch.from_numpy(a[:n])
            return t.clone() if copy else t

        return {
            "obs": arr(self._obs),
            "action": arr(self._action),
            "reward": arr(self._reward),
            "next_obs": arr(self._next_obs),
            "terminated": arr(self._terminated),
            "pos": self._pos,
            "size": n,
            "capacity": self.capacity,
            "obs_shape": self.obs_shape,
            "act_dim": self.act_dim,
            "obs_dtype": self.obs_dtype.str,
            "rng_state": self._rng.bit_generator.state,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore a :meth:`state_dict` (tensors or NumPy arrays) into this buffer.

        Raises ``ValueError`` if the saved buffer has another capacity, shape or dtype: silently
        resizing would change which transitions get overwritten and so the resumed run.
        """
        saved = (
            int(state["capacity"]),
            tuple(int(d) for d in state["obs_shape"]),
            int(state["act_dim"]),
            np.dtype(state["obs_dtype"]),
        )
        mine = (self.capacity, self.obs_shape, self.act_dim, self.obs_dtype)
        if saved != mine:
            raise ValueError(
                f"replay state (capacity, obs_shape, act_dim, obs_dtype)={saved} does not match "
                f"this buffer's {mine}"
            )
        n, pos = int(state["size"]), int(state["pos"])
        if not (0 <= n <= self.capacity and 0 <= pos < self.capacity):
            raise ValueError(f"corrupt replay state: size={n}, pos={pos}")
        for name in ("obs", "action", "reward", "next_obs", "terminated"):
            src = np.asarray(state[name])
            if src.shape[0] != n:
                raise ValueError(f"corrupt replay state: {name!r} has {src.shape[0]} rows, not {n}")
            dst = getattr(self, "_" + name)
            dst[:n] = src
            dst[n:] = 0
        self._size, self._pos = n, pos
        self._rng.bit_generator.state = state["rng_state"]
