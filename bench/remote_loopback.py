"""mintime.remote on loopback: transition latency and throughput, policy delivery time.

    python bench/remote_loopback.py [--n 5000]

Both endpoints run in this one process, polled in turn, so the numbers include both sides'
Python work (encode, HMAC, decode) on one core, which is the honest cost per message. Latency
is from `RobotEndpoint.send` to the robot handling the learner's ack.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from mintime.remote import LearnerEndpoint, RobotEndpoint

TOKEN = "bench-token-0123456789"


def proprio(seq: int) -> dict[str, np.ndarray]:  # reacher: 6-d obs, 2-d action
    return {"obs": np.zeros(6, np.float32), "action": np.zeros(2, np.float32),
            "reward": np.float32(-1), "next_obs": np.zeros(6, np.float32),
            "terminated": np.bool_(False), "seq": np.int64(seq)}


def pixels(seq: int) -> dict[str, np.ndarray]:  # 3 stacked 84x84 RGB frames, uint8
    return {"obs": np.zeros((9, 84, 84), np.uint8), "next_obs": np.zeros((9, 84, 84), np.uint8),
            "action": np.zeros(2, np.float32), "reward": np.float32(-1),
            "terminated": np.bool_(False), "seq": np.int64(seq)}


def latency(make, n: int) -> tuple[float, float]:
    with LearnerEndpoint.bind("tcp://127.0.0.1:*", TOKEN) as learner, \
            RobotEndpoint.connect(learner.address, TOKEN) as robot:
        while not robot.learner_alive():
            robot.poll(0.01)
            learner.poll(0.01)
        times = []
        for seq in range(n):
            t0 = time.perf_counter()
            robot.send(make(seq))
            while robot.transitions_acknowledged <= seq:
                learner.poll(0.001)
                robot.poll(0.0)
            times.append(time.perf_counter() - t0)
        return float(np.percentile(times, 50)) * 1e3, float(np.percentile(times, 99)) * 1e3


def throughput(make, n: int) -> float:
    with LearnerEndpoint.bind("tcp://127.0.0.1:*", TOKEN) as learner, \
            RobotEndpoint.connect(learner.address, TOKEN) as robot:
        while not robot.learner_alive():
            robot.poll(0.01)
            learner.poll(0.01)
        t0 = time.perf_counter()
        for seq in range(n):
            robot.send(make(seq))
            learner.poll(0)
            robot.poll(0)
        while robot.transitions_acknowledged < n:
            learner.poll(0.001)
            robot.poll(0)
        return n / (time.perf_counter() - t0)


def policy_delivery(n_params: int, rounds: int = 10) -> float:
    with LearnerEndpoint.bind("tcp://127.0.0.1:*", TOKEN) as learner, \
            RobotEndpoint.connect(learner.address, TOKEN) as robot:
        while not robot.learner_alive():
            robot.poll(0.01)
            learner.poll(0.01)
        weights = {"w": np.zeros(n_params, np.float32)}
        times = []
        for version in range(1, rounds + 1):
            t0 = time.perf_counter()
            learner.publish_policy(version, weights)
            while robot.poll(0.001) is None:
                learner.poll(0)
            times.append(time.perf_counter() - t0)
        return float(np.median(times)) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--n", type=int, default=5000)
    n = parser.parse_args().n
    print("| what | result |\n|---|---|")
    for name, make, k in (("proprio", proprio, n), ("pixels 9x84x84 x2", pixels, n // 5)):
        p50, p99 = latency(make, k // 5)
        print(f"| {name}: send -> ack latency | p50 {p50:.2f} ms, p99 {p99:.2f} ms |")
        print(f"| {name}: streaming | {throughput(make, k):,.0f} transitions/s |")
    for label, params in (("SAC actor, 256x256 (~70K params)", 70_000),
                          ("pixel actor (~1.5M params)", 1_500_000)):
        print(f"| policy {label}: publish -> picked up | {policy_delivery(params):.1f} ms |")


if __name__ == "__main__":
    main()
