"""The tasks, one module each: what a task is (its :class:`~bikc_lite.aloha.TaskSpec`) and what
makes it that task (scene, object ranges, contacts, staged reward, scripted schedule, keypose
settings), registered once with :func:`~bikc_lite.aloha.register_task`.

- :mod:`.transfer_cube`: ACT's Transfer Cube (paper Sec. 5.1);
- :mod:`.insertion`: ACT's Insertion, also one arm at a time in two orders;
- :mod:`.conveyor`: a simulated version of the paper's real-world conveyor task (Sec. 5.2).

A new task is a module here that builds its spec and registers it, plus its import below.
"""

from . import transfer_cube, insertion, conveyor  # noqa: F401  (registration order = TASK_NAMES order)
