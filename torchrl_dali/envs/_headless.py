"""Headless MuJoCo rendering, set up before dm_control or mujoco is imported."""

import os

# EGL renders without a display (software llvmpipe where there is no GPU).
# A value the user chose (osmesa, glfw) is left alone.
os.environ.setdefault("MUJOCO_GL", "egl")
