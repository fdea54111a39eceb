"""Compatibility names until the callers import from their new places (issue 13's merge).

`mintime.cli`, `mintime.sweep` and a few tests import these from here; at the merge they
import them from `mintime.training` (train, resume, check_task), `mintime.errors`
(TrainingDiverged), `mintime.learner` (seeds) and `mintime.loops.actor` (EPISODE_COLUMNS,
SAFETY_STOP_STATUS), and this module is removed.
"""

from mintime.errors import TrainingDiverged
from mintime.learner import seeds
from mintime.loops.actor import EPISODE_COLUMNS, SAFETY_STOP_STATUS
from mintime.training import check_task, resume, train

__all__ = ["EPISODE_COLUMNS", "SAFETY_STOP_STATUS", "TrainingDiverged", "check_task", "resume",
           "seeds", "train"]
