"""Behaviour of the SAC agent (src/mintime/agents/sac.py)."""

from __future__ import annotations

import copy
import io
import math

import numpy as np
import pytest
import torch
from torch.distributions import Normal, TanhTransform

from mintime.agents.sac import SAC, SACConfig, mlp_forward, squashed_sample, twin_q_forward
from mintime.errors import UserError
from mintime.replay import Batch

OBS, ACT = 6, 2
SMALL = SACConfig(hidden=(64, 64))  # for tests where the width is irrelevant (speed)


def make_batch(n: int = 32, seed: int = 0, terminated: float | None = None) -> Batch:
    g = torch.Generator().manual_seed(seed)
    term = (
        (torch.rand(n, generator=g) < 0.3).float()
        if terminated is None
        else torch.full((n,), float(terminated))
    )
    return Batch(
        obs=torch.randn(n, OBS, generator=g),
        action=torch.rand(n, ACT, generator=g) * 2 - 1,
        reward=torch.randn(n, generator=g),
        next_obs=torch.randn(n, OBS, generator=g),
        terminated=term,
    )


def params(agent: SAC) -> list[torch.Tensor]:
    nets = (agent.actor, agent.critic, agent.target_critic)
    return [p.detach().clone() for net in nets for p in net.parameters()] + [
        agent.log_alpha.detach().clone()
    ]


def normal_cdf(x: np.ndarray) -> np.ndarray:
    return 0.5 * (1.0 + np.vectorize(math.erf)(x / math.sqrt(2.0)))


# ---------------------------------------------------------------------------- initial policy
def test_initial_policy_is_exactly_tanh_standard_normal() -> None:
    agent = SAC(OBS, ACT, SACConfig(), seed=3)  # the paper's width: the claim is about it
    obs = torch.randn(512, OBS) * 10.0
    mean, log_std = agent.actor(obs)
    assert torch.equal(mean, torch.zeros_like(mean))
    assert torch.equal(log_std.exp(), torch.ones_like(log_std))

    # Sampled actions are tanh(N(0, 1)) per dimension: KS test of atanh(a) against N(0, 1).
    n = 4000
    actions = agent.act(np.random.default_rng(0).normal(size=(n, OBS)) * 10.0)
    assert actions.shape == (n, ACT) and actions.dtype == np.float32
    assert np.all(np.abs(actions) <= 1.0)
    for d in range(ACT):
        u = np.sort(np.arctanh(actions[:, d].astype(np.float64)))
        cdf = normal_cdf(u)
        ks = max(np.max(np.arange(1, n + 1) / n - cdf), np.max(cdf - np.arange(n) / n))
        assert ks < 1.95 / math.sqrt(n)  # 0.1% critical value: a wrong std fails by far
    # The two action dimensions are independent draws.
    assert abs(np.corrcoef(np.arctanh(actions.astype(np.float64)).T)[0, 1]) < 0.1


# ---------------------------------------------------------------------------- log-prob
def test_log_prob_matches_torch_distributions() -> None:
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(1000, 3, generator=g, dtype=torch.float64)
    log_std = torch.rand(1000, 3, generator=g, dtype=torch.float64) * 2 - 1.5
    eps = torch.randn(1000, 3, generator=g, dtype=torch.float64)
    a, logp = squashed_sample(mean, log_std, eps)
    u = mean + log_std.exp() * eps
    ref = (
        Normal(mean, log_std.exp()).log_prob(u) - TanhTransform().log_abs_det_jacobian(u, a)
    ).sum(-1)
    torch.testing.assert_close(a, torch.tanh(u))
    torch.testing.assert_close(logp, ref, rtol=1e-6, atol=1e-6)
    # Same in float32, the training dtype.
    _, logp32 = squashed_sample(mean.float(), log_std.float(), eps.float())
    torch.testing.assert_close(logp32, ref.float(), rtol=1e-4, atol=1e-4)


