"""Headless OpenGL for MuJoCo rendering: pick a backend, fail with a useful message.

MuJoCo's Python bindings choose their OpenGL backend from ``$MUJOCO_GL`` once, when
``mujoco`` is first imported. On a headless Linux machine (no ``$DISPLAY``) the default,
GLFW, cannot open a window, so :func:`configure_default_backend` sets ``MUJOCO_GL=egl``
when the variable is unset. It must run before the first ``import mujoco`` anywhere in
the process; :mod:`bikc_lite` calls it on import (before anything imports mujoco).
"""

from __future__ import annotations

import os
import platform
import sys

INSTALL_HINT = (
    "MuJoCo could not create an OpenGL context for offscreen rendering. On headless "
    "Linux use EGL: install the Mesa EGL libraries (Debian/Ubuntu: "
    "`apt-get install libegl1 libgl1-mesa-dri`, or an NVIDIA driver) and set "
    "MUJOCO_GL=egl before Python starts; or install OSMesa (`apt-get install "
    "libosmesa6`) and set MUJOCO_GL=osmesa; on a desktop with a display, MUJOCO_GL=glfw. "
    "Physics and state-only demos work without any of this; only images need OpenGL."
)


def configure_default_backend() -> str | None:
    """Set ``MUJOCO_GL=egl`` on headless Linux when unset; return the backend in effect.

    Returns the value of ``$MUJOCO_GL`` after the call (``None`` when left unset, i.e.
    MuJoCo's own default). Has no effect on the backend if ``mujoco`` was already
    imported before this call (MuJoCo reads the variable only at import).
    """
    if "MUJOCO_GL" not in os.environ and platform.system() == "Linux" and not os.environ.get("DISPLAY"):
        if "mujoco" not in sys.modules:
            os.environ["MUJOCO_GL"] = "egl"
    return os.environ.get("MUJOCO_GL")


class RenderingUnavailable(RuntimeError):
    """Raised when no OpenGL backend works; the message says what to install or set."""


def import_mujoco():
    """``import mujoco``, with a message that says what to do when the chosen GL backend is missing.

    MuJoCo loads the backend named by ``$MUJOCO_GL`` at import; with ``osmesa`` (or ``egl``)
    and no such library installed, the import itself fails deep inside PyOpenGL. Raises
    :class:`RenderingUnavailable` naming the backend and the fix.
    """
    try:
        import mujoco
    except (ImportError, AttributeError, OSError) as exc:
        backend = os.environ.get("MUJOCO_GL", "<unset>")
        raise RenderingUnavailable(
            f"`import mujoco` failed with MUJOCO_GL={backend}: that OpenGL backend is not usable here "
            f"({type(exc).__name__}: {exc}). Unset MUJOCO_GL or set MUJOCO_GL=egl (Mesa EGL: "
            f"`apt-get install libegl1 libgl1-mesa-dri`); for osmesa install `libosmesa6`.") from exc
    return mujoco


def make_renderer(model, height: int, width: int):
    """Create a ``mujoco.Renderer`` of ``height`` x ``width`` pixels for ``model``.

    Raises :class:`RenderingUnavailable` with :data:`INSTALL_HINT` (and the backend in
    use) when the OpenGL context cannot be created.
    """
    import mujoco

    try:
        return mujoco.Renderer(model, height=height, width=width)
    except Exception as exc:  # every backend failure mode lands here (ImportError, RuntimeError, OSError...)
        backend = os.environ.get("MUJOCO_GL", "<unset: MuJoCo's default, glfw>")
        late = ""
        if "MUJOCO_GL" not in os.environ:
            late = (" (MUJOCO_GL was unset when mujoco was imported; set it before the first "
                    "`import mujoco`, e.g. import bikc_lite.sim first or export it in the shell)")
        raise RenderingUnavailable(f"{INSTALL_HINT}\nBackend: MUJOCO_GL={backend}{late}. "
                                   f"Underlying error: {type(exc).__name__}: {exc}") from exc
