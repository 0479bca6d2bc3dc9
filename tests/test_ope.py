"""Tests of opere_rl.ope against exact values by dynamic programming on small MDPs of our own.

The MDPs have S underlying states and a horizon H; the logged observation is
the time-augmented state index t·S + s, so the tabular estimators see a
stationary MDP that terminates at the horizon. Episodes are sampled with a
behaviour policy different from the target policy, logging its log-probabilities.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from opere_rl.errors import OpereError
from opere_rl.ope import OPEResult, estimate, tabular
from opere_rl.data.episodes import discounted_returns, episode_lengths, episode_mask, pad_episodes
from opere_rl.ope.importance import cumulative_ratios, pdis_returns, wpdis


@dataclass(frozen=True)
class MDP:
    """A finite-horizon MDP: P [S, K, S], mean rewards [S, K], termination probabilities [S, K], μ₀ [S]."""

    transition: np.ndarray
    reward: np.ndarray
    termination: np.ndarray
    initial: np.ndarray
    horizon: int
    gamma: float
    reward_noise: float = 0.1

    @property
    def n_states(self) -> int:
        return self.transition.shape[0]


def chain_mdp() -> MDP:
    """3 states in a row, actions left/right (moving w.p. 0.9), reward mostly at the right end; H=5, γ=0.9."""
    transition = np.zeros((3, 2, 3))
    for s in range(3):
        transition[s, 0, max(s - 1, 0)] += 0.9
        transition[s, 1, min(s + 1, 2)] += 0.9
        transition[s, :, s] += 0.1
    reward = np.array([[0.0, 0.1], [0.2, 0.0], [1.0, 0.5]])
    return MDP(transition, reward, np.zeros((3, 2)), np.array([1.0, 0.0, 0.0]), horizon=5, gamma=0.9)


def random_mdp() -> MDP:
    """4 states, 2 actions, random stochastic transitions, termination w.p. 0.05–0.25 per step; H=10, γ=1."""
    rng = np.random.default_rng(1234)
    return MDP(
        transition=rng.dirichlet(np.ones(4), size=(4, 2)),
        reward=rng.uniform(0.0, 1.0, size=(4, 2)),
        termination=rng.uniform(0.05, 0.25, size=(4, 2)),
        initial=rng.dirichlet(np.ones(4)),
        horizon=10,
        gamma=1.0,
    )


def bandit_mdp() -> MDP:
    """One state, 3 arms, horizon 1."""
    return MDP(np.ones((1, 3, 1)), np.array([[0.2, 0.5, 0.9]]), np.ones((1, 3)), np.ones(1), horizon=1, gamma=1.0, reward_noise=0.3)


#: behaviour and target policies per MDP (state-dependent, ratios within [0.5, 1.6])
POLICIES = {
    "chain": (np.array([[0.5, 0.5], [0.5, 0.5], [0.6, 0.4]]), np.array([[0.25, 0.75], [0.3, 0.7], [0.7, 0.3]])),
    "random": (np.array([[0.5, 0.5], [0.6, 0.4], [0.4, 0.6], [0.5, 0.5]]), np.array([[0.3, 0.7], [0.7, 0.3], [0.6, 0.4], [0.4, 0.6]])),
    "bandit": (np.array([[0.5, 0.3, 0.2]]), np.array([[0.2, 0.3, 0.5]])),
}
MDPS = {"chain": chain_mdp(), "random": random_mdp(), "bandit": bandit_mdp()}


def exact_q(mdp: MDP, policy: np.ndarray) -> np.ndarray:
    """[H, S, K]: Q_t^π by backward induction over the true MDP."""
    q = np.zeros((mdp.horizon, *mdp.reward.shape))
    v = np.zeros(mdp.n_states)
    for t in reversed(range(mdp.horizon)):
        q[t] = mdp.reward + mdp.gamma * (1.0 - mdp.termination) * (mdp.transition @ v)
        v = (policy * q[t]).sum(-1)
    return q


def exact_value(mdp: MDP, policy: np.ndarray) -> float:
    """E_π[Σ_t γ^t r_t] from μ₀, by backward induction."""
    return float(mdp.initial @ (policy * exact_q(mdp, policy)[0]).sum(-1))


def _draw(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One index per row of probabilities [E, K]."""
    return (rng.random((len(probs), 1)) > probs.cumsum(-1)).sum(-1).clip(max=probs.shape[-1] - 1)


