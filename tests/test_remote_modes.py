"""The remote modes end to end: real `mintime learner`, `mintime env-server` and `mintime train`
processes on loopback sockets (the transport itself is tested in test_transport.py).

- remote-local: a learner killed with SIGKILL mid-run and restarted with --resume; the robot
  side's `transitions_sent` equals the learner's `transitions_received`, and the learner's
  replay buffer is the robot's one stream of transitions, each once (no gap, no repeat);
- rogue peers (no token, wrong token, garbage, a malformed message signed with the token)
  during training: rejected and counted, training undisturbed;
- a learner restarted *without* --resume: the robot side stops with one line, exit status 2;
- `--on-learner-loss stop` with no learner: a checkpoint and exit status 3;
- remote (env server): the same episodes as a local run before learning starts, and the env
  server's answers cached so a resent request never steps twice.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
from pathlib import Path

import numpy as np
import pytest
import torch
import zmq

from mintime.agents.configs import SACConfig
from mintime.remote import wire
from mintime.remote.sockets import recv_message, socket_options
from tests.helpers import (
    FAST,
    TOKEN,
    finish,
    free_port,
    read_rows,
    spawn,
    wait_for,
    without_clock,
)


def keyed_socket(address: str) -> zmq.Socket:
    """A DEALER that passes the connection's handshake (it holds the token)."""
    sock = zmq.Context.instance().socket(zmq.DEALER)
    socket_options(sock, wire.DEFAULT_MAX_MESSAGE_BYTES, wire.token_key(TOKEN), server=False)
    sock.connect(address)
    return sock


def read_json(path: Path) -> dict:
    return json.loads(path.read_text())


def learner(address: str, run_dir: Path, *extra: str):
    return spawn("learner", "--listen", address, "--token", TOKEN, "--run-dir", str(run_dir),
                 "--checkpoint-every", "200", "--quiet", *extra)


def robot(address: str, run_dir: Path, steps: int, dt: float, *extra: str):
    return spawn("train", *FAST, "--mode", "remote-local", "--remote", address, "--token", TOKEN,
                 "--steps", str(steps), "--realtime", "--dt", str(dt), "--run-dir", str(run_dir),
                 *extra)


def persisted(run_dir: Path) -> int:
    try:
        return read_json(run_dir / "learner.json")["transitions_persisted"]
    except (OSError, ValueError, KeyError):
        return 0


def newest_checkpoint(run_dir: Path) -> dict:
    path = max((run_dir / "checkpoints").glob("step_*.pt"),
               key=lambda p: int(p.stem.split("_")[1]))
    return torch.load(path, map_location="cpu", weights_only=False)


def test_learner_killed_and_resumed_loses_and_repeats_nothing(tmp_path):
    address = f"tcp://127.0.0.1:{free_port()}"
    learner_dir, robot_dir = tmp_path / "learner", tmp_path / "robot"
    first = learner(address, learner_dir)
    run = robot(address, robot_dir, 4000, 0.004)
    wait_for(lambda: persisted(learner_dir) >= 400, what="the learner's first checkpoints")
    first.send_signal(signal.SIGKILL)  # received but unpersisted transitions die with it
    first.wait()
    killed_at = persisted(learner_dir)
    second = learner(address, learner_dir, "--resume")
    status, err = finish(run)
    assert status == 0, err
    status, err = finish(second)
    assert status == 0, err

    sent = read_json(robot_dir / "summary.json")
    held = read_json(learner_dir / "learner.json")
    assert sent["transitions_sent"] == held["transitions_received"] == sent["env_steps"]
    assert sent["transitions_persisted"] == sent["transitions_sent"]
    assert held["transitions_persisted"] == held["transitions_received"] > killed_at
    assert sent["retransmitted"] > 0  # the restarted learner got the unpersisted ones again
    assert read_json(learner_dir / "summary.json")["robot_done"] is True

    # The learner's buffer is the robot's stream: each transition's next_obs is the next one's
    # obs except across a reset (after a goal or a timeout), so a lost or repeated transition
    # would show as an extra break in the chain.
    buffer = newest_checkpoint(learner_dir)["buffer"]
    obs, next_obs = buffer["obs"].numpy(), buffer["next_obs"].numpy()
    assert len(obs) == sent["transitions_sent"]
    breaks = int((~np.all(np.isclose(next_obs[:-1], obs[1:]), axis=1)).sum())
    episodes = read_rows(robot_dir / "episodes.csv")
    resets = (len(episodes) + sum(int(e["timeouts"]) for e in episodes)
              + sent["open_episode"]["timeouts"])
    # (no break after the last transition: it ended a sub-episode if the open one has no steps
    # beyond its timeouts, time limit 20)
    open_episode = sent["open_episode"]
    last_was_reset = open_episode["env_steps"] == 20 * open_episode["timeouts"]
    assert breaks == resets - last_was_reset


