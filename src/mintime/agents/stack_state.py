"""A stack of N SAC seeds' state <-> N ordinary (unstacked) SAC states.

:class:`mintime.agents.sac.SAC` with N seeds keeps its parameters with the seed axis first: a
network with ``r`` nets per seed (the actor 1, the twin critics 2) has ``(N * r, ...)``
tensors, seed ``k``'s rows ``k*r .. k*r + r - 1``; ``log_alpha`` is ``(N,)``; each seed has its
own two generators. Each Adam steps every seed's rows of every tensor as a tensor of its own
(:func:`seed_views`), so its state is already per seed, seed-major: seed ``k``'s moments of its
``j``-th parameter are entry ``k * P + j`` (``P`` parameters per seed). An ordinary state (what
an unstacked agent's ``state_dict()`` is, and what every checkpoint holds) has the same keys with
seed ``k``'s part alone: ``(r, ...)`` tensors, a 0-d ``log_alpha``, entries ``0 .. P-1``. Here
are the two directions, as plain functions of state dicts:

* :func:`unstack`: seed ``k``'s ordinary state from the stack's (fresh tensors, never views);
* :func:`stack`: the stack's state from N ordinary ones, checked first (a ``UserError`` names
  what does not fit), so that a failed load changes nothing.

An ordinary state from a development version of the agent (actor layers stored 2-D, the target
critic under ``critic_target``) is accepted, as ``SAC.load_state_dict`` always did.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping, Sequence
from typing import Any

import torch

from mintime.errors import UserError

NETS = ("actor", "critic", "target_critic")
OPTIMIZERS = {"actor_opt": "actor", "critic_opt": "critic", "alpha_opt": "log_alpha"}
GENERATORS = ("update_gen", "act_gen")
POLICY_KEYS = ("obs_dim", "act_dim", "config", "actor", "critic", "log_alpha")
STATE_KEYS = (*POLICY_KEYS[:-1], "target_critic", "log_alpha", *OPTIMIZERS, *GENERATORS)



def _unfit(k: int, what: str) -> UserError:
    """The one-line refusal of seed k's saved agent state."""
    return UserError(f"seed {k}'s agent state does not fit this run: {what}")

