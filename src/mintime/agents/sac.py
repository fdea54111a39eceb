"""Soft Actor-Critic (Haarnoja et al., 2018) for continuous actions in [-1, 1].

Read top to bottom: config -> networks -> squashed-Gaussian sampling -> the agent, whose
:meth:`SAC.update` is one gradient step in the order critic, actor, temperature, target networks.

What the paper fixes (Appendix A.1/A.2) and this file implements:

* squashed Gaussian policy ``a = tanh(mu(s) + sigma(s) * eps)``, ``eps ~ N(0, I)``;
* twin Q critics with Polyak-averaged target networks, automatic temperature with target entropy
  ``-|A|`` starting at 0.1;
* MLPs [512, 512] with ReLU, Adam(3e-4, betas (0.9, 0.999)) for actor, critics and temperature.

And what it adds on purpose:

* The actor's output layer starts at zero (weights and bias) and ``log_std`` is the raw head
  output (clamped), so the initial policy is exactly ``tanh(N(0, I))`` whatever the observation.
  The paper's initial-policy target-hit diagnostic depends on knowing the initial policy.
* Speed (this agent is benchmarked against Stable-Baselines3, see ``bench/sac_updates.py``): the
  two critics are one batched matrix product (weights stacked as ``(2, in, out)``), the actor
  loss goes through *detached* critic weights so no critic weight gradient is ever computed for
  it, the optimizers and the Polyak update are multi-tensor (foreach) kernels, and nothing in the
  hot path leaves torch (no ``.item()``, no NumPy).
* Determinism: network init and every random draw come from generators seeded from ``seed``;
  nothing touches torch's global RNG, and the generators' states are in :meth:`SAC.state_dict`.
"""

from __future__ import annotations

import copy
import itertools
import math
import numbers
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

if TYPE_CHECKING:
    from mintime.replay import Batch

# Range of log(sigma). Only the clamp's value at 0 matters for the initial policy: the raw head
# output IS log(sigma), so a zero head gives sigma = exp(0) = 1 exactly (a tanh-rescaled range
# like CleanRL's [-5, 2] would give sigma = exp(-1.5) at 0 and break tanh(N(0, I))).
LOG_STD_MIN = -20.0
LOG_STD_MAX = 2.0
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)

Layers = Sequence[tuple[torch.Tensor, torch.Tensor]]


@dataclass
class SACConfig:
    """Hyper-parameters of :class:`SAC`.

    Defaults are the paper's (Appendix A.1, "Choice of Hyper-parameters"); tau and the target
    entropy are SAC's usual values, which the paper does not list.
    """

    hidden: tuple[int, ...] = (512, 512)
    actor_lr: float = 3e-4
    critic_lr: float = 3e-4
    alpha_lr: float = 3e-4
    betas: tuple[float, float] = (0.9, 0.999)
    gamma: float = 0.99
    tau: float = 0.005
    init_temperature: float = 0.1
    target_entropy: float | None = None  # None -> -act_dim
    compile: bool = False  # torch.compile the update (off by default; see SAC docstring)

    def __post_init__(self) -> None:
        # Accept lists (a config read back from YAML) but keep the dataclass hashable/comparable.
        self.hidden = tuple(self.hidden)
        self.betas = tuple(self.betas)  # type: ignore[assignment]
        problems = []
        ints = all(isinstance(h, numbers.Integral) and not isinstance(h, bool) for h in self.hidden)
        if not self.hidden or not ints or any(h <= 0 for h in self.hidden):
            problems.append(f"hidden must be a non-empty list of positive ints, got {self.hidden}")
        else:
            self.hidden = tuple(int(h) for h in self.hidden)
        for name in ("actor_lr", "critic_lr", "alpha_lr"):
            if not getattr(self, name) > 0:  # `not >` also rejects NaN
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        if len(self.betas) != 2 or not all(0 <= b < 1 for b in self.betas):
            problems.append(f"betas must be two numbers in [0, 1), got {self.betas}")
        if not 0 < self.gamma <= 1:
            problems.append(f"gamma must be in (0, 1], got {self.gamma}")
        if not 0 < self.tau <= 1:
            problems.append(f"tau must be in (0, 1], got {self.tau}")
        if not self.init_temperature > 0:
            problems.append(f"init_temperature must be > 0, got {self.init_temperature}")
        if self.target_entropy is not None and not math.isfinite(self.target_entropy):
            problems.append(f"target_entropy must be finite or None, got {self.target_entropy}")
        if problems:
            raise ValueError("invalid SACConfig: " + "; ".join(problems))