def _rogue(address: str, stop: threading.Event, sent: list[int]) -> None:
    """Bad peers: no MAC, a wrong token, garbage, a signed message that is malformed (each
    passing the connection's handshake), and a peer without the token (it never gets past it)."""
    context = zmq.Context.instance()
    good = wire.encode(wire.token_key(TOKEN), wire.PING, 0, None, {"stream": "x"})[0]
    header = b"\x81\xa1v\x02"  # msgpack, but not a header
    length = len(header).to_bytes(4, "little")
    malformed = wire._mac(wire.token_key(TOKEN), [length, header]) + length + header
    messages = [[good[32:]], wire.encode(wire.token_key("a-wrong-token-0123"), wire.PING, 0,
                                         None, {"stream": "x"}), [b"garbage"] * 3, [malformed]]
    socks = [keyed_socket(address) for _ in messages]
    stranger = context.socket(zmq.DEALER)
    stranger.setsockopt(zmq.LINGER, 0)
    stranger.connect(address)
    while not stop.wait(0.05):
        for sock, frames in zip(socks, messages, strict=True):
            sock.send_multipart(frames)
            sent[0] += 1
        with contextlib.suppress(zmq.Again):
            stranger.send_multipart([good], zmq.NOBLOCK)
        for sock in [*socks, stranger]:
            assert not sock.poll(0)  # a rejected peer gets no reply
    for sock in [*socks, stranger]:
        sock.close()


def robot_updates(run_dir: Path) -> int:
    """The policy version the robot side acted with at its last metrics row (0 before one)."""
    try:
        return max([int(row["updates"]) for row in read_rows(run_dir / "metrics.csv")] + [0])
    except (OSError, KeyError, ValueError):
        return 0


def test_bad_token_and_malformed_messages_are_rejected_without_disturbing_training(tmp_path):
    """On a busy machine the learner's first policy may take long to come: the robot side acts
    until it has one (seen in its metrics), is stopped, and is resumed for a last few steps
    (its stream continues), so the test waits for the event, not for a speed."""
    address = f"tcp://127.0.0.1:{free_port()}"
    learner_dir, robot_dir = tmp_path / "learner", tmp_path / "robot"
    serve = learner(address, learner_dir)
    run = robot(address, robot_dir, 1_000_000, 0.004, "--log-every", "100")
    stop, sent = threading.Event(), [0]
    thread = threading.Thread(target=_rogue, args=(address, stop, sent))
    thread.start()
    try:
        wait_for(lambda: robot_updates(robot_dir) > 0 and sent[0] >= 40, timeout=300,
                 what="a policy back at the robot through the noise", process=run)
        run.send_signal(signal.SIGTERM)
        assert finish(run)[0] == 0
        step = newest_checkpoint(robot_dir)["counters"]["step"]
        run = spawn("train", "--resume", str(robot_dir), "--steps", str(step + 100),
                    "--token", TOKEN, "--quiet")
        status, err = finish(run, timeout=300)
    finally:
        stop.set()
        thread.join()
        if run.poll() is None:
            run.kill()
        if serve.poll() is None and stop.is_set() and run.returncode != 0:
            serve.kill()
    assert status == 0, err
    assert finish(serve)[0] == 0
    robot_summary = read_json(robot_dir / "summary.json")
    held = read_json(learner_dir / "learner.json")
    assert held["transitions_received"] == robot_summary["transitions_sent"]
    assert sent[0] >= 40 and held["rejected"] >= sent[0] // 2  # (the last ones after it saved)
    assert robot_summary["updates"] > 0  # policies came back through the noise


