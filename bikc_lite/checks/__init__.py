"""Exercise checkers for the notebooks (one module per notebook, one shared mechanism).

``from bikc_lite import checks`` then ``fn = checks.check_xxx(fn)``. The mechanism
(:func:`run_check`) is documented in :mod:`bikc_lite.checks.core`.
"""

from .core import RESULTS, CheckFailed, CheckResult, compare, run_check, summary  # noqa: F401
from .nb01 import *  # noqa: F401,F403
from .nb02 import *  # noqa: F401,F403
from .nb03 import *  # noqa: F401,F403
from .nb04 import *  # noqa: F401,F403
from .nb05 import *  # noqa: F401,F403
from .nb06 import *  # noqa: F401,F403
from .nb07 import *  # noqa: F401,F403
from .nb08 import *  # noqa: F401,F403
