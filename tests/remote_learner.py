"""A stand-in learner process for tests/test_transport.py: receives, checkpoints, resumes.

    python tests/remote_learner.py ADDRESS TOKEN RUN_DIR STOP_AT PERSIST_EVERY

Its "replay buffer" is the list of each transition's ``seq`` field. It checkpoints the first
k * PERSIST_EVERY transitions atomically (``buffer.npy``) as they arrive and acknowledges them
as persisted. On start it resumes from ``buffer.npy`` if there is one. Once it holds STOP_AT
transitions it checkpoints them all, writes ``done`` and keeps serving until it is killed.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import numpy as np

from mintime.remote import LearnerEndpoint


def checkpoint(run_dir: Path, buffer: list[int], endpoint: LearnerEndpoint) -> None:
    tmp = run_dir / "buffer.tmp.npy"
    np.save(tmp, np.asarray(buffer, dtype=np.int64))
    os.replace(tmp, run_dir / "buffer.npy")
    (run_dir / "learner.tmp.json").write_text(json.dumps({"transitions_received": len(buffer)}))
    os.replace(run_dir / "learner.tmp.json", run_dir / "learner.json")
    endpoint.ack_persisted(len(buffer))


def main(address: str, token: str, run_dir: str, stop_at: str, persist_every: str) -> None:
    out = Path(run_dir)
    saved = out / "buffer.npy"
    buffer: list[int] = np.load(saved).tolist() if saved.exists() else []
    endpoint = LearnerEndpoint.bind(address, token, resume_from=len(buffer))
    (out / "listening").write_text(str(os.getpid()))
    persisted = len(buffer)
    while True:
        for batch in endpoint.poll(0.05):
            buffer.extend(batch.arrays["seq"].tolist())
        # Checkpoint whole multiples of PERSIST_EVERY only, so the test knows some received
        # transitions are not yet persisted; all of them at the end.
        every = int(persist_every)
        target = len(buffer) if len(buffer) >= int(stop_at) else len(buffer) // every * every
        if target > persisted:
            checkpoint(out, buffer[:target], endpoint)
            persisted = target
        if persisted >= int(stop_at) and not (out / "done").exists():
            (out / "done").write_text("")


if __name__ == "__main__":
    main(*sys.argv[1:])
