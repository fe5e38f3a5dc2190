"""Shared test setup: the smoke preset, headless rendering, few threads."""

import os

os.environ.setdefault("BIKC_LITE_PRESET", "smoke")
os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))