# ------------------------------------------------------------------------------------- networks
def _init_uniform_(t: torch.Tensor, fan_in: int, gen: torch.Generator) -> None:
    """PyTorch's nn.Linear default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), from ``gen``."""
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        t.uniform_(-bound, bound, generator=gen)


class Actor(nn.Module):
    """MLP ``obs -> (mean, log_std)`` of the pre-tanh Gaussian.

    Weights are stored ``(in, out)`` and applied with ``addmm`` (no transposes). The last layer
    is zero-initialised: see the module docstring.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], gen: torch.Generator):
        super().__init__()
        sizes = [obs_dim, *hidden, 2 * act_dim]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for i, (n_in, n_out) in enumerate(itertools.pairwise(sizes)):
            w, b = torch.empty(n_in, n_out), torch.empty(n_out)
            if i < len(sizes) - 2:
                _init_uniform_(w, n_in, gen)
                _init_uniform_(b, n_in, gen)
            else:  # output layer: exactly zero -> mean 0, log_std 0 for every observation
                w.zero_()
                b.zero_()
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
        self.act_dim = act_dim

    def layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return list(zip(self.weights, self.biases, strict=True))

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return actor_forward(self.layers(), obs)


def actor_forward(layers: Layers, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``(mean, log_std)``, each ``(B, act_dim)``, for a batch of observations."""
    h = obs
    for w, b in layers[:-1]:
        # In-place ReLU is safe: addmm's backward does not need its own output.
        h = torch.addmm(b, h, w).relu_()
    w, b = layers[-1]
    mean, log_std = torch.addmm(b, h, w).chunk(2, dim=-1)
    # clamp(0) == 0: a zero head means sigma == 1 (see LOG_STD_MIN). Outside the range the
    # gradient is zero, as in SB3; the range is wide enough that learning never parks there.
    return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class TwinQ(nn.Module):
    """Two Q networks ``(obs, act) -> Q`` evaluated as ONE batched matrix product per layer.

    Layer ``l`` holds ``weight_l`` of shape ``(2, in, out)`` and ``bias_l`` of shape
    ``(2, 1, out)``; ``torch.baddbmm`` applies both critics at once. Each critic's init is the
    nn.Linear default, independently drawn.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], gen: torch.Generator):
        super().__init__()
        sizes = [obs_dim + act_dim, *hidden, 1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in itertools.pairwise(sizes):
            w, b = torch.empty(2, n_in, n_out), torch.empty(2, 1, n_out)
            _init_uniform_(w, n_in, gen)
            _init_uniform_(b, n_in, gen)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return list(zip(self.weights, self.biases, strict=True))

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return twin_q_forward(self.layers(), obs, act)


def twin_q_forward(layers: Layers, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Q values of both critics, shape ``(2, B)``; ``layers`` may be detached aliases."""
    x = torch.cat((obs, act), dim=-1)
    w, b = layers[0]
    # Both critics see the same input: broadcast it over the critic dimension (no copy).
    h = torch.baddbmm(b, x.expand(2, *x.shape), w).relu_()
    for w, b in layers[1:-1]:
        h = torch.baddbmm(b, h, w).relu_()
    w, b = layers[-1]
    return torch.baddbmm(b, h, w).squeeze(-1)


