"""The errors that end a command in a known way.

- `UserError`: bad input the user can correct (a flag, a value, a file). The CLI turns it into
  one line on stderr and exit status 2. It is deliberately *not* a `ValueError`: a `ValueError`
  from numpy, torch or our own code is a bug, and the CLI lets it show its traceback.
- `TrainingDiverged`: a loss became NaN or infinite. The run stops with exit status 1 and one
  line naming the step; its last good checkpoint is kept.
"""


class UserError(Exception):
    """Bad input from the user: a file, a flag or a value the user can correct."""


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept."""