def test_log_prob_stays_finite_where_the_naive_formula_overflows() -> None:
    mean = torch.tensor([[15.0, -20.0]])
    log_std = torch.zeros(1, 2)
    eps = torch.zeros(1, 2)
    a, logp = squashed_sample(mean, log_std, eps)
    naive = (Normal(0.0, 1.0).log_prob(eps) - torch.log(1 - a.square())).sum(-1)
    assert not torch.isfinite(naive).all()  # tanh(15) == 1 in float32: log(0)
    assert torch.isfinite(logp).all()
    # log(1 - tanh(u)^2) ~ 2 * (log 2 - |u|) for large |u|.
    expected = -2 * 0.5 * math.log(2 * math.pi) - 2 * (2 * math.log(2) - 35.0)
    assert logp.item() == pytest.approx(expected, rel=1e-5)


def test_deterministic_act_is_tanh_of_mean_and_in_bounds() -> None:
    agent = SAC(OBS, ACT, SMALL, seed=1)
    with torch.no_grad():  # a non-trivial policy head, with means far outside [-1, 1]
        agent.actor.weights[-1].normal_(0.0, 3.0, generator=torch.Generator().manual_seed(1))
    obs = np.random.default_rng(1).normal(size=(64, OBS)).astype(np.float32)
    mean, _ = agent.actor(torch.from_numpy(obs))
    expected = torch.tanh(mean).detach().numpy()
    got = agent.act(obs, deterministic=True)
    np.testing.assert_array_equal(got, expected)
    assert got.dtype == np.float32 and np.abs(got).max() <= 1.0 and np.abs(got).max() > 0.9
    one = agent.act(obs[5], deterministic=True)
    assert one.shape == (ACT,)
    np.testing.assert_allclose(one, expected[5], rtol=0, atol=1e-6)
    np.testing.assert_allclose(agent.act(obs[::-1], True), expected[::-1], rtol=0, atol=1e-6)
    # float64 input is accepted; stochastic actions are in bounds and differ from the mean.
    stoch = agent.act(obs.astype(np.float64))
    assert stoch.dtype == np.float32 and np.abs(stoch).max() <= 1.0
    assert not np.allclose(stoch, got)


# ---------------------------------------------------------------------------- critic target
def test_critic_target_uses_one_minus_terminated() -> None:
    agent = SAC(OBS, ACT, SMALL, seed=2)
    done = make_batch(terminated=1.0)
    torch.testing.assert_close(agent.critic_target(done), done.reward, rtol=0, atol=0)

    live = make_batch(terminated=0.0)
    gen = torch.Generator().manual_seed(7)
    y = agent.critic_target(live, generator=copy.deepcopy(gen))
    # Reference computed here from the definition, with the same noise.
    eps = torch.randn(live.obs.shape[0], ACT, generator=gen)
    with torch.no_grad():
        mean, log_std = agent.actor(live.next_obs)
        a, logp = squashed_sample(mean, log_std, eps)
        q = agent.target_critic(live.next_obs, a).min(dim=0).values
        ref = live.reward + 0.99 * (q - 0.1 * logp)
    torch.testing.assert_close(y, ref, rtol=1e-6, atol=1e-6)
    assert not torch.allclose(y, live.reward)
    # A timeout (truncated, not terminated) bootstraps: the buffer's terminated=0 is what counts.


def test_critic_target_does_not_consume_the_agents_random_stream() -> None:
    a, b = SAC(OBS, ACT, SMALL, seed=4), SAC(OBS, ACT, SMALL, seed=4)
    a.critic_target(make_batch())
    batch = make_batch(seed=1)
    a.update(batch)
    b.update(batch)
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))


# ---------------------------------------------------------------------------- update mechanics
def test_polyak_target_update() -> None:
    agent = SAC(OBS, ACT, SMALL, seed=5)
    for i in range(3):  # make online and target differ first
        agent.update(make_batch(seed=i))
    old_target = [p.detach().clone() for p in agent.target_critic.parameters()]
    agent.update(make_batch(seed=10))
    for old, new_t, online in zip(
        old_target, agent.target_critic.parameters(), agent.critic.parameters(), strict=True
    ):
        torch.testing.assert_close(new_t, 0.995 * old + 0.005 * online, rtol=0, atol=1e-6)
        assert not torch.equal(new_t, old)
    assert not any(p.requires_grad for p in agent.target_critic.parameters())


