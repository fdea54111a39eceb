"""`mintime reproduce`: the paper's simulation studies, one command each.

    mintime reproduce formulations|timeouts|hits [--scale 0.1] [--seeds N]
                      [--backend local|ray] [--workers N] [--address ADDR]
                      [--batched] [--max-stack N] [--device cpu|cuda|auto] --out reports/NAME

- formulations (Sec. 4): SAC with the guiding, contact and minimum-time formulations on
  reacher-easy and reacher-hard. Learning curves; the final policies' steps to goal and steps on
  goal (500 episodes x 5000 steps each, with actions sampled as the paper's released code did
  and deterministically, side by side); the cross-formulation curves (every policy scored on
  every formulation's task during training).
- timeouts (Sec. 5): minimum-time learning curves for several time limits on ball-in-cup,
  reacher-easy and reacher-hard, with 20,000 warm-up steps (Appendix A.1), beside the initial
  policy's target hits for the same time limits (the same env options and reset penalty as
  the runs: `settings.timeouts_plan`; the report names the goal condition).
- hits (Sec. 5): the hit histograms of the three tasks.

Each study trains through `mintime.sweep` (one sweep per task under `OUT/runs/ENV/`, so a rerun
of the same command resumes it: finished runs are skipped, interrupted ones resumed; with
`--batched` each curve's seeds train as one stacked learner), evaluates
through `mintime.evaluate`, counts hits through `mintime.hits`, draws through `mintime.plots`
(figures in `OUT/figures/`, each with its numbers in a CSV beside it) and writes `OUT/report.md`
with the tables: numbers, seeds, steps, wall time, and which defaults are the paper's and which
are mintime's.

Where the paper gives sizes they are the defaults: 30 seeds; Sec. 5's budgets (200K steps
Reacher-Easy, 500K Reacher-Hard, 300K Ball-in-Cup), time limits 50, 100, 500, 1000, 5000 and the
goal without the velocity condition, as the paper's code ran it; Sec. 4's 500 x 5000-step
evaluation and its cross-formulation evaluation every 10K steps. Where it gives none, the
choices are mintime's and the report says so: Sec. 4's budgets (Sec. 5's), its minimum-time
time limit and reset penalty (1000 and 20, the paper's example penalty), its velocity condition
(mintime's min-time default for the reacher, Table 1's "near-zero velocity").

`--scale` multiplies the training budgets (and the Sec. 5 warm-up, at least 1000) for a quick
look; the evaluation and the hit protocol keep their sizes.

The package, bottom to top: `settings` (the studies' sizes, the paper's and mintime's, and
`Settings`, one invocation), `running` (one task's sweep, the final evaluation), `report` (the
sections, tables and figures of `report.md`), `studies` (the three studies and `reproduce`) and
`cli` (`add_arguments`, `command`).
"""

from mintime.reproduce.cli import add_arguments, command
from mintime.reproduce.report import Section
from mintime.reproduce.settings import (
    BUDGETS,
    EVAL_EPISODES,
    EVAL_EVERY,
    FINAL_ACTIONS,
    FINAL_EPISODES,
    FINAL_STEPS,
    FORMULATION_ENVS,
    FORMULATIONS,
    HIT_ENVS,
    RESET_PENALTY,
    SEEDS,
    STUDIES,
    TIMEOUT_ENVS,
    TIMEOUT_TIME_LIMITS,
    TIMEOUT_WARMUP,
    Settings,
    eval_every,
    hits_plan,
    scaled,
    timeouts_plan,
)
from mintime.reproduce.studies import (
    STUDY_FUNCTIONS,
    formulations_study,
    hits_study,
    reproduce,
    timeouts_study,
)

__all__ = ["BUDGETS", "EVAL_EPISODES", "EVAL_EVERY", "FINAL_ACTIONS", "FINAL_EPISODES",
           "FINAL_STEPS", "FORMULATIONS", "FORMULATION_ENVS", "HIT_ENVS", "RESET_PENALTY",
           "SEEDS", "STUDIES", "STUDY_FUNCTIONS", "TIMEOUT_ENVS", "TIMEOUT_TIME_LIMITS",
           "TIMEOUT_WARMUP", "Section", "Settings", "add_arguments", "command", "eval_every",
           "formulations_study", "hits_plan", "hits_study", "reproduce", "scaled",
           "timeouts_plan", "timeouts_study"]