def sample_episodes(mdp: MDP, behaviour: np.ndarray, n_episodes: int, seed: int) -> TensorDict:
    """Flat steps [N] of ``n_episodes`` episodes sampled with ``behaviour``, in the key contract."""
    rng = np.random.default_rng(seed)
    state = _draw(np.broadcast_to(mdp.initial, (n_episodes, mdp.n_states)), rng)
    alive = np.ones(n_episodes, dtype=bool)
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("episode", "step", "obs", "action", "logp", "reward", "next_obs", "end")}
    for t in range(mdp.horizon):
        action = _draw(behaviour[state], rng)
        reward = mdp.reward[state, action] + mdp.reward_noise * rng.standard_normal(n_episodes)
        next_state = _draw(mdp.transition[state, action], rng)
        end = (rng.random(n_episodes) < mdp.termination[state, action]) | (t == mdp.horizon - 1)
        for name, value in zip(
            columns,
            (np.arange(n_episodes), np.full(n_episodes, t), t * mdp.n_states + state, action,
             np.log(behaviour[state, action]), reward, (t + 1) * mdp.n_states + next_state, end),
        ):
            columns[name].append(value[alive])
        alive, state = alive & ~end, next_state
    flat = {name: np.concatenate(values) for name, values in columns.items()}
    order = np.lexsort((flat["step"], flat["episode"]))
    flat = {name: values[order] for name, values in flat.items()}
    end = torch.as_tensor(flat["end"])[:, None]
    return TensorDict(
        {
            "observation": torch.as_tensor(flat["obs"], dtype=torch.int64),
            "action": torch.as_tensor(flat["action"], dtype=torch.int64),
            "action_log_prob": torch.as_tensor(flat["logp"], dtype=torch.float32),
            "episode": torch.as_tensor(flat["episode"], dtype=torch.int64),
            "step": torch.as_tensor(flat["step"], dtype=torch.int64),
            "next": {
                "observation": torch.as_tensor(flat["next_obs"], dtype=torch.int64),
                "reward": torch.as_tensor(flat["reward"], dtype=torch.float32)[:, None],
                "done": end,
                "terminated": end,
                "truncated": torch.zeros_like(end),
            },
        },
        batch_size=[len(order)],
    )


def target_module(mdp: MDP, policy: np.ndarray) -> TensorDictModule:
    """A TensorDict module writing ("target", "action_probs") for time-augmented state indices."""
    table = torch.as_tensor(policy, dtype=torch.float32)
    return TensorDictModule(lambda obs: table[obs % mdp.n_states], in_keys=["observation"], out_keys=[("target", "action_probs")])


