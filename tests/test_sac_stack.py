"""N SAC seeds as one stack (src/mintime/agents/sac.py, src/mintime/agents/stack_state.py):
seed k of ``SAC(seed=seeds)`` is ``SAC(seed=seeds[k])``, bit for bit."""

from __future__ import annotations

import copy
import io

import numpy as np
import pytest
import torch

from mintime.agents.sac import SAC, SACConfig
from mintime.errors import UserError
from mintime.replay import Batch

OBS, ACT, B = 5, 2, 16
SMALL = SACConfig(hidden=(32, 32))
SEEDS = [3, 11, 4]


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Tiny products gain nothing from threads, and on a busy machine two OpenMP threads were
    many times slower than one (spinning workers); the equalities hold at either count."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def stacked_batch(n: int, seed: int, act_dim: int = ACT) -> Batch:
    """A batch with the seed axis first: every field (n, B, ...)."""
    g = torch.Generator().manual_seed(seed)
    return Batch(
        obs=torch.randn(n, B, OBS, generator=g),
        action=torch.rand(n, B, act_dim, generator=g) * 2 - 1,
        reward=torch.randn(n, B, generator=g),
        next_obs=torch.randn(n, B, OBS, generator=g),
        terminated=(torch.rand(n, B, generator=g) < 0.3).float(),
    )


def row(batch: Batch, k: int) -> Batch:
    return Batch(*(t[k] for t in batch))


def seed_params(agent: SAC, k: int) -> list[torch.Tensor]:
    """Seed k's parameters, target critics and temperature, in an unstacked agent's shapes."""
    state = agent.seed_state_dict(k)
    nets = (state[net][name] for net in ("actor", "critic", "target_critic")
            for name in state[net])
    return [*nets, state["log_alpha"]]


def assert_same(stack: SAC, k: int, single: SAC) -> None:
    mine, theirs = seed_params(stack, k), seed_params(single, 0)
    assert all(torch.equal(x, y) for x, y in zip(mine, theirs, strict=True)), f"seed {k}"


def obs_rows(n: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, OBS)).astype(np.float32)


# ---------------------------------------------------------------------------- layout, init
def test_seed_k_of_a_stack_starts_as_the_single_agent_with_seed_k() -> None:
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    assert stack.stacked and stack.n_seeds == 3 and stack.seeds == tuple(SEEDS)
    single = SAC(OBS, ACT, SMALL, seed=7)
    assert not single.stacked and single.n_seeds == 1 and single.seed == 7
    assert SAC(OBS, ACT, SMALL, seed=[7]).stacked  # a sequence of one is a stack of one
    assert [tuple(w.shape) for w in stack.actor.weights] == [(3, OBS, 32), (3, 32, 32),
                                                            (3, 32, 2 * ACT)]
    assert [tuple(w.shape) for w in stack.critic.weights] == [(6, OBS + ACT, 32), (6, 32, 32),
                                                             (6, 32, 1)]
    assert stack.log_alpha.shape == (3,) and single.log_alpha.shape == ()
    for k, s in enumerate(SEEDS):
        alone = SAC(OBS, ACT, SMALL, seed=s)
        assert_same(stack, k, alone)
        for mine, theirs in zip(stack.critic.parameters(), alone.critic.parameters(), strict=True):
            assert torch.equal(mine[2 * k : 2 * k + 2], theirs)  # rows 2k, 2k+1: seed k's pair
    assert not torch.equal(stack.critic.weights[0][0], stack.critic.weights[0][2])


# ---------------------------------------------------------------------------- equivalence
@pytest.mark.parametrize(("n", "act_dim"), [(1, 1), (3, 1), (1, 2), (3, 2)])
def test_stacked_updates_and_actions_are_the_single_agents(n, act_dim) -> None:
    """Seed k's metrics, parameters and actions (stochastic and deterministic) equal those of
    SAC(seed=seeds[k]) bit for bit, after the same updates and acts (a stack of one too)."""
    seeds = SEEDS[:n]
    stack = SAC(OBS, act_dim, SMALL, seed=seeds)
    singles = [SAC(OBS, act_dim, SMALL, seed=s) for s in seeds]
    for i in range(4):
        batch = stacked_batch(n, i, act_dim)
        metrics = stack.update(batch)
        assert set(metrics) == {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy",
                                "q_mean"}
        obs = obs_rows(n, i)
        actions = stack.act(obs)
        greedy = stack.act(obs, deterministic=True)
        assert actions.shape == greedy.shape == (n, act_dim) and actions.dtype == np.float32
        for k, single in enumerate(singles):
            alone = single.update(row(batch, k))
            for key, value in metrics.items():
                assert value.shape == (n,) and not value.requires_grad
                assert torch.equal(value[k], alone[key]), (i, k, key)
            np.testing.assert_array_equal(actions[k], single.act(obs[k]))
            np.testing.assert_array_equal(greedy[k], single.act(obs[k], deterministic=True))
    for k, single in enumerate(singles):
        assert_same(stack, k, single)
    fresh = SAC(OBS, act_dim, SMALL, seed=seeds)
    assert not torch.equal(stack.critic.weights[0], fresh.critic.weights[0])  # it learned


