"""dm_control's Reacher and Ball-in-Cup as GoalEnvs.

The physics, the models and the episode initialisation are dm_control's own (its `Physics`
subclasses and `Task.initialize_episode`); the physics is stepped exactly as dm_control's
`control.Environment` steps it, so a seeded mintime env follows the same trajectory as the
seeded dm_control env. What mintime adds is the GoalEnv contract: the goal test in `info`,
a goal-keeping reset, and an exact state capture for checkpoints.
"""

from __future__ import annotations

import os
import sys

# Headless rendering by default on Linux without a display (EGL; Mesa renders on the CPU).
# Set before dm_control is imported, which reads it once.
if sys.platform.startswith("linux") and not os.environ.get("DISPLAY"):
    os.environ.setdefault("MUJOCO_GL", "egl")

from collections.abc import Callable
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from dm_control.rl.control import Task
from dm_control.suite import ball_in_cup, reacher

from mintime.envs.base import (
    GoalEnv,
    check_action,
    keep_goal_requested,
    unknown_goal_parameter,
)
from mintime.values import number

# mj_getState signature covering everything mj_step reads: time, qpos, qvel, act,
# warm-start accelerations, controls and applied forces. Restoring it continues bit-exactly.
_FULL_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


class DMControlGoalEnv(GoalEnv):
    """A dm_control physics + task pair stepped at the task's control timestep."""

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 50}
    control_timestep: float = 0.02

    def __init__(
        self,
        physics: Any,
        make_task: Callable[[np.random.RandomState], Task],
        seed: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        self.physics = physics
        self._make_task = make_task
        self.task = make_task(np.random.RandomState(seed))
        self._n_sub_steps = round(self.control_timestep / physics.model.opt.timestep)
        data = physics.data.ptr
        # Views into MuJoCo's arrays (the memory stays put across mj_resetData).
        self._qpos, self._qvel, self._ctrl = data.qpos, data.qvel, data.ctrl
        nu = physics.model.nu
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(nu,), dtype=np.float32)
        self._has_reset = False

    # -- gymnasium API ---------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.task = self._make_task(np.random.RandomState(seed))
        goal = self._get_goal() if keep_goal_requested(options) and self._has_reset else None
        with self.physics.reset_context():
            self.task.initialize_episode(self.physics)
            if goal is not None:
                self._set_goal(goal)
        self._has_reset = True
        return self._observation(), self._info()

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._ctrl[:] = check_action(action, self.action_space.shape)
        self.physics.step(self._n_sub_steps)
        info = self._info()
        return self._observation(), float(info["goal_reached"]), False, False, info

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        return self.physics.render(height=240, width=320, camera_id=0)

    # -- checkpoints -----------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        return {
            "physics": self.physics.get_state(_FULL_STATE),
            "goal": self._get_goal(),
            "random": self.task.random.get_state(),
            "has_reset": self._has_reset,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.task.random.set_state(state["random"])
        self._set_goal(state["goal"])
        self.physics.set_state(state["physics"], _FULL_STATE)
        # dm_control's step leaves mj_step1's position/velocity stage computed for the
        # current state; recompute it so the next step continues exactly.
        mujoco.mj_step1(self.physics.model.ptr, self.physics.data.ptr)
        self._has_reset = state["has_reset"]

    # -- task specifics --------------------------------------------------------------------
    def _observation(self) -> np.ndarray:
        raise NotImplementedError

    def _get_goal(self) -> np.ndarray:
        raise NotImplementedError

    def _set_goal(self, goal: np.ndarray) -> None:
        raise NotImplementedError


def _velocity_tolerance(value: Any) -> np.ndarray | None:
    """None, one speed for both joints, or one per joint (rad/s), all positive."""
    if value is None:
        return None
    try:
        tol = np.broadcast_to(np.asarray(value, dtype=np.float64), (2,)).copy()
    except (TypeError, ValueError):
        raise ValueError(
            f"velocity_tolerance must be None, a number or two numbers, got {value!r}"
        ) from None
    if not np.all(np.isfinite(tol)) or np.any(tol <= 0):
        raise ValueError(f"velocity_tolerance must be positive, got {value!r}")
    return tol


