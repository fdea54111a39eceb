"""The actor side of training: one loop, and the learner handles that say where learning runs.

- `actor`: `ActorLoop`, the one loop of every mode (act, step, the two counters, the episode
  log, the cadence of metrics / evaluation / snapshots / checkpoints, signals, the summary).
- `handles`: the `LearnerHandle` protocol, `LocalLearner` (sync) and `PolicyOnly` (eval).
- `learner_process`: `LearnerProcess` (async, remote): the learner in a spawned process.
- `remote_learner`: `RemoteLearner` (remote-local): `mintime learner` over the transport.
- `learner_server`: the `mintime learner` command, the Learner behind a `LearnerEndpoint`.

`mintime.training` picks the pieces for a run's `--mode`; `mintime.remote` is the transport
they use and knows nothing of training.
"""