def test_a_diverged_seed_leaves_the_others_bit_identical() -> None:
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    singles = [SAC(OBS, ACT, SMALL, seed=s) for s in SEEDS]
    with torch.no_grad():  # seed 1's actor and one of its critics are NaN
        stack.actor.weights[1][1].fill_(float("nan"))
        stack.critic.weights[0][3].fill_(float("nan"))
    for i in range(3):
        batch = stacked_batch(3, i)
        metrics = stack.update(batch)
        assert not torch.isfinite(metrics["critic_loss"][1])
        for k in (0, 2):
            alone = singles[k].update(row(batch, k))
            assert all(torch.equal(metrics[key][k], alone[key]) for key in alone)
    for k in (0, 2):
        assert_same(stack, k, singles[k])
    obs = obs_rows(3, 0)
    actions = stack.act(obs)
    assert np.isnan(actions[1]).all()
    np.testing.assert_array_equal(actions[[0, 2]], [singles[0].act(obs[0]), singles[2].act(obs[2])])


def test_stacked_gradients_equal_autograd_of_each_seeds_losses() -> None:
    """The stack's hand-written backward, per seed, against autograd on the unstacked
    reference SAC.losses with the same noise (as test_sac's single-agent check)."""
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    for i in range(3):
        stack.update(stacked_batch(3, i))
    before = [SAC(OBS, ACT, SMALL, seed=0) for _ in SEEDS]
    for k, agent in enumerate(before):
        agent.load_state_dict(stack.seed_state_dict(k))
    gens = [copy.deepcopy(g) for g in stack._update_gens]  # the noise the update will draw
    batch = stacked_batch(3, 10)
    metrics = stack.update(batch)
    tol = dict(rtol=1e-4, atol=1e-6)
    for k, agent in enumerate(before):
        ref = agent.losses(row(batch, k), generator=copy.deepcopy(gens[k]))
        expected = torch.autograd.grad(ref["critic_loss"], list(agent.critic.parameters()))
        for p, g in zip(stack.critic.parameters(), expected, strict=True):
            torch.testing.assert_close(p.grad[2 * k : 2 * k + 2], g, **tol)
        torch.testing.assert_close(metrics["critic_loss"][k], ref["critic_loss"].detach(), **tol)
        mid = copy.deepcopy(agent)  # the actor step sees the critics after their step
        mid.critic.load_state_dict(stack.seed_state_dict(k)["critic"])
        ref = mid.losses(row(batch, k), generator=copy.deepcopy(gens[k]))
        expected = torch.autograd.grad(ref["actor_loss"], list(mid.actor.parameters()))
        for p, g in zip(stack.actor.parameters(), expected, strict=True):
            torch.testing.assert_close(p.grad[k : k + 1], g, **tol)
        (expected,) = torch.autograd.grad(ref["alpha_loss"], [mid.log_alpha])
        torch.testing.assert_close(stack.log_alpha.grad[k], expected, **tol)
        for key in ("actor_loss", "alpha_loss", "entropy"):
            torch.testing.assert_close(metrics[key][k], ref[key].detach(), **tol)


# ---------------------------------------------------------------------------- per-seed state
def test_an_unstacked_agent_from_seed_state_dict_continues_as_that_seed() -> None:
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    batches = [stacked_batch(3, i) for i in range(6)]
    for batch in batches[:3]:
        stack.update(batch)
    stack.act(obs_rows(3, 0))
    state = stack.seed_state_dict(1)
    ordinary = SAC(OBS, ACT, SMALL, seed=SEEDS[1]).state_dict()
    assert set(state) == set(ordinary)
    for key in ("actor", "critic", "target_critic"):
        assert {k: v.shape for k, v in state[key].items()} == {
            k: v.shape for k, v in ordinary[key].items()}
    assert state["log_alpha"].shape == () and state["actor_opt"]["param_groups"] == (
        ordinary["actor_opt"]["param_groups"])
    state["actor"]["weights.0"].zero_()  # fresh tensors: the stack is not touched
    assert not torch.equal(stack.actor.weights[0][1], torch.zeros(OBS, 32))

    buf = io.BytesIO()
    torch.save(stack.seed_state_dict(1), buf)
    buf.seek(0)
    alone = SAC(OBS, ACT, SMALL, seed=99)  # everything comes from the state
    alone.load_state_dict(torch.load(buf))
    for batch in batches[3:]:
        metrics = stack.update(batch)
        mine = alone.update(row(batch, 1))
        assert all(torch.equal(metrics[key][1], mine[key]) for key in mine)
    assert_same(stack, 1, alone)
    obs = obs_rows(3, 1)
    np.testing.assert_array_equal(stack.act(obs)[1], alone.act(obs[1]))


