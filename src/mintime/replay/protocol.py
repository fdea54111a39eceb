"""What every replay buffer is: the :class:`Replay` protocol, the :class:`Batch` it samples, and
the few steps both buffers take the same way (the index draw, saving and restoring rows).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np
import torch

from mintime.errors import UserError

#: A batch of observations: a tensor ``(B, *obs_shape)`` (vector observations) or a dict of them
#: (pixel observations: ``pixels`` uint8 ``(B, k * 3, H, W)``, ``proprio`` float32 ...).
Observations = torch.Tensor | dict[str, torch.Tensor]


class Batch(NamedTuple):
    """A minibatch of transitions as torch tensors on the buffer's device.

    ``obs`` / ``next_obs``: float32 ``(B, *obs_shape)`` from :class:`~mintime.replay.ReplayBuffer`,
    a dict (``pixels`` uint8 as stored, unscaled: the agent crops and scales; vector entries
    float32) from :class:`~mintime.replay.PixelReplayBuffer`. ``action`` float32 ``(B, act_dim)``,
    ``reward`` and ``terminated`` float32 ``(B,)`` (``terminated`` is 0.0 or 1.0). It unpacks as
    ``obs, action, reward, next_obs, terminated = batch``.
    """

    obs: Observations
    action: torch.Tensor
    reward: torch.Tensor
    next_obs: Observations
    terminated: torch.Tensor


@runtime_checkable
class Replay(Protocol):
    """A replay buffer: what the learner calls, whichever buffer it holds.

    ``add`` stores one transition: ``terminated`` is Gymnasium's (the MDP ended), never
    ``terminated or truncated``; ``next_obs`` is the observation the step returned (at a timeout,
    the one before the reset). ``sample`` draws uniformly with replacement from the buffer's own
    seeded generator. ``state_dict`` holds everything to resume exactly (contents, positions,
    the generator's state) as CPU tensors and plain values (``torch.load(weights_only=True)``);
    ``copy=False`` returns views of the live storage, valid until the next ``add``.
    """

    capacity: int

    def __len__(self) -> int: ...

    def add(
        self, obs: Any, action: Any, reward: float, next_obs: Any, terminated: bool
    ) -> None: ...

    def sample(self, batch_size: int) -> Batch: ...

    def state_dict(self, copy: bool = True) -> dict[str, Any]: ...

    def load_state_dict(self, state: Mapping[str, Any]) -> None: ...


# --------------------------------------------------------------------------- shared steps
def check_capacity(capacity: int) -> int:
    """``capacity`` as an int, or a :class:`UserError` (it is the user's ``buffer_size``)."""
    if not capacity > 0:
        raise UserError(f"replay capacity must be positive, got {capacity}")
    return int(capacity)


def draw_offsets(rng: np.random.Generator, size: int, batch_size: int) -> np.ndarray:
    """``batch_size`` offsets into the ``size`` valid transitions, uniform with replacement.

    The one random draw of every ``sample`` (its order and count are what a resumed run must
    repeat exactly). With a leading seed axis, each seed makes this draw from its own generator.
    """
    if size == 0:
        raise ValueError("cannot sample from an empty replay buffer")
    return rng.integers(0, size, size=batch_size)


def to_device(t: torch.Tensor, device: torch.device) -> torch.Tensor:
    """``t`` on ``device`` (``t`` is a fresh gather, so nothing aliases the buffer)."""
    return t.to(device, non_blocking=True) if device.type != "cpu" else t


def saved_rows(array: np.ndarray, n: int, copy: bool) -> torch.Tensor:
    """The first ``n`` rows of ``array`` for a state dict: a copy, or a view (``copy=False``)."""
    t = torch.from_numpy(array[:n])
    return t.clone() if copy else t


def restore_rows(dst: np.ndarray, src: Any, n: int, name: str) -> None:
    """Write ``n`` saved rows (tensor or array) into ``dst`` and zero the rest."""
    src = np.asarray(src)
    if src.shape[:1] != (n,) or src.shape[1:] != dst.shape[1:]:
        raise UserError(f"corrupt replay state: {name!r} has shape {src.shape}, not ({n}, ...)")
    dst[:n] = src
    dst[n:] = 0


def check_layout(saved: Mapping[str, Any], mine: Mapping[str, Any]) -> None:
    """Refuse a saved buffer of another layout: resizing would change which transitions get
    overwritten, and so the resumed run."""
    if dict(saved) != dict(mine):
        raise UserError(f"replay state layout {dict(saved)} does not match this buffer's {mine}")