def test_a_learner_restarted_without_resume_stops_the_robot_side_with_exit_2(tmp_path):
    address = f"tcp://127.0.0.1:{free_port()}"
    run = robot(address, tmp_path / "robot", 100_000, 0.004)
    first = learner(address, tmp_path / "learner")
    wait_for(lambda: persisted(tmp_path / "learner") >= 200, what="a checkpoint")
    first.send_signal(signal.SIGKILL)
    first.wait()
    fresh = learner(address, tmp_path / "other")
    status, err = finish(run)
    fresh.send_signal(signal.SIGTERM)
    finish(fresh)
    assert status == 2
    lines = [line for line in err.strip().splitlines() if not line.startswith("over-run")]
    assert len(lines) == 1 and "without --resume" in lines[0]


def test_on_learner_loss_stop_checkpoints_and_exits_3(tmp_path):
    address = f"tcp://127.0.0.1:{free_port()}"  # nobody listens here
    run = robot(address, tmp_path / "robot", 100_000, 0.004, "--on-learner-loss", "stop")
    status, err = finish(run)
    assert status == 3, err
    assert "--on-learner-loss stop" in err and "no learner" in err
    state = newest_checkpoint(tmp_path / "robot")
    assert state["transport"]["sent"] > 0  # and every one of them kept for the learner
    assert state["transport"]["unpersisted"]["first_seq"] == 0
    assert len(state["transport"]["unpersisted"]["arrays"]["action"]) == \
        state["transport"]["sent"]


def test_remote_env_gives_the_local_episodes_before_learning(tmp_path):
    from mintime.cli import main

    address = f"tcp://127.0.0.1:{free_port()}"
    server = spawn("env-server", "--listen", address, "--token", TOKEN, "--quiet")
    try:
        common = [*FAST, "--steps", "600", "--warmup", "10000", "--learner-threads", "1"]
        assert main(["train", *common, "--run-dir", str(tmp_path / "local")]) == 0
        status, err = finish(spawn("train", *common, "--mode", "remote", "--remote", address,
                                   "--token", TOKEN, "--run-dir", str(tmp_path / "remote")))
        assert status == 0, err
    finally:
        server.send_signal(signal.SIGTERM)
        assert finish(server)[0] == 0

    def episodes(name: str) -> list[dict[str, str]]:
        return without_clock(read_rows(tmp_path / name / "episodes.csv"))

    assert episodes("remote") and episodes("remote") == episodes("local")


class HandClient:
    """An env-server client made by hand (a keyed socket in its own session)."""

    def __init__(self, address: str, client: str = "c") -> None:
        self.key, self.client = wire.token_key(TOKEN), client
        self.sock = keyed_socket(address)
        self.server = ""

    def frames(self, seq: int, method: str, arrays=None, **meta) -> list[bytes]:
        return wire.encode(self.key, wire.CALL, seq, arrays,
                           {"client": self.client, "method": method, **meta},
                           session=self.client, to=self.server, n=seq)

    def call(self, frames: list[bytes], timeout_ms: int = 5000) -> wire.Message | None:
        self.sock.send_multipart(frames)
        if not self.sock.poll(timeout_ms):
            return None
        reply = wire.decode(self.key, self.sock.recv_multipart(), 1 << 20,
                            frozenset([wire.REPLY]))
        self.server = reply.session
        return reply


def make_request(env: str = "dot-reacher-easy") -> np.ndarray:
    return np.frombuffer(json.dumps({"env": env, "options": {}, "seed": 0}).encode(),
                         np.uint8).copy()