@pytest.mark.parametrize("batch_size", [32, 7])
def test_update_gradients_match_autograd(batch_size) -> None:
    """update's hand-written backward pass against autograd on SAC.losses, the textbook
    formulation, with the same noise."""
    agent = SAC(OBS, ACT, SMALL, seed=6)
    for i in range(3):  # a non-trivial state: the actor head is no longer zero, alpha moved
        agent.update(make_batch(n=batch_size, seed=i))
    with torch.no_grad():  # push some log_std outside the clamp range: its gradient must be 0
        agent.actor.biases[-1][..., ACT] = 5.0
    before = copy.deepcopy(agent)
    gen = copy.deepcopy(agent._update_gen)  # the noise this update will draw
    batch = make_batch(n=batch_size, seed=10)
    metrics = agent.update(batch)
    alpha = before.log_alpha.detach().exp()
    tol = dict(rtol=1e-4, atol=1e-6)

    # Critics: the gradient of the critic loss alone (the actor step adds nothing to it).
    ref = before.losses(batch, generator=copy.deepcopy(gen))
    critic_loss = ref["critic_loss"]
    expected = torch.autograd.grad(critic_loss, list(before.critic.parameters()))
    for p, g in zip(agent.critic.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, g, **tol)
    torch.testing.assert_close(metrics["critic_loss"], critic_loss.detach(), **tol)
    q_mean = before.critic(batch.obs, batch.action).mean().detach()
    torch.testing.assert_close(metrics["q_mean"], q_mean, **tol)
    torch.testing.assert_close(ref["q_mean"], q_mean, **tol)
    torch.testing.assert_close(ref["alpha"], alpha)

    # Actor: through the critics *after* their step (agent.critic now), from the old actor:
    # the losses of an agent holding the old actor and the stepped critics.
    mid = copy.deepcopy(before)
    mid.critic.load_state_dict(agent.critic.state_dict())
    ref = mid.losses(batch, generator=copy.deepcopy(gen))
    actor_loss = ref["actor_loss"]
    expected = torch.autograd.grad(actor_loss, list(mid.actor.parameters()))
    for p, g in zip(agent.actor.parameters(), expected, strict=True):
        torch.testing.assert_close(p.grad, g, **tol)
    assert torch.equal(agent.actor.weights[-1].grad[..., ACT], torch.zeros(1, 64))  # clamped
    torch.testing.assert_close(metrics["actor_loss"], actor_loss.detach(), **tol)
    torch.testing.assert_close(metrics["entropy"], ref["entropy"], **tol)

    # Temperature: d/dlog_alpha of -(log_alpha * (logp + target_entropy)).mean().
    alpha_loss = ref["alpha_loss"]
    (expected,) = torch.autograd.grad(alpha_loss, [mid.log_alpha])
    torch.testing.assert_close(agent.log_alpha.grad, expected, **tol)
    torch.testing.assert_close(metrics["alpha_loss"], alpha_loss.detach(), **tol)
    torch.testing.assert_close(metrics["alpha"], alpha)

    # And the optimizers applied exactly those gradients (one Adam step from `before`).
    ref_opt = torch.optim.Adam(before.critic.parameters(), lr=3e-4, betas=(0.9, 0.999))
    ref_opt.load_state_dict(before.critic_opt.state_dict())
    for p, g in zip(before.critic.parameters(), agent.critic.parameters(), strict=True):
        p.grad = g.grad.clone()
    ref_opt.step()
    for p, q in zip(before.critic.parameters(), agent.critic.parameters(), strict=True):
        torch.testing.assert_close(p, q, rtol=0, atol=1e-6)


