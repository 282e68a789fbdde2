"""The evaluation table's columns (defined with the eval-task contract in :mod:`omg_core.plugins.eval_columns`)."""

from omg_core.plugins.eval_columns import *  # noqa: F401,F403
from omg_core.plugins.eval_columns import __all__  # noqa: F401
