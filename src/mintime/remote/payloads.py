"""What the training loop sends through `mintime.remote`: transitions and acting weights.

- A transition is one message row of named arrays: ``obs``, ``action``, ``reward``,
  ``next_obs``, ``terminated``; a `Dict` observation's parts go as ``obs.pixels``,
  ``obs.proprio``, ... (so pixel frames cross the wire as uint8, never as floats).
- A policy is the parameters the robot side needs to act: the actor's, and for pixel SAC the
  encoder's too (its actor reads the critic's encoder). Names are ``actor.<param>`` and
  ``encoder.<param>``; values float32 arrays.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
import torch

from mintime.remote.wire import MessageError


def transition_arrays(obs: Any, action: Any, reward: float, next_obs: Any,
                      terminated: bool) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for prefix, value in (("obs", obs), ("next_obs", next_obs)):
        if isinstance(value, Mapping):
            out.update({f"{prefix}.{k}": np.asarray(v) for k, v in value.items()})
        else:
            out[prefix] = np.asarray(value, dtype=np.float32)
    out["action"] = np.asarray(action, dtype=np.float32)
    out["reward"] = np.asarray(reward, dtype=np.float32)
    out["terminated"] = np.asarray(bool(terminated))
    return out


def transition_rows(arrays: Mapping[str, np.ndarray]) -> list[tuple[Any, ...]]:
    """The ``(obs, action, reward, next_obs, terminated)`` rows of a received batch."""
    def part(prefix: str, i: int) -> Any:
        if prefix in arrays:
            return arrays[prefix][i]
        return {name[len(prefix) + 1:]: a[i] for name, a in arrays.items()
                if name.startswith(prefix + ".")}

    try:
        n = len(arrays["action"])
        return [(part("obs", i), arrays["action"][i], float(arrays["reward"][i]),
                 part("next_obs", i), bool(arrays["terminated"][i])) for i in range(n)]
    except (KeyError, IndexError, TypeError) as error:
        raise MessageError(f"not a batch of transitions ({error})") from None


def transition_checker(observation_space: Any, action_space: Any
                       ) -> Callable[[Mapping[str, np.ndarray]], None]:
    """A check of a received batch against the task's spaces (the hello's): the names and each
    row's shape of `transition_arrays`; it raises a MessageError for anything else."""
    def parts(prefix: str, space: Any) -> dict[str, tuple[int, ...]]:
        if hasattr(space, "spaces"):
            return {f"{prefix}.{k}": tuple(s.shape) for k, s in space.spaces.items()}
        return {prefix: tuple(space.shape)}

    expected = {**parts("obs", observation_space), **parts("next_obs", observation_space),
                "action": tuple(action_space.shape), "reward": (), "terminated": ()}

    def check(arrays: Mapping[str, np.ndarray]) -> None:
        if set(arrays) != set(expected):
            raise MessageError(f"a batch of {sorted(arrays)}, the hello's task has "
                               f"{sorted(expected)}")
        for name, shape in expected.items():
            if arrays[name].shape[1:] != shape or arrays[name].dtype.kind not in "biuf":
                raise MessageError(f"{name} rows of shape {arrays[name].shape[1:]} "
                                   f"({arrays[name].dtype}), the hello's task has {shape}")

    return check


def acting_modules(agent: Any) -> dict[str, torch.nn.Module]:
    """The modules `agent.act` uses: the actor, and a pixel agent's encoder."""
    modules = {"actor": agent.actor}
    if hasattr(agent, "encoder"):
        modules["encoder"] = agent.encoder
    return modules


def policy_arrays(agent: Any) -> dict[str, np.ndarray]:
    return {f"{name}.{key}": value.detach().cpu().numpy()
            for name, module in acting_modules(agent).items()
            for key, value in module.state_dict().items()}


def load_policy_arrays(agent: Any, arrays: Mapping[str, np.ndarray]) -> None:
    """Copy received weights into `agent`'s acting modules; a MessageError (and nothing
    changed) if they are not exactly that agent's parameters."""
    staged: list[tuple[torch.Tensor, np.ndarray]] = []
    expected = set()
    for name, module in acting_modules(agent).items():
        for key, tensor in module.state_dict().items():
            full = f"{name}.{key}"
            expected.add(full)
            value = arrays.get(full)
            if value is None or tuple(value.shape) != tuple(tensor.shape):
                raise MessageError(f"policy parameter {full} missing or of the wrong shape")
            staged.append((tensor, value))
    if set(arrays) != expected:
        raise MessageError(f"policy has unknown parameters {sorted(set(arrays) - expected)[:3]}")
    with torch.no_grad():
        for tensor, value in staged:
            tensor.copy_(torch.from_numpy(np.asarray(value)).to(tensor.dtype))


def robot_hello(config: Any, observation_space: Any, action_space: Any) -> dict[str, np.ndarray]:
    """What the robot side says first: its run's config (a `TrainConfig`) and its task's
    spaces."""
    from mintime.remote.spaces import json_bytes, space_to_dict

    return {"config": json_bytes(config.to_dict()),
            "spaces": json_bytes({"observation": space_to_dict(observation_space),
                                  "action": space_to_dict(action_space)})}