def test_losses_are_the_textbook_ones_and_leave_the_agent_alone() -> None:
    """SAC.losses computed from the definitions here, with the same noise; calling it changes
    neither the agent's parameters nor its random stream."""
    agent = SAC(OBS, ACT, SMALL, seed=15)
    for i in range(2):
        agent.update(make_batch(seed=i))
    twin = copy.deepcopy(agent)
    batch = make_batch(seed=3)
    gen = torch.Generator().manual_seed(5)
    out = agent.losses(batch, generator=copy.deepcopy(gen))
    assert set(out) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    eps_next, eps = torch.randn(32, ACT, generator=gen), torch.randn(32, ACT, generator=gen)
    alpha = agent.log_alpha.detach().exp()
    with torch.no_grad():
        next_a, next_logp = squashed_sample(*agent.actor(batch.next_obs), eps_next)
        q_next = agent.target_critic(batch.next_obs, next_a).amin(0)
        y = batch.reward + 0.99 * (1 - batch.terminated) * (q_next - alpha * next_logp)
        q = agent.critic(batch.obs, batch.action)
        a, logp = squashed_sample(*agent.actor(batch.obs), eps)
        actor_loss = (alpha * logp - agent.critic(batch.obs, a).min(dim=0).values).mean()
    torch.testing.assert_close(out["critic_loss"], 0.5 * ((q - y) ** 2).mean(-1).sum())
    torch.testing.assert_close(out["actor_loss"], actor_loss)
    alpha_loss = -(agent.log_alpha * (logp + agent.target_entropy)).mean()
    torch.testing.assert_close(out["alpha_loss"], alpha_loss)
    torch.testing.assert_close(out["entropy"], -logp.mean())
    assert out["critic_loss"].requires_grad and out["actor_loss"].requires_grad
    assert all(torch.equal(x, y) for x, y in zip(params(agent), params(twin), strict=True))
    batch = make_batch(seed=4)
    agent.update(batch)
    twin.update(batch)
    assert all(torch.equal(x, y) for x, y in zip(params(agent), params(twin), strict=True))


def test_actor_step_leaves_critic_gradients_and_weights_alone() -> None:
    agent = SAC(OBS, ACT, SMALL, seed=6)
    for i in range(2):
        agent.update(make_batch(seed=i))
    batch = make_batch(seed=5)
    ws = agent._workspace(32)
    alpha = agent.log_alpha.detach().exp()
    eps_next, eps = torch.randn(32, ACT), torch.randn(32, ACT)
    with torch.no_grad():
        agent._critic_step(ws, *batch, alpha, eps_next)
        critic_grads = [p.grad.clone() for p in agent.critic.parameters()]
        critic_params = [p.detach().clone() for p in agent.critic.parameters()]
        actor_grads = [p.grad.clone() for p in agent.actor.parameters()]
        agent._actor_step(ws, batch.obs, alpha, eps)
    for p, g, w in zip(agent.critic.parameters(), critic_grads, critic_params, strict=True):
        assert torch.equal(p.grad, g) and torch.equal(p, w)
    assert all(
        not torch.equal(p.grad, g)
        for p, g in zip(agent.actor.parameters(), actor_grads, strict=True)
    )


def test_critic_loss_decreases_on_a_fixed_regression_batch() -> None:
    agent = SAC(OBS, ACT, SACConfig(hidden=(128, 128)), seed=7)
    batch = make_batch(n=64, terminated=1.0)  # target == reward: plain regression
    losses = [agent.update(batch)["critic_loss"] for _ in range(300)]
    assert losses[-1] < 0.05 * losses[0]
    assert losses[150] < losses[0]
    q = twin_q_forward(agent.critic.layers(), batch.obs, batch.action).detach()
    assert ((q - batch.reward) ** 2).mean(dim=1).max() < 0.05  # both critics fit the rewards


@pytest.mark.parametrize(("target_entropy", "direction"), [(None, -1), (5.0, +1)])
def test_temperature_moves_toward_target_entropy(target_entropy, direction) -> None:
    # The initial policy's entropy is ~1.1 nats for 2 dims: above the default target -2, so
    # alpha must fall; below an (unreachable) target of 5, so alpha must rise.
    agent = SAC(OBS, ACT, SACConfig(hidden=(64, 64), target_entropy=target_entropy), seed=8)
    alphas = [agent.update(make_batch(seed=i))["alpha"] for i in range(20)]
    alphas.append(agent.log_alpha.exp().detach())
    assert alphas[0] == pytest.approx(0.1)
    steps = torch.stack(alphas).diff()
    assert (torch.sign(steps) == direction).all()


def test_update_metrics_are_detached_scalars() -> None:
    agent = SAC(OBS, ACT, SMALL, seed=9)
    metrics = agent.update(make_batch())
    assert set(metrics) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "q_mean"}
    for v in metrics.values():
        assert isinstance(v, torch.Tensor) and v.ndim == 0 and not v.requires_grad
        assert torch.isfinite(v)
    assert metrics["alpha"].item() == pytest.approx(0.1)
    assert 0.5 < metrics["entropy"].item() < 1.7  # 2 * ~0.55 nats for tanh(N(0, 1))


