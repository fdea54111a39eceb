"""Soft Actor-Critic (Haarnoja et al., 2018) for continuous actions in [-1, 1].

Read top to bottom: config -> networks -> squashed-Gaussian sampling -> the hand-written
backward pass -> the agent, whose :meth:`SAC.update` is one gradient step in the order critic,
actor, temperature, target networks. It is one concept in one file (~700 lines, over the
project's ~500 on purpose): the algorithm readable top to bottom, as CleanRL's, with the
hand-written backward next to the autograd reference (:meth:`SAC.losses`) it must equal.

What the paper fixes (Appendix A.1/A.2) and this file implements:

* squashed Gaussian policy ``a = tanh(mu(s) + sigma(s) * eps)``, ``eps ~ N(0, I)``;
* twin Q critics with Polyak-averaged target networks, automatic temperature with target entropy
  ``-|A|`` starting at 0.1;
* MLPs [512, 512] with ReLU, Adam(3e-4, betas (0.9, 0.999)) for actor, critics and temperature.

And what it adds on purpose:

* The actor's output layer starts at zero (weights and bias) and ``log_std`` is the raw head
  output (clamped), so the initial policy is exactly ``tanh(N(0, I))`` whatever the observation.
  The paper's initial-policy target-hit diagnostic depends on knowing the initial policy.
* Speed (this agent is benchmarked against Stable-Baselines3, ``bench/sac_updates.py``):

  - every network is a *stack* of MLPs evaluated with batched matrix products: the two critics
    are one ``baddbmm`` per layer (weights ``(2, in, out)``), the actor a stack of one;
  - :meth:`SAC.update` does not use autograd. The gradients of an MLP are four lines
    (:func:`mlp_backward`), so the update computes exactly the products it needs: no critic
    weight gradients for the actor loss (SB3 computes and discards them), no input gradient for
    the data, and one actor forward for both ``s'`` (target) and ``s`` (actor loss), since the
    actor does not change between the two;
  - all activations and gradients live in buffers allocated once per batch size, so an update
    allocates no large tensor (with autograd, the allocator's page faults alone cost ~10%);
  - the optimizers are fused Adam kernels and the Polyak update one multi-tensor ``lerp``;
  - nothing in the hot path leaves torch (no ``.item()``, no NumPy).

  The autograd formulation (the obvious one) is :meth:`SAC.losses`, and the tests check that
  the hand-written gradients equal its autograd gradients.
* Determinism: network init and every random draw come from generators seeded from ``seed``;
  nothing touches torch's global RNG, and the generators' states are in :meth:`SAC.state_dict`.
"""

from __future__ import annotations

import copy
import itertools
import math
from collections.abc import Sequence
from dataclasses import asdict, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from mintime.agents.configs import SACConfig
from mintime.errors import UserError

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


# ------------------------------------------------------------------------------------- networks
def init_uniform_(t: torch.Tensor, fan_in: int, gen: torch.Generator) -> None:
    """PyTorch's nn.Linear default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in)), from ``gen``."""
    bound = 1.0 / math.sqrt(fan_in)
    with torch.no_grad():
        t.uniform_(-bound, bound, generator=gen)


class StackedMLP(nn.Module):
    """``n`` independent ReLU MLPs with the same sizes, applied together by batched products.

    Layer ``l`` is ``weights[l]`` of shape ``(n, in, out)`` and ``biases[l]`` of shape
    ``(n, 1, out)``; an input ``(n, B, in)`` (or ``(1, B, in)`` expanded to ``n``) gives
    ``(n, B, out)``. Each net is initialised like ``nn.Linear``, independently, from ``gen``.
    """

    def __init__(self, n: int, sizes: Sequence[int], gen: torch.Generator) -> None:
        super().__init__()
        self.n = n
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for n_in, n_out in itertools.pairwise(sizes):
            w, b = torch.empty(n, n_in, n_out), torch.empty(n, 1, n_out)
            init_uniform_(w, n_in, gen)
            init_uniform_(b, n_in, gen)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return list(zip(self.weights, self.biases, strict=True))


def mlp_forward(layers: Layers, x: torch.Tensor) -> torch.Tensor:
    """Autograd-friendly forward of a :class:`StackedMLP`: ``(n|1, B, in) -> (n, B, out)``."""
    n = layers[0][0].shape[0]
    h = x.expand(n, *x.shape[1:])  # a shared input is broadcast over the stack, not copied
    for w, b in layers[:-1]:
        # In-place ReLU is safe under autograd: baddbmm's backward does not need its output.
        h = torch.baddbmm(b, h, w).relu_()
    w, b = layers[-1]
    return torch.baddbmm(b, h, w)