class ReacherEnv(DMControlGoalEnv):
    """dm_control's two-link planar reacher; the goal is the fingertip inside the target.

    Observation (float32, 6-D): joint positions, the finger-to-target vector, joint velocities.
    With `velocity_tolerance` set, the goal also needs |joint speed| <= tolerance per joint
    (Table 1: "termination upon reaching the goal with near-zero velocity").

    Goal parameter `target_size` (a curriculum's): dm_control's `initialize_episode` writes the
    task's target size into the model at every reset; a new size given by
    `set_goal_parameter` is handed to the task at the next reset that draws a new goal, so a
    goal-keeping reset keeps the target's size as well as its place.
    """

    def __init__(
        self,
        target_size: float,
        velocity_tolerance: Any = None,
        seed: int | None = None,
        render_mode: str | None = None,
    ) -> None:
        if not target_size > 0:
            raise ValueError(f"target_size must be positive, got {target_size!r}")
        self.target_size = float(target_size)
        self.velocity_tolerance = _velocity_tolerance(velocity_tolerance)
        physics = reacher.Physics.from_xml_string(*reacher.get_model_and_assets())
        super().__init__(
            physics,
            lambda random: reacher.Reacher(target_size=self.target_size, random=random),
            seed,
            render_mode,
        )
        model = physics.model.ptr
        self._target = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "target")
        self._finger = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "finger")
        self._geom_xpos = physics.data.ptr.geom_xpos
        self._geom_pos = model.geom_pos
        self._geom_size = model.geom_size
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(6,), dtype=np.float32)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        if not (keep_goal_requested(options) and self._has_reset):
            # A new goal takes the current target size. (dm_control's Reacher keeps it in
            # `_target_size`, read by initialize_episode; it has no public setter.)
            self.task._target_size = self.target_size
        return super().reset(seed=seed, options=options)

    def goal_parameters(self) -> dict[str, float]:
        size = self._geom_size[self._target, 0] if self._has_reset else self.target_size
        return {"target_size": float(size)}

    def set_goal_parameter(self, name: str, value: float) -> None:
        if name != "target_size":
            raise unknown_goal_parameter(self, name)
        self.target_size = number("target_size", value)

    def get_state(self) -> dict[str, Any]:
        return {**super().get_state(), "target_size": self.target_size,
                "goal_target_size": float(self._geom_size[self._target, 0])}

    def set_state(self, state: dict[str, Any]) -> None:
        super().set_state(state)
        if "target_size" in state:  # states saved before the curriculum lack the sizes
            self.target_size = state["target_size"]
            self.task._target_size = state["goal_target_size"]
            self._geom_size[self._target, 0] = state["goal_target_size"]

    def finger_to_target(self) -> np.ndarray:
        """Vector from the fingertip to the target centre in the arm's plane."""
        return self._geom_xpos[self._target, :2] - self._geom_xpos[self._finger, :2]

    def goal_distance(self) -> float:
        return float(np.linalg.norm(self.finger_to_target()))

    def goal_reached(self) -> bool:
        # dm_control's own test: reward tolerance(dist, bounds=(0, r_target + r_finger)) == 1.
        radii = self._geom_size[self._target, 0] + self._geom_size[self._finger, 0]
        if not self.goal_distance() <= radii:
            return False
        tol = self.velocity_tolerance
        return tol is None or bool(np.all(np.abs(self._qvel) <= tol))

    def _observation(self) -> np.ndarray:
        obs = np.empty(6, dtype=np.float32)
        obs[0:2] = self._qpos
        obs[2:4] = self.finger_to_target()
        obs[4:6] = self._qvel
        return obs

    def _get_goal(self) -> np.ndarray:
        return self._geom_pos[self._target, :2].copy()

    def batch_view(self, batch: Any) -> _ReacherBatchView:
        return _ReacherBatchView(self, batch)

    def _set_goal(self, goal: np.ndarray) -> None:
        self._geom_pos[self._target, :2] = goal


