"""Compatibility name until the CLI imports the `mintime learner` command from
`mintime.loops.learner_server` (issue 13's merge): then this module is removed, and
`mintime.remote` imports nothing from the loops."""

from mintime.loops.learner_server import add_arguments, command

__all__ = ["add_arguments", "command"]
