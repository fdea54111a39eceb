"""Soft Actor-Critic (Haarnoja et al., 2018) for continuous actions in [-1, 1].

Read top to bottom: config -> networks -> squashed-Gaussian sampling -> the hand-written
backward pass -> the agent, whose :meth:`SAC.update` is one gradient step in the order critic,
actor, temperature, target networks. It is one concept in one file (~850 lines, over the
project's ~500 on purpose; a stack's state conversion is in :mod:`mintime.agents.stack_state`):
the algorithm readable top to bottom, as CleanRL's, with the hand-written backward next to the
autograd reference (:meth:`SAC.losses`) it must equal.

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
* Stacked seeds: ``SAC(..., seed=[s_0, ..., s_{N-1}])`` is N independent agents in one, for
  the paper's many-seed studies. Every tensor of the agent carries a leading *seed axis*: actor
  layers ``(N, in, out)``, critics ``(2N, in, out)`` (rows ``2k, 2k+1`` are seed ``k``'s twin
  pair), ``log_alpha`` ``(N,)``, one Adam per network stepping each seed's rows of the stacked
  tensors (Adam is elementwise: exactly N Adams), one update and one act generator per seed.
  An int seed is a stack of one running the same code; only its interface drops the axis
  (``act`` on ``(obs_dim,)`` or ``(B, obs_dim)``, 0-d metrics, 0-d ``log_alpha``). No
  arithmetic mixes seeds (every loss, minimum and mean is per seed), so seed ``k`` of a stack
  is ``SAC(seed=s_k)``: bit-identical on the kernels measured (``tests/test_sac_stack.py``,
  docs/sac.md), and a diverged seed leaves the others untouched. :meth:`SAC.seed_state_dict`
  / :meth:`SAC.load_seed_state_dicts` convert to and from N ordinary (unstacked) states.
"""

from __future__ import annotations

import copy
import itertools
import math
import numbers
from collections.abc import Sequence
from dataclasses import asdict, fields
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from torch import nn

from mintime.agents import stack_state
from mintime.agents.configs import SACConfig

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


def stack_nets(nets: Sequence[StackedMLP]) -> StackedMLP:
    """One stack of all ``nets``' nets, in order: ``nets[0]`` with each parameter replaced by the
    concatenation along the stack axis (one net is returned as it is)."""
    first = nets[0]
    if len(nets) > 1:
        for name in ("weights", "biases"):
            params = getattr(first, name)
            for i in range(len(params)):
                params[i] = nn.Parameter(torch.cat([getattr(m, name)[i].detach() for m in nets]))
        first.n = sum(m.n for m in nets)
    return first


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
    """MLP ``obs -> (mean, log_std)`` of the pre-tanh Gaussian (a stack of one net; an agent of
    N seeds stacks N of them with :func:`stack_nets`).

    The output layer is zero-initialised: see the module docstring.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], gen: torch.Generator):
        super().__init__(1, [obs_dim, *hidden, 2 * act_dim], gen)
        with torch.no_grad():  # mean 0 and log_std 0 for every observation
            self.weights[-1].zero_()
            self.biases[-1].zero_()
        self.act_dim = act_dim

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(mean, log_std)``, each ``(B, act_dim)``, for observations ``(B, obs_dim)`` (a stack
        of one), or each ``(n, B, act_dim)`` for ``(n, B, obs_dim)``, net ``i`` on ``obs[i]``."""
        if obs.ndim == 3:
            return split_head(mlp_forward(self.layers(), obs))
        if self.n != 1:
            raise ValueError(f"a stack of {self.n} actors takes observations (n, B, obs_dim)")
        return split_head(mlp_forward(self.layers(), obs.unsqueeze(0))[0])