def exact_q_function(mdp: MDP, policy: np.ndarray, bias: float):
    """A fixed Q model for DR: the exact Q_t(s, a) plus a deterministic error of size ``bias``."""
    q = torch.as_tensor(exact_q(mdp, policy), dtype=torch.float64)
    q = q + bias * torch.cos(torch.arange(q.numel(), dtype=torch.float64)).reshape(q.shape)

    def q_function(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return q[observation // mdp.n_states, observation % mdp.n_states, action]

    return q_function


def run(name: str, method: str, n_episodes: int, seed: int, *, on_policy: bool = False, **kwargs) -> tuple[OPEResult, float]:
    """The estimate of ``method`` on one sampled dataset of MDP ``name``, and the exact value."""
    mdp = MDPS[name]
    behaviour, target = POLICIES[name]
    data = sample_episodes(mdp, target if on_policy else behaviour, n_episodes, seed)
    result = estimate(data, target_module(mdp, target), method=method, gamma=mdp.gamma, seed=seed, **kwargs)
    return result, exact_value(mdp, target)


pytestmark = pytest.mark.usefixtures("one_torch_thread")


# --- the pure functions ---------------------------------------------------------------------------


def test_padding_and_masks() -> None:
    lengths = episode_lengths(torch.tensor([7, 7, 7, 3, 5, 5]))
    assert lengths.tolist() == [3, 1, 2]
    padded = pad_episodes(torch.arange(1.0, 7.0), lengths)
    assert padded.tolist() == [[1.0, 2.0, 3.0], [4.0, 0.0, 0.0], [5.0, 6.0, 0.0]]
    assert episode_mask(lengths).tolist() == [[True, True, True], [True, False, False], [True, True, False]]
    torch.testing.assert_close(discounted_returns(padded, 0.5), torch.tensor([1 + 1.0 + 0.75, 4.0, 5 + 3.0]))


def test_noncontiguous_episodes_are_refused() -> None:
    with pytest.raises(OpereError, match="contiguous"):
        episode_lengths(torch.tensor([0, 0, 1, 0]))


def test_cumulative_ratios_carry_the_last_weight_over_the_padding() -> None:
    log_ratio = torch.tensor([[np.log(2.0), np.log(0.5), np.log(3.0)], [np.log(4.0), 0.0, 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True, True], [True, False, False]])
    torch.testing.assert_close(cumulative_ratios(log_ratio, mask), torch.tensor([[2.0, 1.0, 3.0], [4.0, 4.0, 4.0]], dtype=torch.float64))


def test_pdis_and_wpdis_by_hand() -> None:
    reward = torch.tensor([[1.0, 2.0], [3.0, 0.0]], dtype=torch.float64)
    log_ratio = torch.tensor([[np.log(2.0), np.log(0.5)], [np.log(0.5), 0.0]], dtype=torch.float64)
    mask = torch.tensor([[True, True], [True, False]])
    gamma = 0.5
    # weights: [[2, 1], [0.5, 0.5]]; PDIS terms: 2·1 + 0.5·1·2 = 3 and 0.5·3 = 1.5
    torch.testing.assert_close(pdis_returns(reward, log_ratio, mask, gamma), torch.tensor([3.0, 1.5], dtype=torch.float64))
    # WPDIS: t=0: (2·1 + 0.5·3)/2.5 = 1.4; t=1: (1·2 + 0.5·0)/1.5 = 4/3, discounted by 0.5
    got = wpdis(reward, log_ratio, mask, gamma, torch.tensor([[1.0, 1.0], [2.0, 0.0]], dtype=torch.float64))
    torch.testing.assert_close(got, torch.tensor([1.4 + 0.5 * 4 / 3, 1.0 + 0.5 * 2.0], dtype=torch.float64))


# --- estimates against the exact values -------------------------------------------------------------

UNBIASED_CASES = [(name, method) for name in MDPS for method in ("is", "pdis", "dr")]


@pytest.mark.parametrize(("name", "method"), UNBIASED_CASES)
def test_unbiased_estimators_are_within_3_standard_errors(name: str, method: str) -> None:
    result, exact = run(name, method, 500, seed=11, tabular=True)
    assert result.n_episodes == 500
    assert abs(result.value - exact) < 3 * result.stderr, (result, exact)
    assert result.ci_low < result.value < result.ci_high


@pytest.mark.parametrize(("name", "method"), [(n, m) for n in ("chain", "random") for m in ("is", "pdis", "dr")])
def test_standard_errors_are_honest(name: str, method: str) -> None:
    mdp, target = MDPS[name], POLICIES[name][1]
    q_function = exact_q_function(mdp, target, bias=0.3)
    results = [run(name, method, 200, seed=100 + i, q_function=q_function, n_bootstrap=2)[0] for i in range(80)]
    values = np.array([r.value for r in results])
    mean_stderr = np.mean([r.stderr for r in results])
    assert 0.7 < values.std(ddof=1) / mean_stderr < 1.3
    assert abs(values.mean() - exact_value(mdp, target)) < 3 * values.std(ddof=1) / np.sqrt(len(values))


@pytest.mark.parametrize(("name", "method"), [(n, m) for n in ("chain", "random") for m in ("wis", "wpdis", "wdr")])
def test_weighted_estimators_improve_with_data(name: str, method: str) -> None:
    def mean_error(n_episodes: int) -> float:
        errors = []
        for seed in range(8):
            result, exact = run(name, method, n_episodes, seed=seed, tabular=True, n_bootstrap=2)
            errors.append(abs(result.value - exact))
        return float(np.mean(errors))

    small, large = mean_error(100), mean_error(2000)
    assert large < small
    assert large < 0.05 * exact_value(MDPS[name], POLICIES[name][1])


@pytest.mark.parametrize("name", ["chain", "random"])
def test_tabular_estimators_are_exact_at_large_data(name: str) -> None:
    values = {}
    for method in ("fqe", "dualdice", "bestdice"):
        result, exact = run(name, method, 20000, seed=5, tabular=True, n_bootstrap=10)
        assert abs(result.value - exact) < 0.03 * abs(exact), (method, result, exact)
        values[method] = result.value
    # every pair π reaches is logged: at α_Q = 0 DICE's ζ d^D is the flow solution d^π, and its value FQE's
    assert values["dualdice"] == pytest.approx(values["fqe"], rel=1e-9)
    assert values["bestdice"] == pytest.approx(values["fqe"], rel=1e-9)


@pytest.mark.parametrize("name", ["chain", "random"])
def test_fqe_from_a_given_q_model_is_the_direct_method(name: str) -> None:
    mdp, target = MDPS[name], POLICIES[name][1]
    exact = exact_value(mdp, target)
    result, _ = run(name, "fqe", 300, seed=2, q_function=exact_q_function(mdp, target, bias=0.0))
    assert abs(result.value - exact) <= 3 * result.stderr + 1e-9  # only the initial states are sampled
    biased, _ = run(name, "fqe", 300, seed=2, q_function=exact_q_function(mdp, target, bias=0.3))
    assert abs(biased.value - exact) > 0.01  # unlike DR, the direct method keeps the model's error


def test_dice_variants_differ_on_pairs_the_data_never_visit() -> None:
    data = TensorDict(
        {
            "observation": torch.zeros(4, dtype=torch.int64),
            "action": torch.tensor([0, 1, 0, 1]),
            "episode": torch.arange(4),
            "next": {
                "observation": torch.zeros(4, dtype=torch.int64),
                "reward": torch.tensor([[1.0], [2.0], [3.0], [4.0]]),
                "terminated": torch.ones(4, 1, dtype=torch.bool),
            },
        },
        batch_size=[4],
    )
    probs = torch.tensor([0.2, 0.3, 0.5], dtype=torch.float64)
    policy = lambda td: td.set(("target", "action_probs"), probs.expand(len(td), 3))  # noqa: E731
    values = {m: estimate(data, policy, method=m, gamma=1.0, tabular=True).value for m in ("fqe", "dualdice", "bestdice")}
    seen = 0.2 * 2.0 + 0.3 * 3.0  # arm 2 is never logged: FQE and DualDICE count its reward as 0
    assert values["fqe"] == pytest.approx(seen) and values["dualdice"] == pytest.approx(seen)
    # BestDICE's normalisation E_D[ζ] = 1 cannot meet the flow equations D ζ = π on arms 0, 1 (mass 0.5): the α_Q → 0
    # limit minimises Σ (π_a − d_a ζ_a)² / d_a under Σ d_a ζ_a = 1, so d ζ = π + 0.5 d = (0.45, 0.55), d = (0.5, 0.5)
    assert values["bestdice"] == pytest.approx(0.45 * 2.0 + 0.55 * 3.0, rel=1e-12)


def chain_data(n_episodes: int) -> tuple[TensorDict, MDP, np.ndarray]:
    """Chain-MDP episodes (seed 11) under the behaviour policy, the MDP and the target policy."""
    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    return sample_episodes(mdp, behaviour, n_episodes, 11), mdp, target


def empirical(data: TensorDict, mdp: MDP, target: np.ndarray) -> tuple[tabular.EmpiricalMDP, torch.Tensor]:
    """The empirical MDP of ``data`` over the time-augmented states, and π over them [S', K]."""
    n_states = (mdp.horizon + 1) * mdp.n_states
    first = torch.as_tensor(data["step"] == 0)
    model = tabular.empirical_mdp(
        data["observation"], data["action"], data["next", "reward"].reshape(-1).double(), data["next", "observation"],
        data["next", "terminated"].reshape(-1), first, torch.ones(1, data.shape[0], dtype=torch.float64),
        n_states=n_states, n_actions=2,
    )
    policy = torch.as_tensor(target, dtype=torch.float64)[torch.arange(n_states) % mdp.n_states]
    return model, policy


def fqe_value(model: tabular.EmpiricalMDP, policy: torch.Tensor, gamma: float) -> float:
    return float(tabular.initial_value(model, tabular.tabular_fqe(model, policy, gamma), policy))


BESTDICE = {"alpha_zeta": 1.0, "alpha_r": 1.0, "alpha_lambda": 1.0}  # ζ unconstrained
DUALDICE = {"alpha_zeta": 1.0, "alpha_r": 0.0, "alpha_lambda": 0.0}


def test_tabular_dice_saddle_point_is_the_flow_solution_where_the_data_cover_the_target() -> None:
    data, mdp, target = chain_data(400)
    model, policy = empirical(data, mdp, target)
    occupancy = tabular.discounted_occupancy(model, policy, mdp.gamma)
    assert (occupancy[model.counts == 0] == 0).all()  # coverage: π reaches no pair the data never try
    flow = float((occupancy * model.reward).sum())
    assert flow == pytest.approx(fqe_value(model, policy, mdp.gamma), rel=1e-12)
    d = model.counts / model.counts.sum()
    for settings in (BESTDICE, DUALDICE):
        solution = tabular.dice_saddle_point(model, policy, mdp.gamma, alpha_q=0.0, **settings)
        torch.testing.assert_close(d * solution.zeta, occupancy, rtol=0, atol=1e-12)  # ζ d^D = d^π
        assert float(solution.value) == pytest.approx(flow, rel=1e-10)


def saddle_by_minimisation(data: TensorDict, mdp: MDP, target: np.ndarray, alpha_q: float, settings: dict[str, float]) -> float:
    """DICE's value (ζ unconstrained, α_ζ > 0) by a second path: the Lagrangian as averages over the logged steps, ζ
    maximised in closed form per visited pair, then min over ν (0 on pairs never logged) and λ by L-BFGS in float64."""
    gamma, alpha_zeta, alpha_r, alpha_lambda = mdp.gamma, settings["alpha_zeta"], settings["alpha_r"], settings["alpha_lambda"]
    obs, action, next_obs = data["observation"], data["action"], data["next", "observation"]
    reward = data["next", "reward"].reshape(-1).double()
    cont = gamma * (~data["next", "terminated"].reshape(-1)).double()  # γ' per step
    pairs, pair = torch.unique(obs * 2 + action, return_inverse=True)  # visited pairs, each step's pair
    lookup = {int(p): i for i, p in enumerate(pairs)}
    pi = torch.as_tensor(target, dtype=torch.float64)

    def pair_index(states: torch.Tensor) -> torch.Tensor:  # [M, 2]: each action's visited-pair index, -1 if never logged
        return torch.tensor([[lookup.get(int(s) * 2 + a, -1) for a in range(2)] for s in states])

    first = data["step"] == 0
    next_index, first_index = pair_index(next_obs), pair_index(obs[first])
    params = torch.zeros(len(pairs) + 1, dtype=torch.float64, requires_grad=True)  # ν on the visited pairs, then λ
    counts = torch.bincount(pair, minlength=len(pairs)).double()

    def nu_at(index: torch.Tensor) -> torch.Tensor:
        return torch.where(index >= 0, params[:-1][index.clamp(min=0)], 0.0)

    def lagrangian_and_zeta() -> tuple[torch.Tensor, torch.Tensor]:
        nu, lam = params[:-1], params[-1]
        start = (pi[obs[first] % mdp.n_states] * nu_at(first_index)).sum(-1).mean()
        next_value = (pi[next_obs % mdp.n_states] * nu_at(next_index)).sum(-1)
        residual = alpha_r * reward + cont * next_value - nu[pair] - alpha_lambda * lam * (1 - cont)
        zeta = torch.zeros(len(pairs), dtype=torch.float64).index_add(0, pair, residual) / counts / alpha_zeta
        z = zeta[pair]
        regularisers = alpha_q * (nu[pair] ** 2).mean() / 2 - alpha_zeta * (z**2).mean() / 2
        value = start + alpha_lambda * lam + (z * residual).mean() + regularisers
        return value, zeta

    optimiser = torch.optim.LBFGS(
        [params], lr=1.0, max_iter=5000, tolerance_grad=1e-13, tolerance_change=1e-15, line_search_fn="strong_wolfe"
    )

    def closure() -> torch.Tensor:
        optimiser.zero_grad()
        value, _ = lagrangian_and_zeta()
        value.backward()
        return value

    for _ in range(5):
        optimiser.step(closure)
    with torch.no_grad():
        _, zeta = lagrangian_and_zeta()
        assert params.grad.abs().max() < 1e-7  # converged: stationary in ν and λ
        return float((zeta[pair] * reward).mean())


@pytest.mark.parametrize("settings", [BESTDICE, DUALDICE], ids=["bestdice", "dualdice"])
def test_tabular_dice_with_alpha_q_matches_a_second_path_and_departs_from_the_flow_solution(settings: dict[str, float]) -> None:
    data, mdp, target = chain_data(60)
    model, policy = empirical(data, mdp, target)
    solution = tabular.dice_saddle_point(model, policy, mdp.gamma, alpha_q=1.0, **settings)
    second = saddle_by_minimisation(data, mdp, target, 1.0, settings)
    assert float(solution.value) == pytest.approx(second, rel=1e-7)
    flow = fqe_value(model, policy, mdp.gamma)
    assert abs(float(solution.value) - flow) > 0.05 * abs(flow)  # the ν regulariser biases the estimate


def test_primal_regularised_tabular_dice_is_fqe_plus_alpha_q_times_the_mean_squared_q() -> None:
    # α_ζ = 0, α_λ = 0, α_R = 1: the ζ rows give ν = Q^π, the ν rows D ζ = (I − γP̂πᵀ)⁻¹ (μ + α_Q D Q), so
    # E_D[ζ r̂] = (μ + α_Q D Q)ᵀ Q = V_FQE + α_Q E_D[Q²], with Q from tabular FQE (0 on pairs never tried)
    data, mdp, target = chain_data(15)
    model, policy = empirical(data, mdp, target)
    q = tabular.tabular_fqe(model, policy, mdp.gamma)
    d = model.counts / model.counts.sum()
    for alpha_q in (0.5, 2.0):
        primal = {"alpha_zeta": 0.0, "alpha_r": 1.0, "alpha_lambda": 0.0}
        solution = tabular.dice_saddle_point(model, policy, mdp.gamma, alpha_q=alpha_q, **primal)
        expected = fqe_value(model, policy, mdp.gamma) + alpha_q * float((d * q**2).sum())
        assert float(solution.value) == pytest.approx(expected, rel=1e-10)
    with pytest.raises(ValueError, match="alpha_zeta"):
        tabular.dice_saddle_point(model, policy, mdp.gamma, alpha_q=1.0, alpha_zeta=-1.0, alpha_r=1.0, alpha_lambda=1.0)


def normalised_flow_least_squares(model: tabular.EmpiricalMDP, policy: torch.Tensor, gamma: float) -> float:
    """r̂ᵀy for y = argmin Σ_visited (μ − (I − γP̂πᵀ) y)² / d under nᵀy = 1 (y on the visited pairs), by SVD:
    y = y₀ + N z with N a basis of nᵀ's null space, z by least squares."""
    from scipy.linalg import null_space

    counts, reward = model.counts[0].reshape(-1).numpy(), model.reward[0].reshape(-1).numpy()
    seen = np.flatnonzero(counts)
    d = counts[seen] / counts.sum()
    p_pi = tabular.policy_transition(model.transition, policy)[0].numpy()[np.ix_(seen, seen)]
    mu = (model.initial[0, :, None] * policy).reshape(-1).numpy()[seen]
    n = 1.0 - gamma * model.transition[0].sum(-1).reshape(-1).numpy()[seen]
    a = np.eye(len(seen)) - gamma * p_pi.T
    y0, basis = n / (n @ n), null_space(n[None])
    scale = 1.0 / np.sqrt(d)[:, None]
    z = np.linalg.lstsq(scale * (a @ basis), scale[:, 0] * (mu - a @ y0), rcond=None)[0]
    return float(reward[seen] @ (y0 + basis @ z))


def test_tabular_bestdice_without_coverage_is_the_normalised_flow_fit_and_the_alpha_q_limit() -> None:
    data, mdp, target = chain_data(10)
    model, policy = empirical(data, mdp, target)
    occupancy = tabular.discounted_occupancy(model, policy, mdp.gamma)
    assert occupancy[model.counts == 0].sum() > 0.1  # π reaches pairs never logged
    fqe = fqe_value(model, policy, mdp.gamma)
    dualdice = tabular.dice_saddle_point(model, policy, mdp.gamma, alpha_q=0.0, **DUALDICE)
    assert float(dualdice.value) == pytest.approx(fqe, rel=1e-10)  # restricted flow equations: FQE, Q = 0 where unlogged
    bestdice = float(tabular.dice_saddle_point(model, policy, mdp.gamma, alpha_q=0.0, **BESTDICE).value)
    assert bestdice == pytest.approx(normalised_flow_least_squares(model, policy, mdp.gamma), rel=1e-9)
    assert abs(bestdice - fqe) > 0.05 * abs(fqe)
    # the saddle points found by L-BFGS approach it linearly as α_Q → 0⁺ (5.3e-4 at α_Q = 1e-2, 5.7e-5 at 1e-3)
    errors = [abs(saddle_by_minimisation(data, mdp, target, alpha_q, BESTDICE) - bestdice) for alpha_q in (1e-2, 1e-3)]
    assert errors[1] < 0.15 * errors[0] and errors[1] < 1e-3 * abs(bestdice)


@pytest.mark.parametrize("name", list(MDPS))
def test_mc_on_policy_data(name: str) -> None:
    result, exact = run(name, "mc", 500, seed=3, on_policy=True)
    assert abs(result.value - exact) < 3 * result.stderr


@pytest.mark.parametrize("method", ["is", "wis", "pdis", "dr", "fqe", "bestdice"])
def test_bootstrap_intervals_cover_the_exact_value(method: str) -> None:
    hits = []
    for seed in range(60):
        result, exact = run("random", method, 200, seed=1000 + seed, tabular=True)
        hits.append(result.ci_low <= exact <= result.ci_high)
    assert np.mean(hits) >= 0.85


def test_bandit_ipw_and_snipw_by_hand() -> None:
    behaviour = torch.tensor([0.5, 0.3, 0.2])
    target = torch.tensor([0.2, 0.3, 0.5])
    action = torch.tensor([0, 1, 2, 2, 0])
    reward = torch.tensor([1.0, 0.0, 2.0, 1.0, 3.0])
    data = TensorDict(
        {
            "observation": torch.zeros(5, dtype=torch.int64),
            "action": action,
            "action_log_prob": behaviour[action].log(),
            "episode": torch.arange(5),
            "next": {"reward": reward[:, None]},  # no end flags: complete_episodes says the episodes are whole
        },
        batch_size=[5],
    )
    policy = TensorDictModule(lambda obs: target.expand(len(obs), 3), in_keys=["observation"], out_keys=[("target", "action_probs")])
    ratio = target[action] / behaviour[action]  # 0.4, 1, 2.5, 2.5, 0.4
    ipw = estimate(data, policy, method="is", gamma=0.9, complete_episodes=True)
    assert ipw.value == pytest.approx(float((ratio * reward).mean()))
    assert ipw.stderr == pytest.approx(float((ratio * reward).std() / np.sqrt(5)))
    snipw = estimate(data, policy, method="wis", gamma=0.9, complete_episodes=True)
    assert snipw.value == pytest.approx(float((ratio * reward).sum() / ratio.sum()))
    assert "target" not in data.keys()  # the policy ran on a copy


def test_bootstrap_is_seeded() -> None:
    a, _ = run("chain", "wis", 100, seed=0)
    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    data = sample_episodes(mdp, behaviour, 100, 0)
    b = estimate(data, target_module(mdp, target), method="wis", gamma=mdp.gamma, seed=0)
    c = estimate(data, target_module(mdp, target), method="wis", gamma=mdp.gamma, seed=1)
    assert a == b and (c.ci_low, c.ci_high) != (b.ci_low, b.ci_high) and c.value == b.value


def test_keys_are_configurable() -> None:
    from opere_rl.ope import OPEKeys

    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    data = sample_episodes(mdp, behaviour, 100, 0)
    expected = estimate(data, target_module(mdp, target), method="fqe", gamma=mdp.gamma, tabular=True)
    data.rename_key_("observation", "cell")
    data.rename_key_(("next", "observation"), ("next", "cell"))
    data.rename_key_(("next", "reward"), ("next", "gain"))
    policy = TensorDictModule(target_module(mdp, target).module, in_keys=["cell"], out_keys=[("target", "action_probs")])
    keys = OPEKeys().set_keys(observation="cell", reward="gain")
    assert estimate(data, policy, method="fqe", gamma=mdp.gamma, tabular=True, keys=keys) == expected


def test_truncated_steps_bootstrap_and_terminated_steps_stop() -> None:
    def one_step_episodes(terminated: bool) -> TensorDict:
        return TensorDict(
            {
                "observation": torch.zeros(3, dtype=torch.int64),
                "action": torch.zeros(3, dtype=torch.int64),
                "episode": torch.arange(3),
                "next": {
                    "observation": torch.zeros(3, dtype=torch.int64),
                    "reward": torch.ones(3, 1),
                    "terminated": torch.full((3, 1), terminated),
                    "truncated": torch.full((3, 1), not terminated),
                },
            },
            batch_size=[3],
        )

    policy = lambda td: td.set(("target", "action_probs"), torch.ones(len(td), 1))  # noqa: E731
    # a cut (not terminated) episode continues in the empirical MDP: 1 + 0.5 + 0.25 + ... = 2
    assert estimate(one_step_episodes(False), policy, method="fqe", gamma=0.5, tabular=True).value == pytest.approx(2.0)
    assert estimate(one_step_episodes(False), policy, method="dualdice", gamma=0.5, tabular=True).value == pytest.approx(2.0)
    assert estimate(one_step_episodes(True), policy, method="fqe", gamma=0.5, tabular=True).value == pytest.approx(1.0)
    with pytest.raises(ValueError, match="singular"):
        estimate(one_step_episodes(False), policy, method="fqe", gamma=1.0, tabular=True)


def test_reads_a_stored_dataset(tmp_path) -> None:
    from opere_rl.data import build_dataset, load_dataset

    mdp, (behaviour, target) = MDPS["random"], POLICIES["random"]
    data = sample_episodes(mdp, behaviour, 50, 0)
    build_dataset(data, tmp_path / "ds", gamma=mdp.gamma)
    for method in ("wpdis", "fqe"):
        expected = estimate(data, target_module(mdp, target), method=method, gamma=1.0, tabular=True)
        stored = estimate(load_dataset(tmp_path / "ds"), target_module(mdp, target), method=method, gamma=1.0, tabular=True)
        assert stored.value == pytest.approx(expected.value, rel=1e-6)


# --- errors -----------------------------------------------------------------------------------------


def test_missing_propensities_say_what_to_do() -> None:
    mdp, (behaviour, target) = MDPS["bandit"], POLICIES["bandit"]
    data = sample_episodes(mdp, behaviour, 20, 0).exclude("action_log_prob")
    with pytest.raises(OpereError, match="no logged propensities.*behaviour cloning"):
        estimate(data, target_module(mdp, target), method="is", gamma=1.0)


def test_dr_needs_a_q_model() -> None:
    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    data = sample_episodes(mdp, behaviour, 20, 0)
    with pytest.raises(OpereError, match="q_function"):
        estimate(data, target_module(mdp, target), method="dr", gamma=0.9)


def test_bad_arguments() -> None:
    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    data, policy = sample_episodes(mdp, behaviour, 20, 0), target_module(mdp, target)
    with pytest.raises(ValueError, match="tabular=True"):
        estimate(data, policy, method="dualdice", gamma=0.9)
    with pytest.raises(OpereError, match="fqe needs a Q model"):
        estimate(data, policy, method="fqe", gamma=0.9)
    with pytest.raises(ValueError, match="unknown method"):
        estimate(data, policy, method="magic", gamma=0.9)
    with pytest.raises(ValueError, match="gamma"):
        estimate(data, policy, method="is", gamma=1.5)
    data.set("observation", data.get("observation").float())
    uniform = lambda td: td.set(("target", "action_probs"), torch.full((len(td), 2), 0.5))  # noqa: E731
    with pytest.raises(OpereError, match="int64 state indices"):
        estimate(data, uniform, method="fqe", gamma=0.9, tabular=True)


def test_policy_that_writes_nothing() -> None:
    mdp, (behaviour, _) = MDPS["chain"], POLICIES["chain"]
    with pytest.raises(OpereError, match="did not write"):
        estimate(sample_episodes(mdp, behaviour, 20, 0), lambda td: td, method="is", gamma=0.9)