class BallInCupEnv(DMControlGoalEnv):
    """dm_control's ball-in-cup catch; the goal is the ball inside the cup.

    Observation (float32, 8-D): cup and ball positions (x, z), then their velocities.
    The goal (the cup) moves with the cup, so a goal-keeping reset is a plain reset.
    """

    def __init__(self, seed: int | None = None, render_mode: str | None = None) -> None:
        physics = ball_in_cup.Physics.from_xml_string(*ball_in_cup.get_model_and_assets())
        super().__init__(physics, lambda random: ball_in_cup.BallInCup(random=random), seed,
                         render_mode)
        model = physics.model.ptr
        self._target = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "target")
        self._ball = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "ball")
        ball_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "ball")
        self._site_xpos = physics.data.ptr.site_xpos
        self._xpos = physics.data.ptr.xpos
        # dm_control's in_target(): |ball - target| < target half-size - ball radius, in x and z.
        ball_radius = model.geom_size[ball_geom, 0]
        self._inner_half_size = model.site_size[self._target, [0, 2]] - ball_radius
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, shape=(8,), dtype=np.float32)

    def ball_to_target(self) -> np.ndarray:
        return self._site_xpos[self._target, [0, 2]] - self._xpos[self._ball, [0, 2]]

    def goal_distance(self) -> float:
        return float(np.linalg.norm(self.ball_to_target()))

    def goal_reached(self) -> bool:
        return bool(np.all(np.abs(self.ball_to_target()) < self._inner_half_size))

    def _observation(self) -> np.ndarray:
        obs = np.empty(8, dtype=np.float32)
        obs[0:4] = self._qpos
        obs[4:8] = self._qvel
        return obs

    def _get_goal(self) -> np.ndarray:
        return np.zeros(0)

    def batch_view(self, batch: Any) -> _BallInCupBatchView:
        return _BallInCupBatchView(self, batch)

    def _set_goal(self, goal: np.ndarray) -> None:
        pass


# -- the same quantities over a mujoco.batch.Batch (mintime.envs.batched) ----------------------
def _row_norms(d: np.ndarray) -> np.ndarray:
    """np.linalg.norm of each row, bit for bit: the 1-D norm is sqrt(dot(x, x)) on BLAS, which
    rounds differently from an elementwise sum of squares; a batched matmul rounds as it does."""
    return np.sqrt(np.matmul(d[:, None, :], d[:, :, None])[:, 0, 0])


class _ReacherBatchView:
    """ReacherEnv's observation, goal distance and goal test for many simulations at once."""

    def __init__(self, env: ReacherEnv, batch: Any) -> None:
        self._target, self._finger = env._target, env._finger
        self._radii = env._geom_size[env._target, 0] + env._geom_size[env._finger, 0]
        self._tolerance = env.velocity_tolerance
        self._goal_pos = batch.expand("geom_pos")
        self._qpos, self._qvel = batch.bind("qpos"), batch.bind("qvel")
        self._geom_xpos = batch.bind("geom_xpos")

    def set_goal(self, sim: int, goal: np.ndarray) -> None:
        self._goal_pos[sim, self._target, :2] = goal

    def _finger_to_target(self, ids: np.ndarray) -> np.ndarray:
        xpos = self._geom_xpos[ids]
        return xpos[:, self._target, :2] - xpos[:, self._finger, :2]

    def observation(self, ids: np.ndarray) -> np.ndarray:
        obs = np.empty((len(ids), 6), dtype=np.float32)
        obs[:, 0:2] = self._qpos[ids]
        obs[:, 2:4] = self._finger_to_target(ids)
        obs[:, 4:6] = self._qvel[ids]
        return obs

    def goal_distance(self, ids: np.ndarray) -> np.ndarray:
        return _row_norms(self._finger_to_target(ids))

    def goal_reached(self, ids: np.ndarray) -> np.ndarray:
        reached = self.goal_distance(ids) <= self._radii
        if self._tolerance is not None:
            reached &= np.all(np.abs(self._qvel[ids]) <= self._tolerance, axis=1)
        return reached


class _BallInCupBatchView:
    """BallInCupEnv's observation, goal distance and goal test for many simulations at once."""

    def __init__(self, env: BallInCupEnv, batch: Any) -> None:
        self._target, self._ball = env._target, env._ball
        self._inner_half_size = env._inner_half_size
        self._qpos, self._qvel = batch.bind("qpos"), batch.bind("qvel")
        self._site_xpos, self._xpos = batch.bind("site_xpos"), batch.bind("xpos")

    def set_goal(self, sim: int, goal: np.ndarray) -> None:
        del sim, goal  # the goal moves with the cup

    def _ball_to_target(self, ids: np.ndarray) -> np.ndarray:
        return (self._site_xpos[ids][:, self._target][:, [0, 2]]
                - self._xpos[ids][:, self._ball][:, [0, 2]])

    def observation(self, ids: np.ndarray) -> np.ndarray:
        obs = np.empty((len(ids), 8), dtype=np.float32)
        obs[:, 0:4] = self._qpos[ids]
        obs[:, 4:8] = self._qvel[ids]
        return obs

    def goal_distance(self, ids: np.ndarray) -> np.ndarray:
        return _row_norms(self._ball_to_target(ids))

    def goal_reached(self, ids: np.ndarray) -> np.ndarray:
        return np.all(np.abs(self._ball_to_target(ids)) < self._inner_half_size, axis=1)