def split_head(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Actor output ``(B, 2A)`` -> ``(mean, log_std)``, with ``log_std`` clamped.

    ``clamp(0) == 0``: a zero head means sigma == 1 (see LOG_STD_MIN). Outside the range the
    gradient is zero, as in SB3; the range is wide enough that learning never parks there.
    """
    mean, log_std = out.chunk(2, dim=-1)
    return mean, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)


class TwinQ(StackedMLP):
    """Two Q networks ``(obs, act) -> Q`` as one stack: each layer is ONE batched product.
    (N seeds stack N pairs: nets ``2k, 2k+1`` are seed ``k``'s.)"""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int], gen: torch.Generator):
        super().__init__(2, [obs_dim + act_dim, *hidden, 1], gen)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """Q values of both critics, shape ``(2, B)`` (see :func:`twin_q_forward`)."""
        return twin_q_forward(self.layers(), obs, act)


def twin_q_forward(layers: Layers, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Twin critics' Q values: ``(2, B)`` for ``obs (B, obs_dim)``, or ``(2n, B)`` for a stack of
    n pairs and ``obs (n, B, obs_dim)``, pair ``k`` on ``obs[k]``."""
    x = torch.cat((obs, act), dim=-1)
    x = x.unsqueeze(0) if x.ndim == 2 else x.repeat_interleave(2, dim=0)
    return mlp_forward(layers, x).squeeze(-1)


# ---------------------------------------------------------------------- squashed Gaussian
def squashed_sample(
    mean: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reparameterised ``a = tanh(mean + std * eps)`` and its log-density ``log pi(a|s)``, (B,).

    ``log N(u; mean, std)`` is written with ``eps`` itself instead of ``(u - mean) / std``:
    identical as a function of the parameters (so identical gradients), cheaper, and exact.

    The tanh change of variables, ``log(1 - tanh(u)^2)``, is computed as
    ``2 * (log 2 - |u| - log1p(exp(-2|u|)))``: the naive form is ``log(0) = -inf`` once ``|u|``
    is above ~9 in float32, which poisons the critic target and the temperature. (It is
    ``softplus``'s stable form written out: torch's CPU ``softplus`` rounds differently in its
    vectorised loop and in its scalar tail, so a seed's value would depend on where its rows
    sit in a stack; ``exp`` and ``log1p`` do not.)
    """
    u = mean + log_std.exp() * eps
    abs_u = u.abs()
    log_det = 2.0 * (_LOG_2 - abs_u - torch.log1p(torch.exp(-2.0 * abs_u)))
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
    grad0_t: torch.Tensor | None = None,
) -> None:
    """Backward of :func:`mlp_forward_into`, computing only what is asked for.

    ``d_out`` is dLoss/d(output). With ``grads`` (same shapes as ``layers``) the weight and bias
    gradients are *written* (not accumulated) there; with ``d_x`` dLoss/d(input) is written
    there, per net of the stack (a shared input's gradient is ``d_x.sum(0)``). ``hidden`` are the
    forward's ReLU outputs, ``d_hidden`` scratch buffers of the same shapes. For ``z = h @ W + b``,
    ``h' = relu(z)``: ``dW = h^T dz``, ``db = sum_B dz``, ``dh = dz W^T``, ``dz = dh' * (h' > 0)``.

    The first layer's ``dW`` (``in`` is the small data width) is computed as ``(dz^T h)^T``
    through ``grad0_t`` (shape ``(n, out, in)``, required with ``grads``): MKL rounds
    ``(in x B) @ (B x out)`` with a small ``in`` differently for a stack of one (a plain GEMM)
    than for one net of a larger stack (a batched GEMM); the transposed product rounds alike
    (measured; see docs/sac.md, "Stacked seeds").
    """
    n = layers[0][0].shape[0]
    dz = d_out
    for i in range(len(layers) - 1, -1, -1):
        w = layers[i][0]
        h_in = x.expand(n, *x.shape[1:]) if i == 0 else hidden[i - 1]
        if grads is not None:
            grad_w, grad_b = grads[i]
            if i == 0:
                torch.bmm(dz.transpose(1, 2), h_in, out=grad0_t)
                grad_w.copy_(grad0_t.transpose(1, 2))
            else:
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
    """Every large tensor one update of ``n`` seeds needs, for one batch size ``B`` (allocated
    once). Actor tensors are ``(n, ...)``, critic tensors ``(2n, ...)``."""

    def __init__(
        self, n: int, batch: int, obs_dim: int, act_dim: int, hidden: Sequence[int], device
    ):
        def empty(*shape: int) -> torch.Tensor:
            return torch.empty(shape, device=device)

        self.eps_next = empty(n, batch, act_dim)  # this update's noise for a' ~ pi(.|s')
        self.eps = empty(n, batch, act_dim)  # and for a ~ pi(.|s)
        # Actor pass over [s' ; s] (2B rows per seed): rows :B feed the critic target, rows B:
        # the actor loss, whose backward uses only those rows.
        self.actor_in = empty(n, 2 * batch, obs_dim)
        self.actor_hidden = [empty(n, 2 * batch, h) for h in hidden]
        self.actor_hidden_s = [h[:, batch:] for h in self.actor_hidden]  # views: the s rows
        self.actor_out = empty(n, 2 * batch, 2 * act_dim)
        self.actor_d_hidden = [empty(n, batch, h) for h in hidden]
        self.actor_grad0_t = empty(n, hidden[0], obs_dim)
        # Critic passes (target on (s', a'), online on (s, a), online on (s, a_pi)) run one after
        # the other, so they share the activation buffers. Each seed's input is laid out twice,
        # once per critic of its pair.
        self.critic_in = empty(2 * n, batch, obs_dim + act_dim)
        self.critic_hidden = [empty(2 * n, batch, h) for h in hidden]
        self.critic_out = empty(2 * n, batch, 1)
        self.critic_d_hidden = [empty(2 * n, batch, h) for h in hidden]
        self.critic_d_in = empty(2 * n, batch, obs_dim + act_dim)
        self.critic_grad0_t = empty(2 * n, hidden[0], obs_dim + act_dim)

    def critic_input(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """``critic_in`` holding ``[obs, act]`` of seed ``k`` (``(n, B, ...)``) in rows ``2k`` and
        ``2k + 1``."""
        n, _, obs_dim = obs.shape
        pairs = self.critic_in.view(n, 2, *self.critic_in.shape[1:])
        pairs[..., :obs_dim].copy_(obs.unsqueeze(1))
        pairs[..., obs_dim:].copy_(act.unsqueeze(1))
        return self.critic_in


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


class SAC:
    """Soft Actor-Critic agent: ``act``, ``update``, and state for resume and snapshots; with a
    sequence of seeds, a stack of independent agents (see the module docstring).

    Args:
        obs_dim, act_dim: flat observation and action sizes. Actions are in [-1, 1]; rescaling
            to the env's bounds is the env wrapper's job.
        config: hyper-parameters (:class:`SACConfig`), shared by every seed of a stack.
        seed: an int: one agent. It drives network init (on CPU, so the initial weights are the
            same on any device) and two private ``torch.Generator`` streams, one for ``update``
            and one for ``act``: acting more or less often never changes what the updates draw.
            A sequence of N ints: a stack of N agents, seed ``k`` initialised and drawing
            exactly as ``SAC(seed=seed[k])``.
        device: where networks, batches and generators live. Batches must already be there.

    Attributes: ``actor`` (:class:`Actor`), ``critic`` and ``target_critic`` (:class:`TwinQ`),
    ``log_alpha``, ``actor_opt``, ``critic_opt``, ``alpha_opt``, ``target_entropy``,
    ``n_seeds`` (1 for an int seed), ``stacked`` (whether ``seed`` was a sequence), ``seeds``.

    Pitfalls:
        * Determinism: same seed + same batches + same torch thread count -> bit-identical
          parameters on CPU. A different ``torch.set_num_threads`` may change the low bits (BLAS
          splits sums differently).
        * ``update`` returns detached tensors; ``.item()`` on them forces a sync (on GPU), so
          convert only when logging.
        * ``update`` writes gradients into fixed ``.grad`` buffers and steps the optimizers
          itself; it never builds an autograd graph. Parameters are updated in place: never
          replace a ``Parameter`` object (``load_state_dict`` copies into them).
        * ``config.compile=True`` wraps the update's arithmetic in ``torch.compile`` (a C++
          compiler is needed on CPU; the first update compiles). On CPU it measured no faster
          than the hand-written eager update (docs/sac.md), hence off by default. Not for a
          stack (a ValueError): its per-seed exactness is measured for the eager kernels only.
        * A stack updates all its seeds together. Each seed's Adam keeps its own step count, so
          seeds saved at different numbers of updates can still be stacked and stay exact.
    """

    def __init__(
        self,
        obs_dim: int,
        act_dim: int,
        config: SACConfig | None = None,
        seed: int | Sequence[int] = 0,
        device: str | torch.device = "cpu",
    ) -> None:
        if obs_dim <= 0 or act_dim <= 0:
            raise ValueError(f"obs_dim and act_dim must be positive, got {obs_dim}, {act_dim}")
        self.config = config = config if config is not None else SACConfig()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.device = torch.device(device)
        self.stacked = not isinstance(seed, numbers.Integral)
        self.seeds = tuple(int(s) for s in seed) if self.stacked else (int(seed),)
        self.n_seeds = n = len(self.seeds)
        self.seed = None if self.stacked else self.seeds[0]  # an int seed; see seeds
        if n == 0:
            raise ValueError("a stack needs at least one seed")
        if self.stacked and config.compile:
            raise ValueError("config.compile is for a single agent, not a stack of seeds")

        # Seed k: its own init generator (on CPU: no global RNG involved) builds its actor, then
        # its twin critic, exactly as an unstacked agent does; then the nets are stacked.
        actors, critics, update_gens, act_gens = [], [], [], []
        for s in self.seeds:
            init_seed, update_seed, act_seed = derive_seeds(s, 3)
            init_gen = torch.Generator().manual_seed(init_seed)
            actors.append(Actor(obs_dim, act_dim, config.hidden, init_gen))
            critics.append(TwinQ(obs_dim, act_dim, config.hidden, init_gen))
            update_gens.append(torch.Generator(self.device).manual_seed(update_seed))
            act_gens.append(torch.Generator(self.device).manual_seed(act_seed))
        self.actor = stack_nets(actors).to(self.device)
        self.critic = stack_nets(critics).to(self.device)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.log_alpha = nn.Parameter(  # 0-d for an int seed, as it always was
            torch.full((n,) if self.stacked else (), math.log(config.init_temperature),
                       device=self.device)
        )
        self.target_entropy = float(
            -act_dim if config.target_entropy is None else config.target_entropy
        )
        self._update_gens, self._act_gens = update_gens, act_gens
        if not self.stacked:
            self._update_gen, self._act_gen = update_gens[0], act_gens[0]

        # Fixed gradient buffers: update() writes them and the optimizers read them.
        actor_params, critic_params = list(self.actor.parameters()), list(self.critic.parameters())
        self._grad_slots = [(p, torch.zeros_like(p))
                            for p in (*actor_params, *critic_params, self.log_alpha)]
        # One Adam per network, stepping each seed's part of each stacked tensor as a tensor of
        # its own (views, seed-major): torch's fused CPU Adam rounds a tensor's vectorised body
        # and its scalar tail differently, so a seed's rows must be laid out as in an unstacked
        # agent (whose "views" are its parameters, whole). Adam is elementwise: N Adams exactly.
        grad_of = {id(p): g for p, g in self._grad_slots}
        opts = []
        for group, lr in ((actor_params, config.actor_lr), (critic_params, config.critic_lr),
                          ([self.log_alpha], config.alpha_lr)):
            views = stack_state.seed_views(group, n)
            grads = stack_state.seed_views([grad_of[id(p)] for p in group], n)
            self._grad_slots += list(zip(views, grads, strict=True))
            opts.append(make_adam(views, lr, config.betas))
        self.actor_opt, self.critic_opt, self.alpha_opt = opts
        for p, g in self._grad_slots:
            p.grad = g
        # Hot-path views, built once (they alias the parameters, so they follow in-place updates).
        self._actor_layers = self.actor.layers()
        self._critic_layers = self.critic.layers()
        self._target_layers = self.target_critic.layers()
        self._actor_grads = [(w.grad, b.grad) for w, b in self._actor_layers]
        self._critic_grads = [(w.grad, b.grad) for w, b in self._critic_layers]
        self._actor_detached = [(w.detach(), b.detach()) for w, b in self._actor_layers]
        self._log_alpha = self.log_alpha.detach().view(n)  # the seed axis, also for an int seed
        self._log_alpha_grad = self.log_alpha.grad.view(n)
        self._online_params = list(self.critic.parameters())
        self._target_params = list(self.target_critic.parameters())
        self._workspaces: dict[int, _Workspace] = {}

        self._critic_step = self._critic_grads_and_metrics
        self._actor_step = self._actor_grads_and_metrics
        if config.compile:
            self._critic_step = torch.compile(self._critic_step, dynamic=False)
            self._actor_step = torch.compile(self._actor_step, dynamic=False)

    def __deepcopy__(self, memo: dict[int, Any]) -> SAC:
        """A copy in the same state (networks, optimizers, generators, gradient buffers), built
        anew and loaded: the hot path's views must alias the copy's own parameters, and
        ``nn.Parameter``'s deepcopy clones."""
        seed = list(self.seeds) if self.stacked else self.seeds[0]
        other = type(self)(self.obs_dim, self.act_dim, copy.deepcopy(self.config, memo), seed,
                           self.device)
        other.load_state_dict(self.state_dict())
        with torch.no_grad():
            for (_, mine), (_, theirs) in zip(self._grad_slots, other._grad_slots, strict=True):
                theirs.copy_(mine)
        memo[id(self)] = other
        return other

    # --------------------------------------------------------------------------- acting
    @torch.inference_mode()
    def act(self, obs: np.ndarray, deterministic: bool = False) -> np.ndarray:
        """Action(s) in [-1, 1] as float32 NumPy: ``(act_dim,)`` for one obs, else ``(B, act_dim)``;
        a stack takes one observation per seed, ``(n_seeds, obs_dim)``, and returns
        ``(n_seeds, act_dim)``, row ``k`` from seed ``k``.

        ``deterministic=True`` gives ``tanh(mean)`` (evaluation); otherwise a sample from the
        (seed's) act generator (exploration).
        """
        # No copy for contiguous float32 input (from_numpy rejects negative strides, hence this).
        x = torch.from_numpy(np.ascontiguousarray(obs, dtype=np.float32))
        single = x.ndim == 1
        if self.stacked:
            if x.shape != (self.n_seeds, self.obs_dim):
                raise ValueError(f"a stack of {self.n_seeds} seeds acts on observations "
                                 f"({self.n_seeds}, {self.obs_dim}), got {tuple(x.shape)}")
            x = x.unsqueeze(1)  # (N, 1, obs_dim): one row per seed
        else:
            x = x.reshape(1, -1, self.obs_dim)  # a stack of one: (1, B, obs_dim)
        if self.device.type != "cpu":
            x = x.to(self.device, non_blocking=True)
        for w, b in self._actor_detached[:-1]:
            x = torch.baddbmm(b, x, w).relu_()
        w, b = self._actor_detached[-1]
        mean, log_std = split_head(torch.baddbmm(b, x, w))
        if deterministic:
            a = mean.tanh_()
        else:
            eps = torch.empty_like(mean)
            for eps_k, gen in zip(eps, self._act_gens, strict=True):
                eps_k.normal_(generator=gen)  # = torch.randn(eps_k.shape, generator=gen)
            a = eps.mul_(log_std.exp_()).add_(mean).tanh_()
        out = a.cpu().numpy()
        if self.stacked:
            return out[:, 0]
        return out[0, 0] if single else out[0]

    # --------------------------------------------------------------------------- learning
    def _unstacked(self, what: str) -> None:
        if self.stacked:
            raise ValueError(f"{what} is for an unstacked agent (SAC(seed=int)); for seed k of "
                             "a stack, build one from seed_state_dict(k)")

    @torch.no_grad()
    def critic_target(self, batch: Batch, generator: torch.Generator | None = None) -> torch.Tensor:
        """The critic regression target for ``batch``, shape ``(B,)``:

        ``y = r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * logp(a'|s'))``,
        ``a' ~ pi(.|s')``. ``terminated``, not ``done``: a time-limit transition bootstraps.

        For tests and diagnosis (``update`` computes the same inside its fused pass). ``a'`` is
        drawn from ``generator`` (default: a fresh one seeded 0), so calling this never shifts
        the agent's own random stream. Unstacked agents only.
        """
        self._unstacked("critic_target")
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
        Unstacked agents only (a stack's seed ``k`` is checked against its unstacked twin).
        """
        self._unstacked("losses")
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
            ws = _Workspace(self.n_seeds, batch_size, self.obs_dim, self.act_dim,
                            self.config.hidden, self.device)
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
        """Critic gradients into ``critic.*.grad``; returns per seed (critic loss, mean Q on the
        batch), each ``(N,)``. Inputs have the seed axis (``obs (N, B, obs_dim)``, ``alpha (N,)``)
        or, for an unstacked agent, not.

        Also runs the actor over ``[s'; s]``, leaving the ``s`` rows in ``ws`` for the actor
        step (the actor is not changed by the critic step).
        """
        n_seeds, batch = self.n_seeds, obs.shape[-2]
        obs, next_obs = obs.reshape(n_seeds, batch, -1), next_obs.reshape(n_seeds, batch, -1)
        action, eps_next = action.reshape(n_seeds, batch, -1), eps_next.reshape(n_seeds, batch, -1)
        reward, terminated = reward.reshape(n_seeds, batch), terminated.reshape(n_seeds, batch)
        alpha = alpha.reshape(n_seeds, 1)
        torch.cat((next_obs, obs), dim=1, out=ws.actor_in)
        out = mlp_forward_into(self._actor_layers, ws.actor_in, ws.actor_hidden, ws.actor_out)
        next_a, next_logp = squashed_sample(*split_head(out[:, :batch]), eps_next)

        # Target: y = r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * logp'),
        # the minimum over each seed's own pair.
        q_next = mlp_forward_into(
            self._target_layers, ws.critic_input(next_obs, next_a), ws.critic_hidden,
            ws.critic_out,
        ).view(n_seeds, 2, batch).amin(1)
        y = reward + self.config.gamma * (1.0 - terminated) * (q_next - alpha * next_logp)

        # Loss per seed 0.5 * (MSE_1 + MSE_2), as SB3 (Adam makes the overall scale irrelevant).
        q = mlp_forward_into(
            self._critic_layers, ws.critic_input(obs, action), ws.critic_hidden, ws.critic_out
        )
        diff = q.view(n_seeds, 2, batch) - y.unsqueeze(1)
        critic_loss = 0.5 * diff.square().mean(-1).sum(-1)
        q_mean = q.view(n_seeds, 2 * batch).mean(-1)
        d_q = diff.mul_(1.0 / batch).view(2 * n_seeds, batch, 1)  # dLoss/dq
        mlp_backward(
            self._critic_layers,
            ws.critic_in,
            ws.critic_hidden,
            d_q,
            ws.critic_d_hidden,
            grads=self._critic_grads,
            grad0_t=ws.critic_grad0_t,
        )
        return critic_loss, q_mean

    def _actor_grads_and_metrics(
        self, ws: _Workspace, obs: torch.Tensor, alpha: torch.Tensor, eps: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Actor gradients into ``actor.*.grad`` for ``E[alpha * logp(a|s) - min_i Q_i(s, a)]``,
        through the critics as they are *after* this update's critic step (as SB3 and CleanRL).
        Returns per seed (actor loss, ``E[logp]``). No critic weight gradient is computed."""
        n_seeds, batch, obs_dim = self.n_seeds, obs.shape[-2], self.obs_dim
        obs, eps = obs.reshape(n_seeds, batch, obs_dim), eps.reshape(n_seeds, batch, -1)
        alpha = alpha.reshape(n_seeds, 1)
        out = ws.actor_out[:, batch:]  # the actor's output on s, from the critic step's pass
        mean, raw_log_std = out.chunk(2, dim=-1)
        log_std = raw_log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)
        a, logp = squashed_sample(mean, log_std, eps)

        q = mlp_forward_into(
            self._critic_layers, ws.critic_input(obs, a), ws.critic_hidden, ws.critic_out
        ).view(n_seeds, 2, batch)
        first = q[:, 0] <= q[:, 1]  # which critic of the pair is the minimum (a tie: the first)
        actor_loss = (alpha * logp - torch.where(first, q[:, 0], q[:, 1])).mean(-1)

        # dLoss/dq: -1/B on the minimum critic, 0 on the other. Back through the critics to
        # their input only (d_x), then to the action: the pair's two gradients add up.
        d_q = torch.stack((first, ~first), dim=1).to(q.dtype).mul_(-1.0 / batch)
        mlp_backward(
            self._critic_layers,
            ws.critic_in,
            ws.critic_hidden,
            d_q.view(2 * n_seeds, batch, 1),
            ws.critic_d_hidden,
            d_x=ws.critic_d_in,
        )
        d_a = ws.critic_d_in.view(n_seeds, 2, batch, -1)[..., obs_dim:].sum(1)

        # Through the squashed Gaussian, with c = alpha / B = dLoss/dlogp for each sample:
        #   a = tanh(u):             da/du = 1 - a^2,  d(logp)/du = +2a (from -log(1 - a^2))
        #   u = mean + std * eps:    du/dmean = 1,     du/dlog_std = std * eps
        #   logp's explicit -log_std term:             d(logp)/dlog_std = -1
        #   clamp:                   the gradient passes only inside [LOG_STD_MIN, LOG_STD_MAX]
        c = alpha.unsqueeze(-1) * (1.0 / batch)
        d_u = d_a * (1.0 - a.square()) + 2.0 * c * a
        inside = (raw_log_std >= LOG_STD_MIN) & (raw_log_std <= LOG_STD_MAX)
        d_log_std = (d_u * log_std.exp() * eps - c) * inside
        d_out = torch.cat((d_u, d_log_std), dim=-1)
        mlp_backward(
            self._actor_layers,
            ws.actor_in[:, batch:],
            ws.actor_hidden_s,
            d_out,
            ws.actor_d_hidden,
            grads=self._actor_grads,
            grad0_t=ws.actor_grad0_t,
        )
        return actor_loss, logp.mean(-1)

    @torch.no_grad()
    def update(self, batch: Batch) -> dict[str, torch.Tensor]:
        """One SAC gradient step: critics, actor, temperature, then the target critics.

        Returns detached tensors: ``critic_loss, actor_loss, alpha_loss, alpha`` (the value
        used in this step's losses, i.e. before the temperature step), ``entropy`` (minus the
        mean log-prob of the policy's actions on ``batch.obs``) and ``q_mean`` (mean of both
        critics on the batch's actions, before the step); 0-d for an unstacked agent.

        A stack takes a batch whose every field has the seed axis first (``obs (N, B,
        obs_dim)``, ``reward (N, B)``, ...; seed ``k`` learns from row ``k``) and returns each
        metric as an ``(N,)`` tensor, entry ``k`` seed ``k``'s.
        """
        obs, action, reward, next_obs, terminated = batch
        n_seeds = self.n_seeds
        if obs.ndim != (3 if self.stacked else 2) or (self.stacked and len(obs) != n_seeds):
            axes = f"({n_seeds}, B, obs_dim)" if self.stacked else "(B, obs_dim)"
            raise ValueError(f"expected a batch of observations {axes}, got {tuple(obs.shape)}")
        ws = self._workspace(obs.shape[-2])
        # Draw all noise up front, in a fixed order, from each seed's own generator.
        for k, gen in enumerate(self._update_gens):
            ws.eps_next[k].normal_(generator=gen)  # = torch.randn(..., generator=gen)
            ws.eps[k].normal_(generator=gen)
        for p, g in self._grad_slots:  # re-attach: someone may have called zero_grad()
            p.grad = g
        alpha = self._log_alpha.exp()  # this step's temperatures, for both losses

        critic_loss, q_mean = self._critic_step(
            ws, obs, action, reward, next_obs, terminated, alpha, ws.eps_next
        )
        self.critic_opt.step()

        actor_loss, logp_mean = self._actor_step(ws, obs, alpha, ws.eps)
        self.actor_opt.step()

        # Temperature: the log_alpha variant (as SB3), loss -(log_alpha * (logp + H_target)),
        # whose gradient -(E[logp] + H_target) is written directly: alpha falls while the
        # entropy -E[logp] is above the target and rises below it.
        entropy_gap = logp_mean + self.target_entropy
        self._log_alpha_grad.copy_(-entropy_gap)
        alpha_loss = -self._log_alpha * entropy_gap
        self.alpha_opt.step()

        # Target critics: targ <- (1 - tau) * targ + tau * online, one multi-tensor lerp.
        torch._foreach_lerp_(self._target_params, self._online_params, self.config.tau)

        metrics = {
            "critic_loss": critic_loss,
            "actor_loss": actor_loss,
            "alpha_loss": alpha_loss,
            "alpha": alpha,
            "entropy": -logp_mean,
            "q_mean": q_mean,
        }
        return metrics if self.stacked else {k: v[0] for k, v in metrics.items()}

    # --------------------------------------------------------------------------- state
    def _stack_state(self) -> dict[str, Any]:
        """The whole state with the seed axis on every tensor (live references), as
        :mod:`mintime.agents.stack_state` converts it."""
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
            "update_gen": [g.get_state() for g in self._update_gens],
            "act_gen": [g.get_state() for g in self._act_gens],
        }

    def _seed_index(self, k: int) -> int:
        if not 0 <= k < self.n_seeds:
            raise IndexError(f"seed index {k} of a stack of {self.n_seeds}")
        return k

    def seed_state_dict(self, k: int) -> dict[str, Any]:
        """Seed ``k``'s state (its position in ``seeds``) exactly as an unstacked agent's
        :meth:`state_dict`, in fresh tensors: ``SAC(seed=...).load_state_dict`` of it continues
        as seed ``k`` would."""
        return stack_state.unstack(self._stack_state(), self.n_seeds, self._seed_index(k))

    def seed_policy_state_dict(self, k: int) -> dict[str, Any]:
        """Seed ``k``'s :meth:`policy_state_dict` (:meth:`from_policy_state_dict` rebuilds it)."""
        return stack_state.unstack(self._stack_state(), self.n_seeds, self._seed_index(k),
                                   stack_state.POLICY_KEYS)

    def load_seed_state_dicts(self, states: Sequence[dict[str, Any]]) -> None:
        """Load N ordinary (unstacked) states (:meth:`state_dict`), one per seed in order, with
        optimizer moments and generators. A ``UserError`` (and nothing changed) if they do not
        fit: other dims or sizes, or seeds at different numbers of updates."""
        stacked = stack_state.stack(states, self._stack_state())
        self.actor.load_state_dict(stacked["actor"])  # copies into the parameters
        self.critic.load_state_dict(stacked["critic"])
        self.target_critic.load_state_dict(stacked["target_critic"])
        with torch.no_grad():
            self.log_alpha.copy_(stacked["log_alpha"])
        self.actor_opt.load_state_dict(stacked["actor_opt"])
        self.critic_opt.load_state_dict(stacked["critic_opt"])
        self.alpha_opt.load_state_dict(stacked["alpha_opt"])
        for gens, key in ((self._update_gens, "update_gen"), (self._act_gens, "act_gen")):
            for gen, gen_state in zip(gens, stacked[key], strict=True):
                gen.set_state(gen_state.cpu())

    def state_dict(self) -> dict[str, Any]:
        """Everything to resume exactly (networks, log_alpha, optimizers, generators), in fresh
        tensors. A stack's is ``{"stack": [seed_state_dict(k) for each seed k]}``."""
        if self.stacked:
            return {"stack": [self.seed_state_dict(k) for k in range(self.n_seeds)]}
        return self.seed_state_dict(0)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict` in place (parameters are copied into, never replaced)."""
        self.load_seed_state_dicts(state["stack"] if self.stacked else [state])

    def policy_state_dict(self) -> dict[str, Any]:
        """A snapshot for later evaluation: actor and critics, config and dims (no optimizers).
        A stack has one per seed: :meth:`seed_policy_state_dict`."""
        if self.stacked:
            raise ValueError("a stack has one policy per seed: seed_policy_state_dict(k)")
        return self.seed_policy_state_dict(0)

    @classmethod
    def from_policy_state_dict(cls, state: dict[str, Any], device: str | torch.device = "cpu"):
        """Rebuild an agent able to act (and to be inspected) from :meth:`policy_state_dict`."""
        known = {f.name for f in fields(SACConfig)}
        config = SACConfig(**{k: v for k, v in state["config"].items() if k in known})
        config.compile = False  # an evaluation agent never updates
        agent = cls(state["obs_dim"], state["act_dim"], config, device=device)
        agent.actor.load_state_dict(stack_state.like(state["actor"], agent.actor.state_dict()))
        agent.critic.load_state_dict(state["critic"])
        agent.target_critic.load_state_dict(state["critic"])
        with torch.no_grad():
            agent.log_alpha.copy_(state["log_alpha"])
        return agent
