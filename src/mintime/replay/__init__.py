"""Replay buffers: preallocated NumPy rings of transitions ``(obs, action, reward, next_obs,
terminated)``, sampled uniformly from their own seeded generator.

* :mod:`~mintime.replay.protocol`: the :class:`Replay` protocol every buffer keeps (``add``,
  ``sample``, ``len``, ``state_dict`` / ``load_state_dict``) and the :class:`Batch` it samples;
* :class:`ReplayBuffer` (:mod:`~mintime.replay.flat`): vector observations, float32;
* :class:`PixelReplayBuffer` (:mod:`~mintime.replay.pixels`): pixel observations, each uint8
  frame stored once and the frame stacks rebuilt by index.

Pitfalls the buffers are shaped around (DESIGN.md, "Known pitfalls"):

* They store ``terminated``, never ``done``. A transition cut by a time limit (``truncated``) is
  stored with ``terminated=False`` so the critic bootstraps through it; the minimum-time task's
  time limit is a property of the solution, not of the MDP.
* ``next_obs`` must be the observation the step reached. At a timeout that is the observation
  *before* the reset (Gymnasium's ``step`` return value), never the first observation of the
  next attempt.
* Resume must restore the contents *and* the sampling generator, otherwise the resumed run draws
  other batches than the uninterrupted one: ``state_dict`` holds both.

Stacked seeds: ``ReplayBuffer(seed=[s_1, ..., s_N])`` is N flat buffers as one, every array
with a leading seed axis ``(N, capacity, ...)``. ``add`` takes ``(N, ...)`` transitions (the N
envs step in lockstep, so the write position and size are shared); ``sample`` makes
:func:`~mintime.replay.protocol.draw_offsets` once per seed from that seed's own generator (so
each seed draws exactly what its single buffer draws) and gathers ``(N, B, ...)``;
``seed_state_dict(k)`` is an ordinary buffer's state. The frame buffer is not stacked (pixel
tasks train one seed per process).
"""

from mintime.replay.flat import ReplayBuffer
from mintime.replay.pixels import PixelReplayBuffer
from mintime.replay.protocol import Batch, Observations, Replay

__all__ = ["Batch", "Observations", "PixelReplayBuffer", "Replay", "ReplayBuffer"]