def test_env_server_answers_a_resent_request_from_its_cache_and_ignores_bad_tokens():
    from mintime.remote.env_server import EnvServer, RemoteGoalEnv

    server = EnvServer("tcp://127.0.0.1:0", TOKEN, quiet=True)
    stop = threading.Event()

    def handle() -> None:  # serve()'s loop, without its signal handlers (main thread only)
        while not stop.is_set():
            if server._socket.poll(20):
                server._handle(*recv_message(server._socket, routed=True))

    thread = threading.Thread(target=handle)
    thread.start()
    try:
        # A request sent twice (its reply lost, say) is answered twice, stepped once.
        client = HandClient(server.address)
        assert client.call(client.frames(0, "hello")) is not None
        calls = [client.frames(1, "make", {"request": make_request()}),
                 client.frames(2, "reset"),
                 *[client.frames(3, "step", {"action": np.ones(2, np.float32)})] * 2,
                 client.frames(4, "step", {"action": np.ones(2, np.float32)})]
        replies = [client.call(frames) for frames in calls]
        client.sock.close()
        assert server.requests == 4  # the repeat came from the cache
        obs = [r.arrays["obs"] for r in replies[1:]]
        np.testing.assert_array_equal(obs[1], obs[2])
        assert not np.array_equal(obs[2], obs[3])  # ... and the next step moved on
        # The real client: a good token works, a wrong one gets no answer at all.
        env = RemoteGoalEnv(server.address, TOKEN, "dot-reacher-easy", {}, 0)
        first, _ = env.reset()
        assert env.step(np.zeros(2))[4]["goal_reached"] in (True, False)
        env.close()
        served = server.requests
        with pytest.raises(wire.TransportError, match="did not answer"):
            RemoteGoalEnv(server.address, "a-wrong-token-0123", "dot-reacher-easy", {}, 0,
                          call_timeout=0.5)
        assert server.requests == served  # (it never got past the connection's handshake)
        assert first.shape == (4,)
    finally:
        stop.set()
        thread.join()
        server._socket.close()


def test_a_diverging_learner_exits_1_naming_the_step_and_keeps_its_checkpoint(tmp_path):
    """`mintime learner` ends a non-finite loss as every mode does (exit 1, one line, the last
    good checkpoint kept). An absurd critic step size in the robot's hello (as the sweep's
    failure test uses) passes the config's checks and diverges within a few updates."""
    import mintime
    from mintime.config import TrainConfig
    from mintime.remote import RobotEndpoint
    from mintime.remote.payloads import robot_hello, transition_arrays

    address = f"tcp://127.0.0.1:{free_port()}"
    learner_dir = tmp_path / "learner"
    serve = spawn("learner", "--listen", address, "--token", TOKEN, "--run-dir",
                  str(learner_dir), "--checkpoint-every", "50", "--quiet")
    config = TrainConfig(env="dot-reacher-easy", sac=SACConfig(hidden=(16, 16), critic_lr=1e30),
                         warmup=100, batch_size=32, threads=1)
    env = mintime.make("dot-reacher-easy", time_limit=20)
    rng = np.random.default_rng(0)
    robot = RobotEndpoint.connect(address, TOKEN,
                                  hello=robot_hello(config, env.observation_space,
                                                    env.action_space))

    def send(n: int) -> None:
        for _ in range(n):
            obs, next_obs = rng.standard_normal((2, 4)).astype(np.float32)
            robot.send(transition_arrays(obs, rng.uniform(-1, 1, 2), -1.0, next_obs, False))

    try:
        send(60)  # a good checkpoint first (no update yet: the warm-up is 100)
        wait_for(lambda: robot.poll(0.01) is None and persisted(learner_dir) >= 50,
                 what="the learner's first checkpoint")
        good = sorted(p.name for p in (learner_dir / "checkpoints").glob("step_*.pt"))
        send(100)
        wait_for(lambda: robot.poll(0.01) is None and serve.poll() is not None,
                 what="the learner to stop")
    except BaseException:
        serve.kill()  # a failed wait leaves no learner behind
        raise
    finally:
        robot.close()
        env.close()
    status, err = finish(serve)
    assert status == 1, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "non-finite" in lines[0] and "checkpoint" in lines[0], err
    assert "at step" in lines[0] and "Traceback" not in err
    kept = {p.name for p in (learner_dir / "checkpoints").glob("step_*.pt")}
    assert good and set(good) <= kept
    assert not (learner_dir / "summary.json").exists()
