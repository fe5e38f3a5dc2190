"""bikc_lite: a notebook-first, educational reproduction of BiKC.

BiKC (Yu et al.): a keypose-conditioned consistency policy for bimanual manipulation.
The modules follow the data flow of the project:
sim -> demos on disk -> keyposes -> datasets -> trained policies -> evaluation.
"""

__version__ = "0.1.0"

from .gl import configure_default_backend as _configure_gl

_configure_gl()  # MUJOCO_GL=egl on headless Linux, before anything imports mujoco