# ---------------------------------------------------------------------------- determinism, state
def test_same_seed_same_batches_gives_bit_identical_parameters() -> None:
    a, b, c = (SAC(OBS, ACT, SMALL, seed=s) for s in (11, 11, 12))
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))
    assert not all(torch.equal(x, y) for x, y in zip(params(a), params(c), strict=True))
    b.act(np.zeros(OBS))  # acting draws from a separate stream: updates are unaffected
    for i in range(5):
        batch = make_batch(seed=i)
        ma, mb = a.update(batch), b.update(batch)
        assert all(torch.equal(ma[k], mb[k]) for k in ma)
    assert all(torch.equal(x, y) for x, y in zip(params(a), params(b), strict=True))


def test_agent_leaves_the_global_rng_alone() -> None:
    torch.manual_seed(123)
    state = torch.get_rng_state()
    agent = SAC(OBS, ACT, SMALL, seed=0)
    agent.update(make_batch())
    agent.act(np.zeros(OBS))
    assert torch.equal(torch.get_rng_state(), state)


def test_save_load_resume_is_exact() -> None:
    batches = [make_batch(seed=i) for i in range(8)]
    straight = SAC(OBS, ACT, SMALL, seed=13)
    for b in batches[:4]:
        straight.update(b)
    straight.act(np.zeros(OBS))
    buf = io.BytesIO()
    torch.save(straight.state_dict(), buf)
    for b in batches[4:]:
        straight.update(b)
    acts_straight = straight.act(np.ones((3, OBS)))

    buf.seek(0)
    resumed = SAC(OBS, ACT, SMALL, seed=99)  # another seed: everything must come from the file
    resumed.load_state_dict(torch.load(buf))  # weights_only=True works: tensors and plain data
    for b in batches[4:]:
        resumed.update(b)
    assert all(torch.equal(x, y) for x, y in zip(params(straight), params(resumed), strict=True))
    np.testing.assert_array_equal(resumed.act(np.ones((3, OBS))), acts_straight)
    opt_s, opt_r = straight.critic_opt, resumed.critic_opt
    pairs = zip(opt_s.param_groups[0]["params"], opt_r.param_groups[0]["params"], strict=True)
    for ps, pr in pairs:
        assert torch.equal(opt_s.state[ps]["exp_avg_sq"], opt_r.state[pr]["exp_avg_sq"])


def test_loads_the_earlier_development_layout() -> None:
    # Runs started with the first version of this file saved the actor as plain 2-D layers and
    # the target critic under "critic_target"; their checkpoints and snapshots must still load.
    agent = SAC(OBS, ACT, SMALL, seed=3)
    for i in range(3):
        agent.update(make_batch(seed=i))
    state = copy.deepcopy(agent.state_dict())
    flat = {
        k: v.reshape(v.shape[1:]) if k.startswith("weights") else v.reshape(-1)
        for k, v in state["actor"].items()
    }
    state["actor"] = flat
    state["critic_target"] = state.pop("target_critic")
    for st in state["actor_opt"]["state"].values():
        for k in ("exp_avg", "exp_avg_sq"):
            st[k] = st[k].reshape(-1, st[k].shape[-1]).squeeze(0)
    resumed = SAC(OBS, ACT, SMALL, seed=0)
    resumed.load_state_dict(state)
    assert all(torch.equal(x, y) for x, y in zip(params(agent), params(resumed), strict=True))
    batch = make_batch(seed=9)
    agent.update(batch)
    resumed.update(batch)
    assert all(torch.equal(x, y) for x, y in zip(params(agent), params(resumed), strict=True))
    snap = agent.policy_state_dict()
    snap["actor"] = {k: v.reshape(flat[k].shape) for k, v in snap["actor"].items()}
    obs = np.random.default_rng(0).normal(size=(4, OBS))
    np.testing.assert_array_equal(
        SAC.from_policy_state_dict(snap).act(obs, True), agent.act(obs, True)
    )


def test_load_state_dict_rejects_other_dims() -> None:
    state = SAC(OBS, ACT, SMALL).state_dict()
    with pytest.raises(UserError, match="obs_dim"):
        SAC(OBS + 1, ACT, SMALL).load_state_dict(state)


