"""Shared test set-up: headless MuJoCo rendering (the CLI sets it where it starts; library
code never does), before any test imports dm_control."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
