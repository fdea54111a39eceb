"""Pixel SAC updates/s: mintime's PixelSAC against a straightforward implementation, same run.

    python bench/pixel_sac.py [--image 100x100] [--batch 256] [--updates 40] [--rounds 4]
                              [--threads N] [--devices cpu,cuda] [--compile] [--json PATH]

Both sides are Appendix A.2's network (4 convs of 32 channels, 3x3, strides 2, 2, 2, 1, ReLU,
spatial softmax, proprioception, MLPs [512, 512] for the actor and the twin critics) with the
settings of Appendix A.1 (Adam 3e-4, batch 256, gamma 0.99, tau 0.005, initial temperature 0.1,
target entropy -|A|), random crops of ``crop_pad`` = 4 pixels (100x100 renders -> 92x92 crops),
fed by the same :class:`PixelReplayBuffer` (its sampling is inside the timed call for both):

* ``straightforward``: :class:`NaivePixelSAC` below, written the obvious way (as SAC-AE / CURL
  style code reads): NCHW tensors, images cropped one by one and scaled by 1/255, four encoder
  passes per update (online on s' for the next action, target on s' for the target Q, online
  on s for the critic loss, online on s again, detached, for the actor loss), the actor loss
  backpropagated through the critics' weights too, per-tensor Adam, a Python-loop Polyak
  update.
* ``mintime (NCHW)``: :class:`PixelSAC` with ``channels_last=False``: isolates what the fewer
  passes (three: the actor reuses the critic's features of s) and the rest give.
* ``mintime``: :class:`PixelSAC` as shipped (channels-last).
* ``mintime (compiled)``: with ``--compile`` (the encoder passes under ``torch.compile``).

Rounds alternate between the implementations so background load hits all alike; the best
round of each counts. "vs straightforward" is the ratio of updates/s. Real-time learning on a
robot at 25 Hz with one update every 2 steps (Appendix A.1) needs 12.5 updates/s: the last
column says whether each one keeps up.

``conv GFLOP`` is the convolutions' multiply-add count x 2 per update, counted analytically
(:func:`conv_flops`): forward ``F`` per pass; the backward of the critic loss costs the weight
gradients of all layers plus the input gradients of all but the first (the image needs none).
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from mintime.agents.configs import PixelSACConfig
from mintime.agents.encoder import conv_output_hw
from mintime.agents.pixel_sac import PixelSAC
from mintime.replay import PixelReplayBuffer
from mintime.runtime import configure_torch

PAD, CHANNELS, STRIDES, HIDDEN = 4, 32, (2, 2, 2, 1), (512, 512)
FILL = 2_000  # transitions in the replay buffer
EPISODE = 50  # steps per episode of the synthetic data


# ---------------------------------------------------------------------------- FLOP count
def conv_flops(image_hw: tuple[int, int], frames: int = 3, batch: int = 256) -> dict[str, float]:
    """Convolution FLOPs of one update: ``{"forward": F, "backward": B, "ours": 3F + B,
    "naive": 4F + B}`` (multiply-adds x 2; the MLPs are ~1 GFLOP and left out)."""
    h, w = image_hw[0] - 2 * PAD, image_hw[1] - 2 * PAD
    c_in, fwd, d_input = 3 * frames, [], []
    for i, s in enumerate(STRIDES):
        h, w = conv_output_hw((h, w), [s], 3, 0)
        f = 2 * batch * h * w * CHANNELS * c_in * 9
        fwd.append(f)
        d_input.append(0 if i == 0 else f)
        c_in = CHANNELS
    forward, backward = sum(fwd), sum(fwd) + sum(d_input)
    return {"forward": forward, "backward": backward, "ours": 3 * forward + backward,
            "naive": 4 * forward + backward, "two": 2 * forward + backward}


# ---------------------------------------------------------------------------- straightforward
class NaiveEncoder(nn.Module):
    def __init__(self, in_channels: int, crop_hw: tuple[int, int]) -> None:
        super().__init__()
        layers, c = [], in_channels
        for s in STRIDES:
            layers += [nn.Conv2d(c, CHANNELS, 3, stride=s), nn.ReLU()]
            c = CHANNELS
        self.convs = nn.Sequential(*layers)
        h, w = conv_output_hw(crop_hw, STRIDES, 3, 0)
        ys, xs = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w),
                                indexing="ij")
        self.register_buffer("pos_x", xs.reshape(-1))
        self.register_buffer("pos_y", ys.reshape(-1))
        self.feature_dim = 2 * CHANNELS

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.convs(x).flatten(2)  # (B, C, h*w)
        attention = F.softmax(h, dim=-1)
        x_key = (attention * self.pos_x).sum(-1)
        y_key = (attention * self.pos_y).sum(-1)
        return torch.stack((x_key, y_key), dim=-1).flatten(1)


def mlp(n_in: int, n_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(n_in, HIDDEN[0]), nn.ReLU(), nn.Linear(HIDDEN[0], HIDDEN[1]),
                         nn.ReLU(), nn.Linear(HIDDEN[1], n_out))


class NaiveActor(nn.Module):
    def __init__(self, state_dim: int, act_dim: int) -> None:
        super().__init__()
        self.net = mlp(state_dim, 2 * act_dim)

    def forward(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mean, log_std = self.net(state).chunk(2, dim=-1)
        log_std = log_std.clamp(-20, 2)
        u = mean + log_std.exp() * torch.randn_like(mean)
        a = torch.tanh(u)
        logp = (torch.distributions.Normal(mean, log_std.exp()).log_prob(u)
                - torch.log(1 - a.pow(2) + 1e-6)).sum(-1)
        return a, logp


class NaiveCritic(nn.Module):
    def __init__(self, state_dim: int, act_dim: int) -> None:
        super().__init__()
        self.q1, self.q2 = mlp(state_dim + act_dim, 1), mlp(state_dim + act_dim, 1)

    def forward(self, state: torch.Tensor, action: torch.Tensor):
        x = torch.cat([state, action], dim=-1)
        return self.q1(x).squeeze(-1), self.q2(x).squeeze(-1)


class NaivePixelSAC:
    """SAC + encoder the straightforward way (see the module docstring)."""

    def __init__(self, pixel_shape, proprio_dim: int, act_dim: int, device) -> None:
        self.device = torch.device(device)
        self.crop_hw = (pixel_shape[1] - 2 * PAD, pixel_shape[2] - 2 * PAD)
        self.encoder = NaiveEncoder(pixel_shape[0], self.crop_hw).to(self.device)
        state_dim = self.encoder.feature_dim + proprio_dim
        self.critic = NaiveCritic(state_dim, act_dim).to(self.device)
        self.actor = NaiveActor(state_dim, act_dim).to(self.device)
        self.target_encoder = copy.deepcopy(self.encoder)
        self.target_critic = copy.deepcopy(self.critic)
        self.log_alpha = torch.tensor(math.log(0.1), device=self.device, requires_grad=True)
        self.target_entropy = -act_dim
        self.critic_opt = torch.optim.Adam(
            [*self.encoder.parameters(), *self.critic.parameters()], lr=3e-4, foreach=False)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=3e-4, foreach=False)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=3e-4, foreach=False)

    def random_crop(self, pixels: torch.Tensor) -> torch.Tensor:
        h, w = self.crop_hw
        crops = []
        for img in pixels:
            y = np.random.randint(0, img.shape[1] - h + 1)
            x = np.random.randint(0, img.shape[2] - w + 1)
            crops.append(img[:, y:y + h, x:x + w])
        return torch.stack(crops).float() / 255.0

    def state(self, encoder: nn.Module, images: torch.Tensor, obs) -> torch.Tensor:
        return torch.cat([encoder(images), obs["proprio"]], dim=-1)

    def update(self, batch) -> dict[str, torch.Tensor]:
        obs, action, reward, next_obs, terminated = batch
        images = self.random_crop(obs["pixels"])
        next_images = self.random_crop(next_obs["pixels"])
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_a, next_logp = self.actor(self.state(self.encoder, next_images, next_obs))
            tq1, tq2 = self.target_critic(
                self.state(self.target_encoder, next_images, next_obs), next_a)
            y = reward + 0.99 * (1 - terminated) * (torch.min(tq1, tq2) - alpha * next_logp)
        q1, q2 = self.critic(self.state(self.encoder, images, obs), action)
        critic_loss = 0.5 * (F.mse_loss(q1, y) + F.mse_loss(q2, y))
        self.critic_opt.zero_grad()
        critic_loss.backward()
        self.critic_opt.step()

        state = self.state(self.encoder, images, obs).detach()  # no actor grad to the encoder
        a, logp = self.actor(state)
        q1, q2 = self.critic(state, a)
        actor_loss = (alpha * logp - torch.min(q1, q2)).mean()
        self.actor_opt.zero_grad()
        actor_loss.backward()
        self.actor_opt.step()

        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        self.alpha_opt.zero_grad()
        alpha_loss.backward()
        self.alpha_opt.step()

        with torch.no_grad():
            for net, target in ((self.encoder, self.target_encoder),
                                (self.critic, self.target_critic)):
                for p, tp in zip(net.parameters(), target.parameters(), strict=True):
                    tp.data.mul_(0.995).add_(0.005 * p.data)
        return {"critic_loss": critic_loss.detach(), "actor_loss": actor_loss.detach()}


# ---------------------------------------------------------------------------- data
def filled_buffer(pixel_shape, proprio_dim: int, act_dim: int, device, seed: int = 0):
    """A PixelReplayBuffer with FILL transitions of random frames, frame-stacked as the visual
    envs do (episodes of EPISODE steps)."""
    import gymnasium as gym

    space = gym.spaces.Dict({
        "pixels": gym.spaces.Box(0, 255, pixel_shape, np.uint8),
        "proprio": gym.spaces.Box(-np.inf, np.inf, (proprio_dim,), np.float32),
    })
    buffer = PixelReplayBuffer(FILL, space, gym.spaces.Box(-1, 1, (act_dim,), np.float32),
                               seed=seed, device=device)
    rng = np.random.default_rng(seed)
    frame_shape = (3, *pixel_shape[1:])
    k = pixel_shape[0] // 3

    def frame():
        return rng.integers(0, 256, frame_shape, dtype=np.uint8)

    def obs(frames):
        return {"pixels": np.concatenate(frames), "proprio": rng.standard_normal(
            proprio_dim).astype(np.float32)}

    frames = [frame()] * k
    current = obs(frames)
    for t in range(FILL):
        frames = [*frames[1:], frame()]
        nxt = obs(frames)
        done = (t + 1) % EPISODE == 0
        buffer.add(current, rng.uniform(-1, 1, act_dim), -1.0, nxt, False)
        if done:
            frames = [frame()] * k
            current = obs(frames)
        else:
            current = nxt
    return buffer


# ---------------------------------------------------------------------------- timing
def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def bench_device(device: torch.device, args) -> list[dict[str, Any]]:
    pixel_shape = (9, *args.image)
    buffer = filled_buffer(pixel_shape, args.proprio, args.act, device)
    def ours(**kw) -> PixelSAC:
        return PixelSAC(pixel_shape, args.proprio, args.act, PixelSACConfig(**kw), device=device)

    impls: dict[str, Any] = {
        "straightforward": NaivePixelSAC(pixel_shape, args.proprio, args.act, device),
        "mintime (NCHW)": ours(channels_last=False),
        "mintime": ours(),
        "mintime, a' from target": ours(next_action_encoder="target"),
    }
    if args.ablation:
        plain = ours()
        plain.encoder.fused = plain.target_encoder.fused = False
        impls["mintime, unfused ReLU"] = plain
    if args.compile:
        impls["mintime (compiled)"] = ours(compile=True)
    first = {}
    for name, agent in impls.items():  # warm-up (and compile)
        sync(device)
        start = time.perf_counter()
        agent.update(buffer.sample(args.batch))
        sync(device)
        first[name] = time.perf_counter() - start
        for _ in range(args.warmup):
            agent.update(buffer.sample(args.batch))
        sync(device)

    # Sampling alone (it is inside the timed update calls below).
    start = time.perf_counter()
    for _ in range(5):
        buffer.sample(args.batch)
    sync(device)
    sample_s = (time.perf_counter() - start) / 5

    per_round = max(1, args.updates // args.rounds)
    times: dict[str, list[float]] = {name: [] for name in impls}
    for _ in range(args.rounds):
        for name, agent in impls.items():
            sync(device)
            start = time.perf_counter()
            for _ in range(per_round):
                agent.update(buffer.sample(args.batch))
            sync(device)
            times[name].append((time.perf_counter() - start) / per_round)

    flops = conv_flops(args.image, batch=args.batch)
    base = 1.0 / min(times["straightforward"])
    rows = []
    for name, t in times.items():
        best = min(t)
        passes = {"straightforward": "naive", "mintime, a' from target": "two"}
        gflop = flops[passes.get(name, "ours")] / 1e9
        rows.append({
            "device": device_name(device), "implementation": name, "updates_per_s": 1 / best,
            "ms_per_update": 1e3 * best, "median_ms": 1e3 * statistics.median(t),
            "vs_straightforward": (1 / best) / base, "conv_gflop": gflop,
            "first_update_s": first[name], "realtime": 1 / best >= 12.5,
            "sample_ms": 1e3 * sample_s,
        })
    # act() latency on one observation (the loop calls it every env step).
    agent = impls["mintime"]
    o = {"pixels": np.zeros(pixel_shape, np.uint8), "proprio": np.zeros(args.proprio, np.float32)}
    for _ in range(20):
        agent.act(o)
    start = time.perf_counter()
    for _ in range(100):
        agent.act(o)
    next(r for r in rows if r["implementation"] == "mintime")["act_ms"] = (
        1e3 * (time.perf_counter() - start) / 100
    )
    return rows


def device_name(device: torch.device) -> str:
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    return f"cpu ({torch.get_num_threads()} threads)"


def print_table(rows: list[dict[str, Any]], args) -> None:
    print(f"\nimage {args.image[0]}x{args.image[1]} (crop {args.image[0] - 2 * PAD}x"
          f"{args.image[1] - 2 * PAD}), 3 stacked RGB frames, batch {args.batch}, best of "
          f"{args.rounds} rounds of {max(1, args.updates // args.rounds)} updates")
    header = (f"| {'device':<24} | {'implementation':<24} | updates/s | ms/update | "
              f"vs straightforward | conv GFLOP | >= 12.5/s |")
    print(header)
    print("|" + "|".join("-" * (len(c)) for c in header.split("|")[1:-1]) + "|")
    for r in rows:
        print(f"| {r['device']:<24} | {r['implementation']:<24} | {r['updates_per_s']:9.2f} | "
              f"{r['ms_per_update']:9.1f} | {r['vs_straightforward']:17.2f}x | "
              f"{r['conv_gflop']:10.1f} | {'yes' if r['realtime'] else 'no':>9} |")
    for r in rows:
        if "act_ms" in r:
            print(f"{r['device']}: act() on one observation {r['act_ms']:.2f} ms; "
                  f"buffer.sample({args.batch}) {r['sample_ms']:.1f} ms (inside the timed "
                  f"updates); first updates (s): "
                  + ", ".join(f"{x['implementation']} {x['first_update_s']:.2f}"
                              for x in rows if x["device"] == r["device"]))
    need = 12.5
    for r in rows:
        if r["implementation"] == "mintime":
            verdict = "keeps up with" if r["realtime"] else "falls short of"
            print(f"{r['device']}: mintime {r['updates_per_s']:.1f} updates/s {verdict} the "
                  f"{need} updates/s real-time need (25 Hz, one update every 2 steps): "
                  f"{r['updates_per_s'] / need:.2f}x")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--image", default="100x100", help="rendered H x W (reacher default 100x100)")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--updates", type=int, default=40, help="timed updates per implementation")
    p.add_argument("--rounds", type=int, default=4)
    p.add_argument("--warmup", type=int, default=3, help="untimed updates after the first")
    p.add_argument("--proprio", type=int, default=2, help="reacher: 2 joint velocities")
    p.add_argument("--act", type=int, default=2)
    p.add_argument("--threads", type=int, default=None, help="torch threads on CPU")
    p.add_argument("--devices", default=None,
                   help="comma-separated (default: cpu, and cuda when available)")
    p.add_argument("--compile", action="store_true", help="also time PixelSAC(compile=True)")
    p.add_argument("--ablation", action="store_true",
                   help="also time PixelSAC with the plain (unfused) conv + ReLU")
    p.add_argument("--json", type=Path, default=None)
    args = p.parse_args()
    configure_torch(args.threads or None)  # first thing, so intra-op threads inherit it
    args.image = tuple(int(x) for x in args.image.lower().split("x"))
    if len(args.image) != 2:
        p.error("--image must be HxW")
    devices = (args.devices.split(",") if args.devices
               else ["cpu"] + (["cuda"] if torch.cuda.is_available() else []))
    np.random.seed(0)
    torch.manual_seed(0)
    print(f"torch {torch.__version__}, {os.cpu_count()} CPUs, torch threads "
          f"{torch.get_num_threads()}")
    rows = []
    for d in devices:
        rows += bench_device(torch.device(d), args)
    print_table(rows, args)
    if args.json:
        args.json.write_text(json.dumps({"args": {k: v for k, v in vars(args).items()
                                                  if k != "json"}, "rows": rows}, indent=2,
                                        default=str))


if __name__ == "__main__":
    main()