class Actor(StackedMLP):
    """MLP ``obs -> (mean, log_std)`` of the pre-tanh Gaussian (a stack of one net).

    The output layer is zero-initialised: see the module docstring.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], gen: torch.Generator):
        super().__init__(1, [obs_dim, *hidden, 2 * act_dim], gen)
        with torch.no_grad():  # mean 0 and log_std 0 for every observation
            self.weights[-1].zero_()
            self.biases[-1].zero_()
        self.act_dim = act_dim

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)``, each ``(B, act_dim)``, for observations ``(B, obs_dim)``."""
        return split_head(mlp_forward(self.layers(), obs.unsqueeze(0))[0])


def split_head(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Actor output ``(B, 2A)`` -> ``(mean, log_std)``, with ``log_std`` clamped.

    ``clamp(0) == 0``: a zero head means sigma == 1 (see LOG_STD_MIN). Outside the range the
    gradient is zero, as in SB3; the range is wide enough that learning never parks there.
    """
    mean, log_std = out.chunk(2, dim=-1)
    return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class TwinQ(StackedMLP):
    """Two Q networks ``(obs, act) -> Q`` as one stack: each layer is ONE batched product."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], gen: torch.Generator):
        super().__init__(2, [obs_dim + act_dim, *hidden, 1], gen)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q values of both critics, shape ``(2, B)``."""
        return twin_q_forward(self.layers(), obs, act)


def twin_q_forward(layers: Layers, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    return mlp_forward(layers, torch.cat((obs, act), dim=-1).unsqueeze(0)).squeeze(-1)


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


# ---------------------------------------------------------------------- hand-written backward
_relu_backward_ = torch.ops.aten.threshold_backward.grad_input  # (grad, relu_out, 0, grad_input=)


def mlp_forward_into(
    layers: Layers, x: torch.Tensor, hidden: list[torch.Tensor], out: torch.Tensor
):
    """:func:`mlp_forward` writing into preallocated buffers, kept for :func:`mlp_backward`.

    ``hidden[l]`` receives the ReLU output of layer ``l`` (it is both the next layer's input
    and the ReLU's mask), ``out`` the last layer's output. Returns ``out``.
    """
    n = layers[0][0].shape[0]
    h = x.expand(n, *x.shape[1:])
    for (w, b), buf in zip(layers[:-1], hidden, strict=True):
        torch.baddbmm(b, h, w, out=buf).relu_()
        h = buf
    w, b = layers[-1]
    return torch.baddbmm(b, h, w, out=out)


def mlp_backward(
    layers: Layers,
    x: torch.Tensor,
    hidden: Sequence[torch.Tensor],
    d_out: torch.Tensor,
    d_hidden: Sequence[torch.Tensor],
    grads: Layers | None = None,
    d_x: torch.Tensor | None = None,
) -> None:
    """Backward of :func:`mlp_forward_into`, computing only what is asked for.

    ``d_out`` is dLoss/d(output). With ``grads`` (same shapes as ``layers``) the weight and bias
    gradients are *written* (not accumulated) there; with ``d_x`` dLoss/d(input) is written
    there, per net of the stack (a shared input's gradient is ``d_x.sum(0)``). ``hidden`` are the
    forward's ReLU outputs, ``d_hidden`` scratch buffers of the same shapes. For ``z = h @ W + b``,
    ``h' = relu(z)``: ``dW = h^T dz``, ``db = sum_B dz``, ``dh = dz W^T``, ``dz = dh' * (h' > 0)``.
    """
    n = layers[0][0].shape[0]
    dz = d_out
    for i in range(len(layers) - 1, -1, -1):
        w = layers[i][0]
        h_in = x.expand(n, *x.shape[1:]) if i == 0 else hidden[i - 1]
        if grads is not None:
            grad_w, grad_b = grads[i]
            torch.bmm(h_in.transpose(1, 2), dz, out=grad_w)
            torch.sum(dz, dim=1, keepdim=True, out=grad_b)
        if i > 0:
            dh = d_hidden[i - 1]
            torch.bmm(dz, w.transpose(1, 2), out=dh)
            _relu_backward_(dh, hidden[i - 1], 0.0, grad_input=dh)  # in place: dz of layer i-1
            dz = dh
        elif d_x is not None:
            torch.bmm(dz, w.transpose(1, 2), out=d_x)


class _Workspace:
    """Every large tensor one update needs, for one batch size ``B`` (allocated once)."""

    def __init__(self, batch: int, obs_dim: int, act_dim: int, hidden: Sequence[int], device):
        def empty(*shape: int) -> torch.Tensor:
            return torch.empty(shape, device=device)

        # Actor pass over [s' ; s] (2B rows): rows :B feed the critic target, rows B: the actor
        # loss, whose backward uses only those rows.
        self.actor_in = empty(1, 2 * batch, obs_dim)
        self.actor_hidden = [empty(1, 2 * batch, h) for h in hidden]
        self.actor_hidden_s = [h[:, batch:] for h in self.actor_hidden]  # views: the s rows
        self.actor_out = empty(1, 2 * batch, 2 * act_dim)
        self.actor_d_hidden = [empty(1, batch, h) for h in hidden]
        # Critic passes (target on (s', a'), online on (s, a), online on (s, a_pi)) run one after
        # the other, so they share the activation buffers.
        self.critic_in = empty(1, batch, obs_dim + act_dim)
        self.critic_hidden = [empty(2, batch, h) for h in hidden]
        self.critic_out = empty(2, batch, 1)
        self.critic_d_hidden = [empty(2, batch, h) for h in hidden]
        self.critic_d_in = empty(2, batch, obs_dim + act_dim)


# ------------------------------------------------------------------------------------- agent
def derive_seeds(seed: int, n: int) -> list[int]:
    """``n`` independent 63-bit seeds derived from one user seed."""
    return [int(s) >> 1 for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint64)]


def make_adam(params, lr: float, betas: tuple[float, float]) -> torch.optim.Adam:
    """Adam as one fused kernel per step where this torch supports it (CPU: torch >= 2.4)."""
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, betas=betas, fused=True)
    except (RuntimeError, ValueError):
        return torch.optim.Adam(params, lr=lr, betas=betas, foreach=True)


def _reshape_to(t: Any, shape: torch.Size) -> Any:
    """``t`` reshaped to ``shape`` if it holds the same number of elements in another shape."""
    if (
        isinstance(t, torch.Tensor)
        and t.ndim > 0
        and t.shape != shape
        and t.numel() == shape.numel()
    ):
        return t.reshape(shape)
    return t


def _like(saved: dict[str, torch.Tensor], own: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Accept actor tensors saved before the actor became a stack of one net (development
    versions stored weights ``(in, out)`` and biases ``(out,)``, now ``(1, in, out)`` and
    ``(1, 1, out)``): same numbers, other shape. Anything else is left for ``load_state_dict``
    to reject."""
    return {k: _reshape_to(v, own[k].shape) if k in own else v for k, v in saved.items()}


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

    Attributes: ``actor`` (:class:`Actor`), ``critic`` and ``target_critic`` (:class:`TwinQ`),
    ``log_alpha``, ``actor_opt``, ``critic_opt``, ``alpha_opt``, ``target_entropy``.

    Pitfalls:
        * Determinism: same seed + same batches + same torch thread count -> bit-identical
          parameters on CPU. A different ``torch.set_num_threads`` may change the low bits (BLAS
          splits sums differently).
        * ``update`` returns detached 0-d tensors; ``.item()`` on them forces a sync (on GPU),
          so convert only when logging.
        * ``update`` writes gradients into fixed ``.grad`` buffers and steps the optimizers
          itself; it never builds an autograd graph. Parameters are updated in place: never
          replace a ``Parameter`` object (``load_state_dict`` copies into them).
        * ``config.compile=True`` wraps the update's arithmetic in ``torch.compile`` (a C++
          compiler is needed on CPU; the first update compiles). On CPU it measured no faster
          than the hand-written eager update (docs/sac.md), hence off by default.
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
        init_seed, update_seed, act_seed = derive_seeds(self.seed, 3)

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

        self.actor_opt = make_adam(self.actor.parameters(), config.actor_lr, config.betas)
        self.critic_opt = make_adam(self.critic.parameters(), config.critic_lr, config.betas)
        self.alpha_opt = make_adam([self.log_alpha], config.alpha_lr, config.betas)

        # Fixed gradient buffers: update() writes them and the optimizers read them.
        params = [*self.actor.parameters(), *self.critic.parameters(), self.log_alpha]
        self._grad_slots = [(p, torch.zeros_like(p)) for p in params]
        for p, g in self._grad_slots:
            p.grad = g
        # Hot-path views, built once (they alias the parameters, so they follow in-place updates).
        self._actor_layers = self.actor.layers()
        self._critic_layers = self.critic.layers()
        self._target_layers = self.target_critic.layers()
        self._actor_grads = [(w.grad, b.grad) for w, b in self._actor_layers]
        self._critic_grads = [(w.grad, b.grad) for w, b in self._critic_layers]
        self._actor_2d = [(w.detach()[0], b.detach()[0, 0]) for w, b in self._actor_layers]
        self._online_params = list(self.critic.parameters())
        self._target_params = list(self.target_critic.parameters())
        self._workspaces: dict[int, _Workspace] = {}

        self._critic_step = self._critic_grads_and_metrics
        self._actor_step = self._actor_grads_and_metrics
        if config.compile:
            self._critic_step = torch.compile(self._critic_step, dynamic=False)
            self._actor_step = torch.compile(self._actor_step, dynamic=False)

    # --------------------------------------------------------------------------- acting
    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) in [-1, 1] as float32 NumPy: ``(act_dim,)`` for one obs, else ``(B, act_dim)``.

        ``deterministic=True`` gives ``tanh(mean)`` (evaluation); otherwise a sample from the
        agent's act generator (exploration).
        """
        # No copy for contiguous float32 input (from_numpy rejects negative strides, hence this).
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        single = x.ndim == 1
        if single:
            x = x.unsqueeze(0)
        if self.device.type != "cpu":
            x = x.to(self.device, non_blocking=True)
        for w, b in self._actor_2d[:-1]:
            x = torch.addmm(b, x, w).relu_()
        w, b = self._actor_2d[-1]
        mean, log_std = split_head(torch.addmm(b, x, w))
        if deterministic:
            a = mean.tanh_()
        else:
            eps = torch.randn(mean.shape, generator=self._act_gen, device=self.device)
            a = eps.mul_(log_std.exp_()).add_(mean).tanh_()
        out = a.cpu().numpy()
        return out[0] if single else out

    # --------------------------------------------------------------------------- learning
    @torch.no_grad()
    def critic_target(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """The critic regression target for ``batch``, shape ``(B,)``:

        ``y = r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * logp(a'|s'))``,
        ``a' ~ pi(.|s')``. ``terminated``, not ``done``: a time-limit transition bootstraps.

        For tests and diagnosis (``update`` computes the same inside its fused pass). ``a'`` is
        drawn from ``generator`` (default: a fresh one seeded 0), so calling this never shifts
        the agent's own random stream.
        """
        gen = generator if generator is not None else torch.Generator(self.device).manual_seed(0)
        n = batch.next_obs.shape[0]
        eps = torch.randn((n, self.act_dim), generator=gen, device=self.device)
        mean, log_std = self.actor(batch.next_obs)
        next_a, next_logp = squashed_sample(mean, log_std, eps)
        q_next = twin_q_forward(self._target_layers, batch.next_obs, next_a).amin(0)
        alpha = self.log_alpha.detach().exp()
        return batch.reward + self.config.gamma * (1.0 - batch.terminated) * (
            q_next - alpha * next_logp
        )

    def losses(
        self, batch: Batch, generator: torch.Generator | None = None
    ) -> dict[str, torch.Tensor]:
        """SAC's three losses on ``batch``, written plainly with autograd: the readable
        reference for :meth:`update`, whose hand-written backward pass must give exactly their
        gradients (``tests/test_sac.py`` checks it). Nothing is stepped; not on the hot path.

        The noise comes from ``generator`` in :meth:`update`'s order: ``eps'`` for
        ``a' ~ pi(.|s')``, then ``eps`` for ``a ~ pi(.|s)``. A copy of the agent's update
        generator taken before an update gives that update's noise; the default (a fresh
        generator seeded 0) leaves the agent's own stream alone.

        Returns :meth:`update`'s keys: ``critic_loss`` (its gradient trains the critics),
        ``actor_loss`` (the actor), ``alpha_loss`` (``log_alpha``), with their autograd graphs,
        and detached ``alpha``, ``entropy``, ``q_mean``. All three losses use the networks as
        they are now; :meth:`update`'s actor step sees the critics *after* its critic step.
        """
        gen = generator if generator is not None else torch.Generator(self.device).manual_seed(0)
        alpha = self.log_alpha.detach().exp()

        # Critics: 0.5 * (MSE_1 + MSE_2) to y = r + gamma (1 - terminated) (min Q_targ - alpha
        # logp'), with no gradient through y (critic_target draws eps' from gen).
        y = self.critic_target(batch, generator=gen)
        q = self.critic(batch.obs, batch.action)  # (2, B)
        critic_loss = 0.5 * (q - y).square().mean(-1).sum()

        # Actor: E[alpha * logp(a|s) - min_i Q_i(s, a)], a = tanh(mean + std * eps).
        eps = torch.randn((batch.obs.shape[0], self.act_dim), generator=gen, device=self.device)
        a, logp = squashed_sample(*self.actor(batch.obs), eps)
        actor_loss = (alpha * logp - self.critic(batch.obs, a).amin(0)).mean()

        # Temperature: -(log_alpha * (logp + H_target)), the policy's logp taken as data.
        alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
        return {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "alpha": alpha,
            "entropy": -logp.detach().mean(),
            "q_mean": q.detach().mean(),
        }

    def _workspace(self, batch_size: int) -> _Workspace:
        ws = self._workspaces.get(batch_size)
        if ws is None:
            ws = _Workspace(batch_size, self.obs_dim, self.act_dim, self.config.hidden, self.device)
            self._workspaces[batch_size] = ws
        return ws

    def _critic_grads_and_metrics(
        self,
        ws: _Workspace,
        obs: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_obs: torch.Tensor,
        terminated: torch.Tensor,
        alpha: torch.Tensor,
        eps_next: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Critic gradients into ``critic.*.grad``; returns (critic loss, mean Q on the batch).

        Also runs the actor over ``[s'; s]``, leaving the ``s`` rows in ``ws`` for the actor
        step (the actor is not changed by the critic step).
        """
        n = obs.shape[0]
        torch.cat((next_obs, obs), dim=0, out=ws.actor_in[0])
        out = mlp_forward_into(self._actor_layers, ws.actor_in, ws.actor_hidden, ws.actor_out)
        next_a, next_logp = squashed_sample(*split_head(out[0, :n]), eps_next)

        # Target: y = r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * logp').
        torch.cat((next_obs, next_a), dim=-1, out=ws.critic_in[0])
        q_next = mlp_forward_into(
            self._target_layers, ws.critic_in, ws.critic_hidden, ws.critic_out
        ).amin(0)[:, 0]
        y = reward + self.config.gamma * (1.0 - terminated) * (q_next - alpha * next_logp)

        # Loss 0.5 * (MSE_1 + MSE_2), as SB3 (Adam makes the overall scale irrelevant).
        torch.cat((obs, action), dim=-1, out=ws.critic_in[0])
        q = mlp_forward_into(self._critic_layers, ws.critic_in, ws.critic_hidden, ws.critic_out)
        diff = q[..., 0] - y  # (2, B)
        critic_loss = 0.5 * diff.square().mean(-1).sum()
        q_mean = q.mean()
        d_q = diff.mul_(1.0 / n).unsqueeze(-1)  # dLoss/dq
        mlp_backward(
            self._critic_layers,
            ws.critic_in,
            ws.critic_hidden,
            d_q,
            ws.critic_d_hidden,
            grads=self._critic_grads,
        )
        return critic_loss, q_mean

    def _actor_grads_and_metrics(
        self, ws: _Workspace, obs: torch.Tensor, alpha: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actor gradients into ``actor.*.grad`` for ``E[alpha * logp(a|s) - min_i Q_i(s, a)]``,
        through the critics as they are *after* this update's critic step (as SB3 and CleanRL).
        Returns (actor loss, ``E[logp]``). No critic weight gradient is computed."""
        n, obs_dim = obs.shape
        out = ws.actor_out[0, n:]  # the actor's output on s, from the critic step's pass
        mean, raw_log_std = out.chunk(2, dim=-1)
        log_std = raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        a, logp = squashed_sample(mean, log_std, eps)

        torch.cat((obs, a), dim=-1, out=ws.critic_in[0])
        q = mlp_forward_into(self._critic_layers, ws.critic_in, ws.critic_hidden, ws.critic_out)
        q = q[..., 0]
        first = q[0] <= q[1]  # which critic is the minimum (a tie goes to the first)
        actor_loss = (alpha * logp - torch.where(first, q[0], q[1])).mean()

        # dLoss/dq: -1/B on the minimum critic, 0 on the other. Back through the critics to
        # their input only (d_x), then to the action: the two critics' gradients add up.
        d_q = torch.stack((first, ~first)).to(q.dtype).mul_(-1.0 / n).unsqueeze(-1)
        mlp_backward(
            self._critic_layers,
            ws.critic_in,
            ws.critic_hidden,
            d_q,
            ws.critic_d_hidden,
            d_x=ws.critic_d_in,
        )
        d_a = ws.critic_d_in[:, :, obs_dim:].sum(0)

        # Through the squashed Gaussian, with c = alpha / B = dLoss/dlogp for each sample:
        #   a = tanh(u):             da/du = 1 - a^2,  d(logp)/du = +2a (from -log(1 - a^2))
        #   u = mean + std * eps:    du/dmean = 1,     du/dlog_std = std * eps
        #   logp's explicit -log_std term:             d(logp)/dlog_std = -1
        #   clamp:                   the gradient passes only inside [LOG_STD_MIN, LOG_STD_MAX]
        c = alpha * (1.0 / n)
        d_u = d_a * (1.0 - a.square()) + 2.0 * c * a
        inside = (raw_log_std >= LOG_STD_MIN) & (raw_log_std <= LOG_STD_MAX)
        d_log_std = (d_u * log_std.exp() * eps - c) * inside
        d_out = torch.cat((d_u, d_log_std), dim=-1).unsqueeze(0)
        mlp_backward(
            self._actor_layers,
            ws.actor_in[:, n:],
            ws.actor_hidden_s,
            d_out,
            ws.actor_d_hidden,
            grads=self._actor_grads,
        )
        return actor_loss, logp.mean()

    @torch.no_grad()
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One SAC gradient step: critics, actor, temperature, then the target critics.

        Returns detached 0-d tensors: ``critic_loss, actor_loss, alpha_loss, alpha`` (the value
        used in this step's losses, i.e. before the temperature step), ``entropy`` (minus the
        mean log-prob of the policy's actions on ``batch.obs``) and ``q_mean`` (mean of both
        critics on the batch's actions, before the step).
        """
        obs, action, reward, next_obs, terminated = batch
        n = obs.shape[0]
        ws = self._workspace(n)
        # Draw all noise up front, in a fixed order, from the agent's own generator.
        eps_next = torch.randn((n, self.act_dim), generator=self._update_gen, device=self.device)
        eps = torch.randn((n, self.act_dim), generator=self._update_gen, device=self.device)
        for p, g in self._grad_slots:  # re-attach: someone may have called zero_grad()
            p.grad = g
        alpha = self.log_alpha.detach().exp()  # this step's temperature, for both losses

        critic_loss, q_mean = self._critic_step(
            ws, obs, action, reward, next_obs, terminated, alpha, eps_next
        )
        self.critic_opt.step()

        actor_loss, logp_mean = self._actor_step(ws, obs, alpha, eps)
        self.actor_opt.step()

        # Temperature: the log_alpha variant (as SB3), loss -(log_alpha * (logp + H_target)),
        # whose gradient -(E[logp] + H_target) is written directly: alpha falls while the
        # entropy -E[logp] is above the target and rises below it.
        entropy_gap = logp_mean + self.target_entropy
        self.log_alpha.grad.copy_(-entropy_gap)
        alpha_loss = -self.log_alpha * entropy_gap
        self.alpha_opt.step()

        # Target critics: targ <- (1 - tau) * targ + tau * online, one multi-tensor lerp.
        torch._foreach_lerp_(self._target_params, self._online_params, self.config.tau)

        return {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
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
            raise UserError(
                f"agent state is for obs_dim={state['obs_dim']}, act_dim={state['act_dim']}, "
                f"not {self.obs_dim}, {self.act_dim}"
            )
        self.actor.load_state_dict(_like(state["actor"], self.actor.state_dict()))
        self.critic.load_state_dict(state["critic"])
        # "critic_target": the key of early development checkpoints.
        self.target_critic.load_state_dict(state.get("target_critic", state.get("critic_target")))
        with torch.no_grad():
            self.log_alpha.copy_(state["log_alpha"])
        actor_opt = state["actor_opt"]
        shapes = dict(enumerate(p.shape for p in self.actor.parameters()))
        actor_opt = {
            **actor_opt,
            "state": {
                i: {k: _reshape_to(v, shapes[i]) for k, v in st.items()}
                for i, st in actor_opt["state"].items()
            },
        }
        self.actor_opt.load_state_dict(actor_opt)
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
        agent.actor.load_state_dict(_like(state["actor"], agent.actor.state_dict()))
        agent.critic.load_state_dict(state["critic"])
        agent.target_critic.load_state_dict(state["critic"])
        with torch.no_grad():
            agent.log_alpha.copy_(state["log_alpha"])
        return agent
