"""Shared test setup: the smoke preset, headless rendering, few threads."""

import os

os.environ.setdefault("BIKC_LITE_PRESET", "smoke")
os.environ.setdefault("MUJOCO_GL", "egl")
# Generated artifacts of the tests (and of the notebooks they execute) go to a scratch
# folder, never into the checkout's data/.
if "BIKC_LITE_DATA" not in os.environ:
    import tempfile

    os.environ["BIKC_LITE_DATA"] = tempfile.mkdtemp(prefix="bikc_lite_test_data_")

import torch  # noqa: E402

torch.set_num_threads(min(2, torch.get_num_threads()))
