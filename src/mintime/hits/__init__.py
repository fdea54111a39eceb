"""The initial-policy target-hit diagnostic (Sec. 5, 6): which time limit lets a minimum-time
task be learned.

- `mintime.hits.protocol`: counting (`count_hits`, `count_one`, `ActionStream`, `HitsResult`)
  and the recommendation (`recommend`, `Recommendation`);
- `mintime.hits.fast`: the fast path on the batched MuJoCo engine;
- `mintime.hits.outputs`: hits.csv, hits.json, hits.png and the printed table;
- `mintime.hits.command`: `mintime hits`.
"""

from mintime.hits.command import add_arguments, command
from mintime.hits.outputs import format_table, write_outputs
from mintime.hits.protocol import (
    CSV_COLUMNS,
    DEFAULT_RESET_PENALTY,
    DEFAULT_SEEDS,
    DEFAULT_STEPS,
    DEFAULT_TIME_LIMITS,
    POLICIES,
    THRESHOLD,
    THRESHOLD_STEPS,
    ActionStream,
    HitsResult,
    Recommendation,
    count_hits,
    count_one,
    recommend,
)

__all__ = [
    "CSV_COLUMNS", "DEFAULT_RESET_PENALTY", "DEFAULT_SEEDS", "DEFAULT_STEPS",
    "DEFAULT_TIME_LIMITS", "POLICIES", "THRESHOLD", "THRESHOLD_STEPS", "ActionStream",
    "HitsResult", "Recommendation", "add_arguments", "command", "count_hits", "count_one",
    "format_table", "recommend", "write_outputs",
]