# ---------------------------------------------------------------------- squashed Gaussian
def squashed_sample(
    mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised ``a = tanh(mean + std * eps)`` and its log-density ``log pi(a|s)``, (B,).

    ``log N(u; mean, std)`` is written with ``eps`` itself instead of ``(u - mean) / std``:
    identical as a function of the parameters (so identical gradients), cheaper, and exact.

    The tanh change of variables, ``log(1 - tanh(u)^2)``, is computed as
    ``2 * (log 2 - u - softplus(-2u))``: the naive form is ``log(0) = -inf`` once ``|u|`` is
    above ~9 in float32, which poisons the critic target and the temperature.
    """
    u = mean + log_std.exp() * eps
    log_det = 2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))
    logp = (-0.5 * eps.square() - log_std - _HALF_LOG_2PI - log_det).sum(-1)
    return u.tanh(), logp


# ------------------------------------------------------------------------------------- agent
def _seeds(seed: int, n: int) -> list[int]:
    """``n`` independent 63-bit seeds derived from one user seed."""
    return [int(s) >> 1 for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint64)]


class SAC:
    """Soft Actor-Critic agent: ``act``, ``update``, and state for resume and snapshots.

    Args:
        obs_dim, act_dim: flat observation and action sizes. Actions are in [-1, 1]; rescaling
            to the env's bounds is the env wrapper's job.
        config: hyper-parameters (:class:`SACConfig`).
        seed: drives network init (on CPU, so the initial weights are the same on any device)
            and two private ``torch.Generator`` streams, one for ``update`` and one for ``act``:
            acting more or less often never changes what the updates draw.
        device: where networks, batches and generators live. Batches must already be there.

    Pitfalls:
        * Determinism: same seed + same batches + same torch thread count -> bit-identical
          parameters on CPU. A different ``torch.set_num_threads`` may change the low bits (BLAS
          splits sums differently).
        * ``update`` returns detached 0-d tensors; calling ``.item()`` on them forces a sync (on
          GPU), so convert only when logging.
        * The actor loss uses detached *aliases* of the critic weights (``_critic_frozen``). They
          share storage with the live critic, so in-place updates (optimizer steps,
          ``load_state_dict``) are seen; never replace the critic's ``Parameter`` objects.
        * ``config.compile=True`` compiles the loss computations with ``torch.compile`` on the
          first update (tens of seconds on a small CPU). It needs a working C++ compiler on CPU.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: SACConfig | None = None,
        seed: int = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if obs_dim <= 0 or act_dim <= 0:
            raise ValueError(f"obs_dim and act_dim must be positive, got {obs_dim}, {act_dim}")
        self.config = config = config if config is not None else SACConfig()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.device = torch.device(device)
        self.seed = int(seed)
        init_seed, update_seed, act_seed = _seeds(self.seed, 3)

        # Networks are initialised on CPU from a private generator: no global RNG involved.
        init_gen = torch.Generator().manual_seed(init_seed)
        self.actor = Actor(obs_dim, act_dim, config.hidden, init_gen).to(self.device)
        self.critic = TwinQ(obs_dim, act_dim, config.hidden, init_gen).to(self.device)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(
            torch.tensor(math.log(config.init_temperature), device=self.device)
        )
        self.target_entropy = float(
            -act_dim if config.target_entropy is None else config.target_entropy
        )

        self._update_gen = torch.Generator(self.device).manual_seed(update_seed)
        self._act_gen = torch.Generator(self.device).manual_seed(act_seed)

        # foreach=True: one multi-tensor kernel per Adam op instead of a Python loop over params.
        # (fused=True exists on CPU too; bench/sac_updates.py measured it, see docs/sac.md.)
        adam = dict(betas=config.betas, fused=True)
        self.actor_opt = torch.optim.Adam(self.actor.parameters(), lr=config.actor_lr, **adam)
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=config.critic_lr, **adam)
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=config.alpha_lr, **adam)

        # Hot-path views, built once.
        self._actor_layers = self.actor.layers()
        self._critic_layers = self.critic.layers()
        self._target_layers = self.target_critic.layers()
        # Detached aliases of the critic weights for the actor step: the actor loss
        # backpropagates into the action only, so no critic weight gradient is computed (SB3
        # computes them and throws them away) and critic .grad is left untouched.
        self._critic_frozen = [(w.detach(), b.detach()) for w, b in self._critic_layers]
        self._online_params = list(self.critic.parameters())
        self._target_params = list(self.target_critic.parameters())

        self._losses: Callable[..., Any] = self._compute_losses
        if config.compile:
            self._losses = torch.compile(self._compute_losses, dynamic=False)

    # --------------------------------------------------------------------------- acting
    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) in [-1, 1] as float32 NumPy: ``(act_dim,)`` for one obs, else ``(B, act_dim)``.

        ``deterministic=True`` gives ``tanh(mean)`` (evaluation); otherwise a sample from the
        agent's act generator (exploration).
        """
        x = torch.from_numpy(np.asarray(obs, dtype=np.float32))  # no copy for float32 input
        single = x.ndim == 1
        if single:
            x = x.unsqueeze(0)
        if self.device.type != "cpu":
            x = x.to(self.device, non_blocking=True)
        mean, log_std = actor_forward(self._actor_layers, x)
        if deterministic:
            a = mean.tanh_()
        else:
            eps = torch.randn(mean.shape, generator=self._act_gen, device=self.device)
            a = eps.mul_(log_std.exp_()).add_(mean).tanh_()
        out = a.cpu().numpy()
        return out[0] if single else out

    # --------------------------------------------------------------------------- learning
    def _critic_target_y(
        self,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        alpha: torch.Tensor,
        eps: torch.Tensor,
    ) -> torch.Tensor:
        """``y = r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * logp(a'|s'))``.

        ``terminated`` (not ``done``): a time-limit transition bootstraps.
        """
        mean, log_std = actor_forward(self._actor_layers, next_obs)
        next_a, next_logp = squashed_sample(mean, log_std, eps)
        q_next = twin_q_forward(self._target_layers, next_obs, next_a).amin(0)
        soft_v = q_next - alpha * next_logp
        return reward + self.config.gamma * (1.0 - terminated) * soft_v

    @torch.no_grad()
    def critic_target(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """The critic regression target ``y`` for ``batch``, shape ``(B,)`` (for tests/diagnosis).

        Draws ``a' ~ pi(.|s')`` from ``generator`` (default: a fresh one seeded 0), so calling
        it never shifts the agent's own random stream.
        """
        gen = generator if generator is not None else torch.Generator(self.device).manual_seed(0)
        eps = torch.randn(
            (batch.next_obs.shape[0], self.act_dim), generator=gen, device=self.device
        )
        alpha = self.log_alpha.detach().exp()
        return self._critic_target_y(batch.reward, batch.next_obs, batch.terminated, alpha, eps)

    def _compute_losses(
        self,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        eps_next: torch.Tensor,
        eps: torch.Tensor,
    ) -> tuple[torch.Tensor, ...]:
        """The critic loss and the policy sample (graphs only; no optimizer steps)."""
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            y = self._critic_target_y(reward, next_obs, terminated, alpha, eps_next)
        q = twin_q_forward(self._critic_layers, obs, action)  # (2, B)
        # 0.5 * (MSE_1 + MSE_2), as SB3; Adam makes the overall scale irrelevant anyway.
        critic_loss = 0.5 * (q - y).square().mean(-1).sum()
        # The actor's output on `obs` does not depend on the critic step, so it is computed
        # here once and reused by the actor and temperature losses below.
        mean, log_std = actor_forward(self._actor_layers, obs)
        a_pi, logp_pi = squashed_sample(mean, log_std, eps)
        return critic_loss, a_pi, logp_pi, alpha, q.detach().mean()

    def _actor_loss(
        self, obs: torch.Tensor, a_pi: torch.Tensor, logp_pi: torch.Tensor, alpha: torch.Tensor
    ) -> torch.Tensor:
        # Through the *updated* critics (as SB3 and CleanRL) but via detached weight aliases:
        # the gradient reaches the actor through a_pi only.
        q_pi = twin_q_forward(self._critic_frozen, obs, a_pi).amin(0)
        return (alpha * logp_pi - q_pi).mean()

    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One SAC gradient step: critics, actor, temperature, then the target critics.

        Returns detached 0-d tensors: ``critic_loss, actor_loss, alpha_loss, alpha`` (the value
        used in this step's losses, i.e. before the temperature step), ``entropy`` (minus the
        mean log-prob of the policy's actions on ``batch.obs``) and ``q_mean`` (mean of both
        critics on the batch's actions).
        """
        obs, action, reward, next_obs, terminated = batch
        n = obs.shape[0]
        gen = self._update_gen
        # Draw all noise up front, in a fixed order, from the agent's own generator.
        eps_next = torch.randn((n, self.act_dim), generator=gen, device=self.device)
        eps = torch.randn((n, self.act_dim), generator=gen, device=self.device)

        critic_loss, a_pi, logp_pi, alpha, q_mean = self._losses(
            obs, action, reward, next_obs, terminated, eps_next, eps
        )

        # --- critics. set_to_none: backward writes fresh gradients, no zero-fill pass.
        self.critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_opt.step()

        # --- actor (after the critic step, so it climbs the updated Q).
        actor_loss = self._actor_loss(obs, a_pi, logp_pi, alpha)
        self.actor_opt.zero_grad(set_to_none=True)
        actor_loss.backward()
        self.actor_opt.step()

        # --- temperature. The log_alpha variant (as SB3): gradient -(E[logp] + target_entropy),
        # so alpha falls while the entropy -E[logp] is above the target, and rises below it.
        logp_mean = logp_pi.detach().mean()
        alpha_loss = -self.log_alpha * (logp_mean + self.target_entropy)
        self.alpha_opt.zero_grad(set_to_none=True)
        alpha_loss.backward()
        self.alpha_opt.step()

        # --- target critics: targ <- (1 - tau) * targ + tau * online, one multi-tensor lerp.
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._online_params, self.config.tau)

        return {
            "critic_loss": critic_loss.detach(),
            "actor_loss": actor_loss.detach(),
            "alpha_loss": alpha_loss.detach(),
            "alpha": alpha,
            "entropy": -logp_mean,
            "q_mean": q_mean,
        }

    # --------------------------------------------------------------------------- state
    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly (networks, log_alpha, optimizers, generators).

        Like ``nn.Module.state_dict`` the tensors are references to live state: ``torch.save``
        it (or deep-copy it) before the next update.
        """
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": asdict(self.config),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "target_critic": self.target_critic.state_dict(),
            "log_alpha": self.log_alpha.detach(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "alpha_opt": self.alpha_opt.state_dict(),
            "update_gen": self._update_gen.get_state(),
            "act_gen": self._act_gen.get_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` in place (parameters are copied into, never replaced)."""
        if (state["obs_dim"], state["act_dim"]) != (self.obs_dim, self.act_dim):
            raise ValueError(
                f"agent state is for obs_dim={state['obs_dim']}, act_dim={state['act_dim']}, "
                f"not {self.obs_dim}, {self.act_dim}"
            )
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.target_critic.load_state_dict(state["target_critic"])
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.alpha_opt.load_state_dict(state["alpha_opt"])
        self._update_gen.set_state(state["update_gen"].cpu())
        self._act_gen.set_state(state["act_gen"].cpu())

    def policy_state_dict(self) -> dict[str, Any]:
        """A snapshot for later evaluation: actor and critics, config and dims (no optimizers)."""
        return {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": asdict(self.config),
            "actor": {k: v.detach().clone() for k, v in self.actor.state_dict().items()},
            "critic": {k: v.detach().clone() for k, v in self.critic.state_dict().items()},
            "log_alpha": self.log_alpha.detach().clone(),
        }

    @classmethod
    def from_policy_state_dict(cls, state: dict[str, Any], device: str | torch.device = "cpu"):
        """Rebuild an agent able to act (and to be inspected) from :meth:`policy_state_dict`."""
        known = {f.name for f in fields(SACConfig)}
        config = SACConfig(**{k: v for k, v in state["config"].items() if k in known})
        config.compile = False  # an evaluation agent never updates
        agent = cls(state["obs_dim"], state["act_dim"], config, device=device)
        agent.actor.load_state_dict(state["actor"])
        agent.critic.load_state_dict(state["critic"])
        agent.target_critic.load_state_dict(state["critic"])
        with torch.no_grad():
            agent.log_alpha.copy_(state["log_alpha"])
        return agent