def seed_shape(t: torch.Tensor, n: int) -> tuple[int, ...]:
    """The shape of one seed's part of a stacked tensor: ``(r, ...)`` of ``(n * r, ...)``;
    ``()`` of ``log_alpha``'s ``(n,)`` (a single agent's temperature is 0-d)."""
    return () if t.ndim <= 1 else (t.shape[0] // n, *t.shape[1:])


def seed_rows(t: torch.Tensor, n: int, k: int) -> torch.Tensor:
    """Seed ``k``'s part of the stacked tensor ``t`` (seed axis first), as a fresh tensor."""
    return t.detach().reshape(n, -1)[k].reshape(seed_shape(t, n)).clone()


def seed_views(tensors: Sequence[torch.Tensor], n: int) -> list[torch.Tensor]:
    """Seed-major views of stacked tensors: seed 0's part of each, then seed 1's, ... (each of
    its :func:`seed_shape`; an unstacked agent's are its tensors, whole)."""
    tensors = [t.detach() for t in tensors]
    return [t.view(n, *seed_shape(t, n))[k] for k in range(n) for t in tensors]


def _per_seed(state: Mapping[str, Any], of: str, n: int) -> list[tuple[int, ...]]:
    """The shapes of one seed's parameters that the optimizer of ``of`` steps, in its order (a
    network's ``state_dict`` holds exactly its parameters, in registration order)."""
    tensors = [state[of]] if of == "log_alpha" else list(state[of].values())
    return [seed_shape(t, n) for t in tensors]


def unstack(state: Mapping[str, Any], n: int, k: int,
            keys: Sequence[str] = STATE_KEYS) -> dict[str, Any]:
    """Seed ``k``'s ordinary state (``keys`` of it) from a stack's ``state``: the keys of an
    ordinary state, with every tensor seed-axis first and the generators' states as lists."""
    out: dict[str, Any] = {}
    for key in keys:
        value = state[key]
        if key in NETS:
            out[key] = {name: seed_rows(t, n, k) for name, t in value.items()}
        elif key == "log_alpha":
            out[key] = seed_rows(value, n, k)
        elif key in OPTIMIZERS:
            count = len(_per_seed(state, OPTIMIZERS[key], n))
            (group,) = value["param_groups"]
            out[key] = {
                "state": {
                    j: {name: t.clone() for name, t in value["state"][k * count + j].items()}
                    for j in range(count) if k * count + j in value["state"]
                },
                "param_groups": [{**copy.deepcopy(group), "params": list(range(count))}],
            }
        elif key in GENERATORS:
            out[key] = value[k].clone()
        else:
            out[key] = copy.deepcopy(value)
    return out


# ------------------------------------------------------------------------ N states -> a stack
def reshape_to(t: Any, shape: torch.Size | tuple[int, ...]) -> Any:
    """``t`` reshaped to ``shape`` if it holds the same number of elements in another shape."""
    shape = torch.Size(shape)
    if (
        isinstance(t, torch.Tensor)
        and t.ndim > 0
        and t.shape != shape
        and t.numel() == shape.numel()
    ):
        return t.reshape(shape)
    return t


def like(saved: Mapping[str, Any], own: Mapping[str, torch.Tensor]) -> dict[str, Any]:
    """Accept actor tensors saved before the actor became a stack of one net (development
    versions stored weights ``(in, out)`` and biases ``(out,)``, now ``(1, in, out)`` and
    ``(1, 1, out)``): same numbers, other shape. Anything else is left for the shape checks."""
    return {k: reshape_to(v, own[k].shape) if k in own else v for k, v in saved.items()}


def _normalised(state: Mapping[str, Any], seed_shapes: Mapping[str, Any]) -> dict[str, Any]:
    """An ordinary state in today's layout (development layouts converted)."""
    state = dict(state)
    if "target_critic" not in state and "critic_target" in state:  # early development key
        state["target_critic"] = state.pop("critic_target")
    actor_shapes = seed_shapes["actor"]
    state["actor"] = {name: reshape_to(t, actor_shapes[name]) if name in actor_shapes else t
                      for name, t in state["actor"].items()}
    actor_shapes = list(actor_shapes.values())
    opt = state["actor_opt"]
    state["actor_opt"] = {
        **opt,
        "state": {
            i: {name: reshape_to(t, actor_shapes[int(i)]) if name != "step" else t
                for name, t in moments.items()}
            for i, moments in opt["state"].items()
        },
    }
    return state


def _stacked(parts: Sequence[torch.Tensor], like_: torch.Tensor, what: str) -> torch.Tensor:
    """``parts`` (one per seed, each of ``like_``'s seed shape) stacked into ``like_``'s shape."""
    want = seed_shape(like_, len(parts))
    for k, part in enumerate(parts):
        if not isinstance(part, torch.Tensor) or tuple(part.shape) != want:
            got = tuple(part.shape) if isinstance(part, torch.Tensor) else type(part).__name__
            raise _unfit(k, f"{what} is {got}, this agent's is {want}")
    return torch.stack([p.detach().reshape(-1).to(like_.device, like_.dtype) for p in parts]
                       ).reshape(like_.shape)


def _stacked_optimizer(states: Sequence[Mapping[str, Any]], key: str,
                       shapes: Sequence[tuple[int, ...]]) -> dict[str, Any]:
    """One optimizer's state over the stack's seed-major views from N ordinary states."""
    count = len(shapes)
    groups = [s[key]["param_groups"] for s in states]
    settings = [[{k: v for k, v in g.items() if k != "params"} for g in gs] for gs in groups]
    stacked: dict[int, dict[str, Any]] = {}
    for k, state in enumerate(states):
        if len(groups[k]) != 1 or list(groups[k][0]["params"]) != list(range(count)):
            raise _unfit(k, f"{key} is not one group of {count} parameters")
        if settings[k] != settings[0]:
            raise _unfit(k, f"{key} has other settings than seed 0's")
        for j, moments in state[key]["state"].items():
            if not 0 <= int(j) < count:
                raise _unfit(k, f"{key} has state for parameter {j}")
            for name, t in moments.items():
                want = () if name == "step" else shapes[int(j)]
                if not isinstance(t, torch.Tensor) or tuple(t.shape) != want:
                    got = tuple(t.shape) if isinstance(t, torch.Tensor) else type(t).__name__
                    raise _unfit(k, f"{key} {name} [{j}] is {got}, this agent's is {want}")
            stacked[k * count + int(j)] = dict(moments)
    group = {**copy.deepcopy(groups[0][0]), "params": list(range(len(states) * count))}
    return {"state": stacked, "param_groups": [group]}


def stack(states: Sequence[Mapping[str, Any]], own: Mapping[str, Any]) -> dict[str, Any]:
    """The stack's state from N ordinary ``states``, shaped as ``own`` (the stack's current
    state, seed axis first); a ``UserError`` if they do not fit (then nothing is to load)."""
    n = len(own["update_gen"])
    if len(states) != n:
        raise UserError(f"{len(states)} agent states for a stack of {n} seeds")
    seed_shapes = {net: {name: seed_shape(t, n) for name, t in own[net].items()}
                   for net in NETS}
    normalised = []
    for k, state in enumerate(states):
        if (state["obs_dim"], state["act_dim"]) != (own["obs_dim"], own["act_dim"]):
            which = f"seed {k}'s agent state" if n > 1 else "agent state"
            raise UserError(
                f"{which} is for obs_dim={state['obs_dim']}, act_dim={state['act_dim']}, "
                f"not {own['obs_dim']}, {own['act_dim']}"
            )
        normalised.append(_normalised(state, seed_shapes))
    out: dict[str, Any] = {}
    for net in NETS:
        for k, state in enumerate(normalised):
            if set(state[net]) != set(own[net]):
                raise _unfit(k, f"{net} has parameters "
                                f"{sorted(state[net])}, this agent's {sorted(own[net])}")
        out[net] = {name: _stacked([s[net][name] for s in normalised], t, f"{net} {name}")
                    for name, t in own[net].items()}
    out["log_alpha"] = _stacked([s["log_alpha"] for s in normalised], own["log_alpha"],
                                "log_alpha")
    for key, of in OPTIMIZERS.items():
        out[key] = _stacked_optimizer(normalised, key, _per_seed(own, of, n))
    for key in GENERATORS:
        out[key] = [s[key] for s in normalised]
    return out
