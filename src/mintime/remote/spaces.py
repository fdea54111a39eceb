"""Observation and action spaces as plain JSON, and JSON as bytes that can cross the wire.

The learner and the env server's clients never build the task themselves (on a robot that
would mean connecting to the robot twice): they are told its spaces. Only what the agents and
replay buffers read is kept: a `Box`'s shape, dtype and bounds, a `Dict`'s named Boxes.
"""

from __future__ import annotations

import json
import math
from typing import Any

import gymnasium as gym
import numpy as np

from mintime.remote.wire import MessageError

#: The most numbers one space may have (a 9 x 84 x 84 image has 63,504).
MAX_ELEMENTS = 10_000_000


def space_to_dict(space: gym.Space) -> dict[str, Any]:
    if isinstance(space, gym.spaces.Dict):
        return {"dict": {name: space_to_dict(s) for name, s in space.spaces.items()}}
    if isinstance(space, gym.spaces.Box):
        return {"box": {"shape": list(space.shape), "dtype": space.dtype.str,
                        "low": space.low.tolist(), "high": space.high.tolist()}}
    raise ValueError(f"cannot describe a {type(space).__name__} space (Box and Dict only)")


def space_from_dict(data: Any) -> gym.Space:
    """The space of `space_to_dict`; a MessageError for anything else (it came from a peer)."""
    try:
        if set(data) == {"dict"}:
            return gym.spaces.Dict({str(k): space_from_dict(v) for k, v in data["dict"].items()})
        box = data["box"]
        shape = tuple(int(n) for n in box["shape"])
        if len(shape) > 8 or not all(n > 0 for n in shape) or math.prod(shape) > MAX_ELEMENTS:
            raise ValueError(f"shape {shape}")
        dtype = np.dtype(box["dtype"])
        if dtype.kind not in "biuf":
            raise ValueError(f"dtype {dtype}")
        low = np.asarray(box["low"], dtype=dtype).reshape(shape)
        high = np.asarray(box["high"], dtype=dtype).reshape(shape)
        return gym.spaces.Box(low, high, shape=shape, dtype=dtype)
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        raise MessageError(f"not a space description ({error})") from None


def json_bytes(data: Any) -> np.ndarray:
    """`data` as JSON in a uint8 array (an array frame of a message)."""
    return np.frombuffer(json.dumps(data).encode(), dtype=np.uint8).copy()


def from_json_bytes(array: np.ndarray) -> Any:
    """The JSON value in a uint8 array; a MessageError if it is not JSON."""
    try:
        return json.loads(np.asarray(array, dtype=np.uint8).tobytes().decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as error:
        raise MessageError(f"not JSON ({error})") from None