def test_policy_snapshot_round_trip_acts_identically() -> None:
    agent = SAC(OBS, ACT, SMALL, seed=14)
    for i in range(3):
        agent.update(make_batch(seed=i))
    buf = io.BytesIO()
    torch.save(agent.policy_state_dict(), buf)
    buf.seek(0)
    snap = torch.load(buf)
    assert "actor_opt" not in snap and "update_gen" not in snap
    clone = SAC.from_policy_state_dict(snap)
    assert clone.config == agent.config
    obs = np.random.default_rng(0).normal(size=(16, OBS))
    np.testing.assert_array_equal(clone.act(obs, True), agent.act(obs, True))
    q_a = agent.critic(torch.ones(1, OBS), torch.zeros(1, ACT))
    q_c = clone.critic(torch.ones(1, OBS), torch.zeros(1, ACT))
    assert torch.equal(q_a, q_c)
    # Later updates to the agent do not leak into an earlier snapshot.
    agent.update(make_batch(seed=5))
    assert not np.array_equal(clone.act(obs, True), agent.act(obs, True))


# ---------------------------------------------------------------------------- config
def test_config_defaults_are_the_papers() -> None:
    c = SACConfig()
    assert c.hidden == (512, 512) and c.betas == (0.9, 0.999) and c.gamma == 0.99
    assert c.actor_lr == c.critic_lr == c.alpha_lr == 3e-4
    assert c.tau == 0.005 and c.init_temperature == 0.1 and not c.compile
    agent = SAC(OBS, ACT, c)
    assert agent.target_entropy == -ACT
    assert [tuple(w.shape) for w in agent.actor.weights] == [
        (1, OBS, 512),
        (1, 512, 512),
        (1, 512, 4),
    ]
    assert [tuple(w.shape) for w in agent.critic.weights] == [
        (2, OBS + ACT, 512),
        (2, 512, 512),
        (2, 512, 1),
    ]
    # The two critics start different (independent init), the target equal to the online.
    assert not torch.equal(agent.critic.weights[1][0], agent.critic.weights[1][1])
    assert all(
        torch.equal(p, q)
        for p, q in zip(agent.critic.parameters(), agent.target_critic.parameters(), strict=True)
    )
    for opt in (agent.actor_opt, agent.critic_opt, agent.alpha_opt):
        assert opt.param_groups[0]["lr"] == 3e-4 and opt.param_groups[0]["betas"] == (0.9, 0.999)
    assert SACConfig(hidden=[256, 128]).hidden == (256, 128)  # YAML lists are accepted


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"actor_lr": 0.0}, "actor_lr"),
        ({"critic_lr": -1e-3}, "critic_lr"),
        ({"alpha_lr": float("nan")}, "alpha_lr"),
        ({"gamma": 0.0}, "gamma"),
        ({"gamma": 1.01}, "gamma"),
        ({"tau": 0.0}, "tau"),
        ({"tau": 1.5}, "tau"),
        ({"init_temperature": 0.0}, "init_temperature"),
        ({"hidden": ()}, "hidden"),
        ({"hidden": (512, 0)}, "hidden"),
        ({"hidden": (512, -3)}, "hidden"),
        ({"betas": (0.9, 1.0)}, "betas"),
    ],
)
def test_config_validation(kwargs, match) -> None:
    with pytest.raises(UserError, match=match):
        SACConfig(**kwargs)


def test_config_edges_are_accepted() -> None:
    SACConfig(gamma=1.0, tau=1.0)  # both closed at 1


def test_stacked_forward_is_per_net_linear_relu() -> None:
    agent = SAC(OBS, ACT, SMALL)
    obs, act = torch.randn(5, OBS), torch.rand(5, ACT)
    q = agent.critic(obs, act)
    x = torch.cat((obs, act), -1)
    for i in range(2):  # critic i alone, as nn.Linear-style layers
        h = x
        for layer, (w, b) in enumerate(agent.critic.layers()):
            h = h @ w[i] + b[i, 0]
            h = h.relu() if layer < 2 else h
        torch.testing.assert_close(q[i], h[:, 0])
    assert mlp_forward(agent.critic.layers(), x.unsqueeze(0)).shape == (2, 5, 1)