def test_load_seed_state_dicts_stacks_ordinary_agents_at_any_number_of_updates() -> None:
    singles = [SAC(OBS, ACT, SMALL, seed=s) for s in SEEDS]
    for k, single in enumerate(singles):  # 0, 2 and 4 updates: each seed's own Adam steps
        for i in range(2 * k):
            single.update(row(stacked_batch(3, i), k))
        single.act(obs_rows(3, k)[0])
    stack = SAC(OBS, ACT, SMALL, seed=[0, 0, 0])
    stack.load_seed_state_dicts([s.state_dict() for s in singles])
    for i in range(3):
        batch = stacked_batch(3, 20 + i)
        metrics = stack.update(batch)
        for k, single in enumerate(singles):
            assert torch.equal(metrics["actor_loss"][k], single.update(row(batch, k))["actor_loss"])
    for k, single in enumerate(singles):
        assert_same(stack, k, single)
    obs = obs_rows(3, 5)
    alone = [s.act(o) for s, o in zip(singles, obs, strict=True)]
    np.testing.assert_array_equal(stack.act(obs), alone)
    # The stack's own state is the list of its seeds' states, and round-trips; so does a copy.
    twin = SAC(OBS, ACT, SMALL, seed=[1, 2, 3])
    twin.load_state_dict(stack.state_dict())
    copied = copy.deepcopy(stack)
    batch = stacked_batch(3, 40)
    expected = stack.update(batch)
    for agent in (twin, copied):
        got = agent.update(batch)
        assert all(torch.equal(got[key], expected[key]) for key in expected)
        for k in range(3):
            pairs = zip(seed_params(agent, k), seed_params(stack, k), strict=True)
            assert all(torch.equal(x, y) for x, y in pairs)


def test_load_seed_state_dicts_rejects_what_does_not_fit() -> None:
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    stack.update(stacked_batch(3, 0))
    before = [seed_params(stack, k) for k in range(3)]
    good = [SAC(OBS, ACT, SMALL, seed=s).state_dict() for s in SEEDS]
    with pytest.raises(UserError, match="2 agent states for a stack of 3"):
        stack.load_seed_state_dicts(good[:2])
    other_dims = SAC(OBS + 1, ACT, SMALL).state_dict()
    with pytest.raises(UserError, match="seed 2's agent state is for obs_dim=6"):
        stack.load_seed_state_dicts([*good[:2], other_dims])
    wide = SAC(OBS, ACT, SACConfig(hidden=(32, 64))).state_dict()
    with pytest.raises(UserError, match=r"seed 1's agent state does not fit this run: "
                       r"actor weights\.1 is \(1, 32, 64\)"):
        stack.load_seed_state_dicts([good[0], wide, good[2]])
    single = SAC(OBS, ACT, SMALL)  # an unstacked agent: the same checks
    state = single.state_dict()
    state["critic_opt"]["param_groups"][0]["params"] = [0, 1]
    with pytest.raises(UserError, match="critic_opt is not one group of 6 parameters"):
        single.load_state_dict(state)
    for k in range(3):  # nothing was loaded
        assert all(torch.equal(x, y) for x, y in zip(before[k], seed_params(stack, k), strict=True))


def test_seed_policy_state_dict_rebuilds_an_agent_acting_as_that_seed() -> None:
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    for i in range(3):
        stack.update(stacked_batch(3, i))
    obs = obs_rows(3, 2)
    greedy = stack.act(obs, deterministic=True)
    for k in range(3):
        clone = SAC.from_policy_state_dict(stack.seed_policy_state_dict(k))
        np.testing.assert_array_equal(clone.act(obs[k], deterministic=True), greedy[k])
    single = SAC(OBS, ACT, SMALL, seed=5)
    single.update(row(stacked_batch(1, 0), 0))
    for mine, theirs in ((single.seed_state_dict(0), single.state_dict()),
                         (single.seed_policy_state_dict(0), single.policy_state_dict())):
        assert set(mine) == set(theirs)
        flat = [(a, b) for key in ("actor", "critic") for a, b in
                zip(mine[key].values(), theirs[key].values(), strict=True)]
        assert all(torch.equal(a, b) for a, b in flat)


def test_what_a_stack_refuses() -> None:
    stack = SAC(OBS, ACT, SMALL, seed=SEEDS)
    with pytest.raises(ValueError, match="compile"):
        SAC(OBS, ACT, SACConfig(hidden=(32, 32), compile=True), seed=SEEDS)
    with pytest.raises(ValueError, match="at least one seed"):
        SAC(OBS, ACT, SMALL, seed=[])
    with pytest.raises(ValueError, match=r"acts on observations \(3, 5\)"):
        stack.act(np.zeros(OBS))
    with pytest.raises(ValueError, match=r"\(3, B, obs_dim\)"):
        stack.update(row(stacked_batch(3, 0), 0))
    with pytest.raises(ValueError, match="unstacked agent"):
        stack.losses(row(stacked_batch(3, 0), 0))
    with pytest.raises(ValueError, match="seed_policy_state_dict"):
        stack.policy_state_dict()
    with pytest.raises(IndexError):
        stack.seed_state_dict(3)
