"""Shared test set-up: headless EGL rendering for MuJoCo, and the repo root on sys.path."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")
