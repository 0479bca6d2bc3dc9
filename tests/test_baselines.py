"""The off-policy baseline losses (FQE, BC, IS, DICE) and the neural estimators, against hand computations and exact values."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from opere_rl.modules import MinEnsembleValue
from opere_rl.objectives import (
    DICE_VARIANTS,
    BehaviourCloningLoss,
    DICELoss,
    FQELoss,
    ISValueLoss,
    importance_weighted_returns,
    fqe_state_value,
    masked_log_probs,
    write_action_log_prob,
)
from opere_rl.ope import estimate, tabular
from opere_rl.ope.neural import NeuralTraining
from tests.finite_mdp import HORIZON, N_ACTIONS, N_STATES, logged_episodes, random_mdp
from tests.test_ope import MDPS, POLICIES, exact_value, sample_episodes, target_module

B, K = 6, 4


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def q_network(dropout: float = 0.0) -> TensorDictModule:
    torch.manual_seed(0)
    net = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Dropout(dropout), nn.Linear(8, K))
    return TensorDictModule(net, in_keys=["observation"], out_keys=["action_value"])


def transitions() -> TensorDict:
    generator = torch.Generator().manual_seed(1)
    mask = torch.rand(B, K, generator=generator) > 0.4
    mask[:, 0] = True
    terminated = torch.tensor([False, True, False, False, True, False]).unsqueeze(-1)
    truncated = torch.tensor([False, False, True, False, False, False]).unsqueeze(-1)
    return TensorDict(
        observation=torch.randn(B, 3, generator=generator),
        action=torch.randint(K, (B,), generator=generator),
        next=TensorDict(
            observation=torch.randn(B, 3, generator=generator),
            reward=torch.randn(B, 1, generator=generator),
            terminated=terminated,
            truncated=truncated,
            done=terminated | truncated,
            candidate_mask=mask,
            target=TensorDict(action_probs=torch.softmax(torch.randn(B, K, generator=generator), -1), batch_size=[B]),
            batch_size=[B],
        ),
        batch_size=[B],
    )


# --- FQE --------------------------------------------------------------------------------------------


def test_fqe_targets_by_hand_respect_the_mask() -> None:
    net, td = q_network(), transitions()
    loss = FQELoss(net, gamma=0.9)
    with torch.no_grad():
        next_q = net.module(td["next", "observation"])
    mask, probs = td["next", "candidate_mask"], td["next", "target", "action_probs"]
    restricted = probs * mask / (probs * mask).sum(-1, keepdim=True)  # no probability on masked candidates
    value = (restricted * next_q).sum(-1, keepdim=True)
    expected = td["next", "reward"] + 0.9 * (~td["next", "terminated"]).float() * value  # truncated steps bootstrap
    torch.testing.assert_close(loss.targets(td), expected)
    # Q on masked candidates is ignored, whatever its value
    torch.testing.assert_close(fqe_state_value(next_q.masked_fill(~mask, float("inf")), probs, mask), value)
    out = loss(td)
    q_taken = net.module(td["observation"]).gather(-1, td["action"][:, None])
    torch.testing.assert_close(out["loss_qvalue"], (q_taken - expected).square().mean())


def test_fqe_target_network_gets_no_gradient_and_follows_the_updates() -> None:
    net, td = q_network(), transitions()
    loss = FQELoss(net, gamma=0.9, tau=0.1)
    before = loss.target_q_network_params.clone()
    optimiser = torch.optim.SGD(loss.parameters(), lr=0.5)
    loss(td)["loss_qvalue"].backward()
    assert all(p.grad is None and not p.requires_grad for p in loss.target_q_network_params.values(True, True))
    assert all(p.grad is not None for p in loss.q_network_params.values(True, True))
    assert len(list(loss.parameters())) == len(list(net.parameters()))  # the optimiser never sees the target
    optimiser.step()
    torch.testing.assert_close(loss.target_q_network_params.data, before.data)  # frozen until updated
    loss.update_target()
    expected = before.data.apply(lambda old, new: 0.9 * old + 0.1 * new, loss.q_network_params.data)
    torch.testing.assert_close(loss.target_q_network_params.data, expected)

    hard = FQELoss(q_network(), gamma=0.9, hard_update_period=2)
    initial = hard.target_q_network_params.data.clone()
    hard.q_network_params.data.apply_(lambda p: p.add_(1.0))
    hard.update_target()
    torch.testing.assert_close(hard.target_q_network_params.data, initial)
    hard.update_target()
    torch.testing.assert_close(hard.target_q_network_params.data, hard.q_network_params.data)


def test_fqe_target_network_runs_in_eval_mode_and_a_given_target_is_used() -> None:
    net, td = q_network(dropout=0.5), transitions()
    loss = FQELoss(net, gamma=0.9)
    torch.testing.assert_close(loss.targets(td), loss.targets(td))  # no dropout in the target
    assert net.training
    other = q_network()
    other.module[0].weight.data.mul_(2.0)
    given = FQELoss(q_network(), other, gamma=0.9)
    torch.testing.assert_close(given.target_q_network_params["module", "0", "weight"], other.module[0].weight.data)


def test_fqe_keys_are_configurable() -> None:
    td = transitions()
    td.rename_key_(("next", "target", "action_probs"), ("next", "pi"))
    loss = FQELoss(q_network(), gamma=0.9)
    loss.set_keys(action_probs="pi")
    assert ("next", "pi") in loss.in_keys
    assert torch.isfinite(loss(td)["loss_qvalue"])


# --- behaviour cloning ------------------------------------------------------------------------------


def test_bc_recovers_a_softmax_behaviour_policy() -> None:
    generator = torch.Generator().manual_seed(0)
    n = 4000
    observation = torch.randn(n, 3, generator=generator)
    weights = torch.tensor([[1.0, -0.5, 0.0], [0.0, 1.0, 0.5], [-1.0, 0.0, 1.0], [0.5, 0.5, -0.5]])
    mask = torch.rand(n, K, generator=generator) > 0.3
    mask[:, 1] = True
    true_log_probs = masked_log_probs(observation @ weights.T, mask)
    action = torch.multinomial(true_log_probs.exp(), 1, generator=generator).squeeze(-1)
    data = TensorDict(observation=observation, action=action, candidate_mask=mask, batch_size=[n])

    torch.manual_seed(0)
    policy = TensorDictModule(nn.Linear(3, K), in_keys=["observation"], out_keys=["logits"])
    loss = BehaviourCloningLoss(policy)
    optimiser = torch.optim.Adam(loss.parameters(), lr=0.05)
    for _ in range(300):
        optimiser.zero_grad()
        loss(data)["loss_bc"].backward()
        optimiser.step()

    fitted = masked_log_probs(policy(data.copy())["logits"].detach(), mask)
    p = true_log_probs.exp()
    kl = (p * (true_log_probs - fitted)).where(mask, 0.0).sum(-1).mean()
    assert kl < 0.01, kl
    assert fitted.exp().where(~mask, 0.0).abs().max() == 0  # no probability on masked candidates

    write_action_log_prob(policy, data)
    torch.testing.assert_close(data["action_log_prob"], fitted.gather(-1, action[:, None]).squeeze(-1))
    assert "logits" not in data.keys()


# --- importance-weighted MC -------------------------------------------------------------------------


def is_episodes() -> TensorDict:
    """Two episodes (lengths 3 and 2); behaviour 1/2 everywhere, target probabilities chosen for simple ratios."""
    action = torch.tensor([0, 1, 0, 1, 1])
    target = torch.tensor([[0.8, 0.2], [0.3, 0.7], [0.5, 0.5], [0.9, 0.1], [0.2, 0.8]])
    return TensorDict(
        observation=torch.randn(5, 3, generator=torch.Generator().manual_seed(0)),
        action=action,
        action_log_prob=torch.full((5,), np.log(0.5), dtype=torch.float32),
        episode=torch.tensor([4, 4, 4, 7, 7]),
        target=TensorDict(action_probs=target, batch_size=[5]),
        next=TensorDict(reward=torch.tensor([[1.0], [2.0], [3.0], [4.0], [5.0]]), batch_size=[5]),
        batch_size=[5],
    )


def test_is_targets_by_hand() -> None:
    td = is_episodes()
    net = MinEnsembleValue(nn.Linear(3, 1), num_members=2, in_keys=["observation"], seed=0)
    rho = [1.6, 1.4, 1.0, 0.2, 1.6]  # π(a_t|s_t) / 0.5
    g = 0.5
    per_decision = [
        rho[0] * (1 + g * rho[1] * (2 + g * rho[2] * 3)),
        rho[1] * (2 + g * rho[2] * 3),
        rho[2] * 3,
        rho[3] * (4 + g * rho[4] * 5),
        rho[4] * 5,
    ]
    loss = ISValueLoss(net, gamma=g)
    torch.testing.assert_close(loss.ratios(td), torch.tensor(rho))
    torch.testing.assert_close(loss.targets(td).squeeze(-1), torch.tensor(per_decision))

    clipped = [min(r, 1.5) for r in rho]
    expected = [clipped[2] * 3, clipped[4] * 5]
    torch.testing.assert_close(ISValueLoss(net, gamma=g, clip=1.5).targets(td).squeeze(-1)[[2, 4]], torch.tensor(expected))

    trajectory = [
        rho[0] * rho[1] * rho[2] * (1 + g * 2 + g * g * 3),
        rho[1] * rho[2] * (2 + g * 3),
        rho[2] * 3,
        rho[3] * rho[4] * (4 + g * 5),
        rho[4] * 5,
    ]
    got = ISValueLoss(net, gamma=g, per_decision=False).targets(td).squeeze(-1)
    torch.testing.assert_close(got, torch.tensor(trajectory))

    # the cumulative weight capped at 2 (by hand): 1.6·1.4 = 2.24 and 1.6·1.4·1.0 are capped, 0.2·1.6 is not
    capped = [1.6 * 1 + g * 2 * 2 + g * g * 2 * 3, 1.4 * 2 + g * 1.4 * 3, 3.0, 0.2 * 4 + g * 0.32 * 5, 1.6 * 5]
    torch.testing.assert_close(ISValueLoss(net, gamma=g, weight_clip=2.0).targets(td).squeeze(-1), torch.tensor(capped))
    capped_trajectory = [2 * (1 + g * 2 + g * g * 3), 1.4 * (2 + g * 3), 3.0, 0.32 * (4 + g * 5), 1.6 * 5]
    got = ISValueLoss(net, gamma=g, weight_clip=2.0, per_decision=False).targets(td).squeeze(-1)
    torch.testing.assert_close(got, torch.tensor(capped_trajectory))
    # a cap no weight reaches changes nothing
    torch.testing.assert_close(ISValueLoss(net, gamma=g, weight_clip=100.0).targets(td), loss.targets(td))

    # self-normalised (WPDIS), by hand: each w_{t:k} over its mean across the episodes with a step t; the second
    # episode, ended after two steps, keeps its last weight 0.32 and earns nothing at offset 2
    wpdis = [
        1.6 / 0.9 * 1 + g * 2.24 / 1.28 * 2 + g * g * 2.24 / 1.28 * 3,  # means at t = 0: 0.9, 1.28, 1.28
        1.4 / 1.5 * 2 + g * 1.4 / 1.5 * 3,  # at t = 1: 1.5, 1.5
        3.0,  # t = 2: the first episode alone
        0.2 / 0.9 * 4 + g * 0.32 / 1.28 * 5,
        1.6 / 1.5 * 5,
    ]
    torch.testing.assert_close(ISValueLoss(net, gamma=g, weighted=True).targets(td).squeeze(-1), torch.tensor(wpdis))
    weighted_trajectory = [2.24 / 1.28 * (1 + g * 2 + g * g * 3), 1.4 / 1.5 * (2 + g * 3), 3.0, 0.32 / 1.28 * (4 + g * 5),
                           1.6 / 1.5 * 5]
    got = ISValueLoss(net, gamma=g, weighted=True, per_decision=False).targets(td).squeeze(-1)
    torch.testing.assert_close(got, torch.tensor(weighted_trajectory))
    with pytest.raises(ValueError, match="not clipped"):
        ISValueLoss(net, gamma=g, weighted=True, weight_clip=2.0)

    out = loss(td)
    members = torch.stack([m(td["observation"]) for m in net.members], -2)
    expected_loss = (members - torch.tensor(per_decision)[:, None, None]).square().mean()
    torch.testing.assert_close(out["loss_value"], expected_loss)
    out["loss_value"].backward()
    assert all(p.grad is not None for p in loss.value_network_params.values(True, True))



def test_self_normalised_weights_over_long_episodes_stay_finite_and_exact() -> None:
    """Where every episode has the same ratios (30 at each of 300 steps: Π ρ = 30³⁰⁰ overflows float64), every
    weight equals its mean, so the self-normalised targets are the plain returns; per decision and trajectory-wise."""
    steps, episodes = 300, 3
    reward = torch.rand(steps * episodes)
    episode = torch.arange(episodes).repeat_interleave(steps)
    returns = reward.reshape(episodes, steps).flip(-1).cumsum(-1).flip(-1).reshape(-1)
    for per_decision in (True, False):
        got = importance_weighted_returns(reward, torch.full_like(reward, 30.0), episode, 1.0, per_decision=per_decision,
                                          weighted=True)
        torch.testing.assert_close(got, returns)
    with pytest.raises(ValueError, match="not clipped"):
        importance_weighted_returns(reward, torch.ones_like(reward), episode, 1.0, weighted=True, weight_clip=5.0)

# --- DICE -------------------------------------------------------------------------------------------


def one_hot_steps(name: str, n_episodes: int, seed: int) -> tuple[TensorDict, TensorDict]:
    """Logged episodes of MDP ``name``, and their steps as DICELoss reads them (one-hot observations, target probabilities)."""
    mdp, (behaviour, target) = MDPS[name], POLICIES[name]
    data = sample_episodes(mdp, behaviour, n_episodes, seed)
    n_obs = (mdp.horizon + 1) * mdp.n_states
    policy = torch.as_tensor(target, dtype=torch.float32)
    steps = data.clone()
    for prefix in ((), ("next",)):
        obs = data[(*prefix, "observation")]
        steps[(*prefix, "observation")] = nn.functional.one_hot(obs, n_obs).float()
        steps[(*prefix, "target", "action_probs")] = policy[obs % mdp.n_states]
    return data, steps


def trained_linear_dice(steps: TensorDict, gamma: float, **settings) -> tuple[DICELoss, TensorDictModule, TensorDict]:
    """DICELoss (``settings``) with linear ν and ζ over the one-hot observations, 1000 SGD steps on all of
    ``steps`` (Adam circles this bilinear saddle point): the loss, ν and the last step's output."""
    torch.manual_seed(0)
    features, actions = steps["observation"].shape[-1], steps["target", "action_probs"].shape[-1]
    nu = TensorDictModule(nn.Linear(features, actions), in_keys=["observation"], out_keys=["nu"])
    zeta = TensorDictModule(nn.Linear(features, actions), in_keys=["observation"], out_keys=["zeta"])
    loss = DICELoss(nu, zeta, gamma=gamma, **settings)
    optimiser = torch.optim.SGD(loss.parameters(), lr=0.1)
    for _ in range(1000):
        out = loss(steps)
        optimiser.zero_grad()
        (out["loss_nu"] + out["loss_zeta"] + out["loss_lambda"]).backward()
        optimiser.step()
    return loss, nu, out


@pytest.mark.parametrize("variant", ["bestdice", "dualdice"])
def test_dice_loss_converges_on_a_tiny_mdp(variant: str) -> None:
    name = "bandit"
    mdp, target = MDPS[name], POLICIES[name][1]
    data, steps = one_hot_steps(name, 2000, seed=0)
    loss, _, out = trained_linear_dice(steps, mdp.gamma, **DICE_VARIANTS[variant])
    # the saddle point on the data: ζ(a) = π(a) / μ̂(a) for a one-step bandit, μ̂ the logged action frequencies
    frequencies = torch.bincount(steps["action"], minlength=3).float() / len(steps)
    ratio = torch.as_tensor(target[0], dtype=torch.float32) / frequencies
    torch.testing.assert_close(loss.correction(steps).detach().squeeze(-1), ratio[steps["action"]], atol=1e-3, rtol=1e-3)
    tabular = estimate(data, target_module(mdp, target), method=variant, gamma=mdp.gamma, tabular=True, n_bootstrap=2)
    assert out["value_estimate"] == pytest.approx(tabular.value, abs=1e-3)
    assert abs(float(out["value_estimate"]) - exact_value(mdp, target)) < 0.05
    if variant == "bestdice":
        assert out["normaliser"] == pytest.approx(1.0, abs=1e-3)


def test_primal_dice_nu_is_q_pi_on_a_bandit() -> None:
    """The primal-regularised variant (α_Q = 1, α_ζ = 0, no λ): maximising over ζ forces every Bellman residual
    to 0, so ν(a) is the logged mean reward of arm a (Q^π on the data) and Σ_a π ν the target's value."""
    name = "bandit"
    mdp, target = MDPS[name], POLICIES[name][1]
    _, steps = one_hot_steps(name, 2000, seed=0)
    loss, nu, _ = trained_linear_dice(steps, mdp.gamma, first_step_share=1.0, **DICE_VARIANTS["primal"])
    actions, rewards = steps["action"], steps["next", "reward"][:, 0]
    means = torch.stack([rewards[actions == a].mean() for a in range(3)])
    with torch.no_grad():
        q = nu(steps[:1].clone())["nu"][0]
        value = loss.state_value(steps[:1]).item()
    torch.testing.assert_close(q, means, atol=1e-2, rtol=0)
    assert value == pytest.approx(float(torch.as_tensor(target[0], dtype=torch.float32) @ means), abs=1e-2)
    assert abs(value - exact_value(mdp, target)) < 0.05


def test_dice_ends_where_no_time_is_left_and_without_an_end_has_no_saddle_point() -> None:
    """With γ = 1 and truncated (not terminated) ends, nothing ends a step: adding a constant to ν changes no
    Bellman residual (ζ's loss) and moves ν's loss by that constant (the initial term's), without bound. ``("next", "time_left")``
    reaching 0 ends the step (γ' = 0), so the constant then changes the residuals at the mission's last steps."""
    mdp = MDPS["chain"]
    _, steps = one_hot_steps("chain", 20, seed=0)
    steps["next", "truncated"] = steps["next", "done"].clone()
    steps["next", "terminated"] = torch.zeros_like(steps["next", "done"])
    features = steps["observation"].shape[-1]
    torch.manual_seed(0)
    nu_net, zeta_net = nn.Linear(features, 2), nn.Linear(features, 2)
    nu = TensorDictModule(nu_net, in_keys=["observation"], out_keys=["nu"])
    zeta = TensorDictModule(zeta_net, in_keys=["observation"], out_keys=["zeta"])
    share = float((steps["step"] == 0).float().mean())
    loss = DICELoss(nu, zeta, gamma=1.0, first_step_share=share)

    def shifted(data: TensorDict, c: float) -> TensorDict:
        with torch.no_grad():
            nu_net.bias.add_(c)
            out = loss(data)
            nu_net.bias.sub_(c)
        return out

    base, up = shifted(steps, 0.0), shifted(steps, 5.0)
    torch.testing.assert_close(up["loss_zeta"], base["loss_zeta"])
    torch.testing.assert_close(up["loss_nu"] - base["loss_nu"], torch.tensor(5.0))  # the initial term's: unbounded
    assert loss.discount(steps["next"]).min() == 1.0  # nothing ends
    timed = steps.clone()
    horizon = mdp.horizon
    timed["time_left"] = (horizon - timed["step"]).float()[:, None]
    timed["next", "time_left"] = timed["time_left"] - 1
    ends = (timed["next", "time_left"] <= 0).float()
    torch.testing.assert_close(loss.discount(timed["next"]), 1.0 - ends)
    assert (ends > 0).any()
    base, up = shifted(timed, 0.0), shifted(timed, 5.0)
    assert not torch.allclose(up["loss_zeta"], base["loss_zeta"])


def finite_horizon_cell_steps(episodes: int, seed: int) -> tuple[TensorDict, dict[str, torch.Tensor]]:
    """Behaviour missions of :mod:`tests.finite_mdp` (γ = 1, horizon 10, ends truncated with no time left) as
    DICELoss reads them, the observation a one-hot of the cell (τ, s) (τ the time left, 0 after the end); and
    the cells, actions and the empirical MDP over the cells, its terminal transitions those that end the mission."""
    mdp = random_mdp(0)
    data, states = logged_episodes(mdp, episodes, seed=seed)
    n_cells = (HORIZON + 1) * N_STATES
    next_states = data["next", "pixels"][:, :, 0, 0].argmax(-1)
    time_left = data["time_left"][:, 0].long()
    cell, next_cell = time_left * N_STATES + states, (time_left - 1) * N_STATES + next_states
    policy = torch.as_tensor(mdp.target, dtype=torch.float32)
    n = len(cell)
    steps = TensorDict(
        observation=nn.functional.one_hot(cell, n_cells).float(), action=data["action"], step=data["step"],
        target=TensorDict(action_probs=policy[states], batch_size=[n]),
        next=TensorDict(
            observation=nn.functional.one_hot(next_cell, n_cells).float(), reward=data["next", "reward"],
            done=data["next", "done"], terminated=data["next", "terminated"], time_left=data["next", "time_left"],
            target=TensorDict(action_probs=policy[next_states], batch_size=[n]), batch_size=[n],
        ),
        batch_size=[n],
    )
    model = tabular.empirical_mdp(cell, data["action"], data["next", "reward"][:, 0], next_cell, time_left == 1,
                                  data["step"] == 0, torch.ones(1, n, dtype=torch.float64), n_cells, N_ACTIONS)
    cell_policy = policy[torch.arange(n_cells) % N_STATES].double()
    return steps, {"cell": cell, "action": data["action"], "model": model, "policy": cell_policy}


def test_primal_dice_on_a_finite_horizon_mdp_reaches_the_exact_saddle_point_and_how_slowly() -> None:
    """The recipe's DICE setting (primal, γ = 1, the end where no time is left) with ν and ζ tabular over the
    cells (τ, s): full-batch gradient descent–ascent on DICELoss reaches the saddle point of the linear solve,
    ν = Q^π of the empirical MDP (Σ_a π ν = tabular FQE's V) and ζ = :func:`tabular.dice_saddle_point`'s, to
    1 % of the value range and of ζ's largest value. It needs 10,000 steps at the largest stable step
    (lr 10; lr 20 diverges): after 1,000 the values are still off by more than the value range. So the
    saddle is right, and reaching it takes orders of magnitude more steps than the recipe's budget
    (measured, largest |Σ_a π ν − V|: 5.8 after 1,000 steps, 1.7 after 3,000, 0.025 after 10,000, 0.0007 after
    20,000, for a value range of 5.0; ζ's largest value 284)."""
    steps, tab = finite_horizon_cell_steps(60, seed=3)
    q = tabular.tabular_fqe(tab["model"], tab["policy"], 1.0)[0]
    exact_v = (q * tab["policy"]).sum(-1)[tab["cell"]]
    settings = {k: v for k, v in DICE_VARIANTS["primal"].items() if k != "positive_zeta"}
    exact_zeta = tabular.dice_saddle_point(tab["model"], tab["policy"], 1.0, **settings).zeta[0][tab["cell"], tab["action"]]
    n_cells = steps["observation"].shape[-1]
    nu, zeta = (TensorDictModule(nn.Linear(n_cells, N_ACTIONS, bias=False), in_keys=["observation"], out_keys=[key])
                for key in ("nu", "zeta"))
    for module in (nu, zeta):
        nn.init.zeros_(module.module.weight)
    loss = DICELoss(nu, zeta, gamma=1.0, **DICE_VARIANTS["primal"])
    loss.fit_first_step_share(steps)
    optimiser = torch.optim.SGD(loss.parameters(), lr=10.0)
    errors = {}
    for step in range(1, 10_001):
        out = loss(steps)
        optimiser.zero_grad()
        (out["loss_nu"] + out["loss_zeta"] + out["loss_lambda"]).backward()
        optimiser.step()
        if step in (1_000, 10_000):
            with torch.no_grad():
                errors[step] = (float((loss.state_value(steps)[:, 0].double() - exact_v).abs().max()),
                                float((loss.correction(steps)[:, 0].double() - exact_zeta).abs().max()))
    value_range = float(exact_v.max() - exact_v.min())
    assert errors[10_000][0] < 0.01 * value_range and errors[10_000][1] < 0.01 * float(exact_zeta.abs().max())
    assert errors[1_000][0] > value_range  # far from it at a thousand steps


def test_dice_loss_terms_by_hand() -> None:
    _, steps = one_hot_steps("chain", 3, seed=0)
    features = steps["observation"].shape[-1]
    torch.manual_seed(0)
    nu_net, zeta_net = nn.Linear(features, 2), nn.Linear(features, 2)
    nu = TensorDictModule(nu_net, in_keys=["observation"], out_keys=["nu"])
    zeta = TensorDictModule(zeta_net, in_keys=["observation"], out_keys=["zeta"])
    loss = DICELoss(nu, zeta, gamma=0.9)
    loss.lagrange.data.fill_(0.3)
    out = loss(steps)
    with torch.no_grad():
        a = steps["action"][:, None]
        nu_sa = nu_net(steps["observation"]).gather(-1, a)
        v_next = (nu_net(steps["next", "observation"]) * steps["next", "target", "action_probs"]).sum(-1, keepdim=True)
        v_0 = (nu_net(steps["observation"]) * steps["target", "action_probs"]).sum(-1)[steps["step"] == 0].mean()
        z = zeta_net(steps["observation"]).gather(-1, a).square()
        discount = 0.9 * (~steps["next", "terminated"]).float()
        n = 1 - discount
        r = steps["next", "reward"]
        residual = r + discount * v_next - nu_sa - 0.3 * n
    torch.testing.assert_close(out["loss_nu"], v_0 + (z * residual).mean())
    torch.testing.assert_close(out["loss_zeta"], -(z * residual).mean() + (z * z).mean() / 2)
    torch.testing.assert_close(out["loss_lambda"], 0.3 * (1 - (z * n).mean()))
    torch.testing.assert_close(out["value_estimate"], (z * r).mean() / (z * n).mean())
    # the initial term weighted by the dataset's share p of first steps: mean(1[step = 0] Σ_a π ν) / p, unbiased for
    # any batch (the plain mean over the batch's first steps is 0 for a batch that holds none)
    share = 0.2
    weighted = DICELoss(nu, zeta, gamma=0.9, first_step_share=share)
    weighted.lagrange.data.fill_(0.3)
    with torch.no_grad():
        first = (steps["step"] == 0).float()
        v_all = (nu_net(steps["observation"]) * steps["target", "action_probs"]).sum(-1)
    torch.testing.assert_close(weighted(steps)["loss_nu"], (first * v_all).mean() / share + (z * residual).mean())
    later = steps[steps["step"] > 0]
    with torch.no_grad():
        torch.testing.assert_close(weighted(later)["loss_nu"], (z * residual)[steps["step"] > 0].mean())  # a batch without one
    firsts = int((steps["step"] == 0).sum())  # fitted from a dataset: its first steps over its steps
    assert DICELoss(nu, zeta, gamma=0.9).fit_first_step_share(steps) == pytest.approx(firsts / len(steps))
    with pytest.raises(ValueError, match="first_step_share"):
        DICELoss(nu, zeta, gamma=0.9, first_step_share=0.0)
    # the primal variant: α_Q E[ν²] / 2 on ν, no ζ regulariser, no λ in the residual
    primal = DICELoss(nu, zeta, gamma=0.9, **{**DICE_VARIANTS["primal"], "positive_zeta": False})
    primal.lagrange.data.fill_(0.3)
    with torch.no_grad():
        z_raw = zeta_net(steps["observation"]).gather(-1, a)
        plain = r + discount * v_next - nu_sa
    out = primal(steps)
    torch.testing.assert_close(out["loss_nu"], v_0 + (z_raw * plain).mean() + nu_sa.square().mean() / 2)
    torch.testing.assert_close(out["loss_zeta"], -(z_raw * plain).mean())


# --- neural estimators through estimate -------------------------------------------------------------


@pytest.mark.parametrize(("method", "steps"), [("fqe", 2000), ("bestdice", 4000), ("dr", 2000), ("wdr", 2000)])
def test_neural_estimates_are_within_10_percent(method: str, steps: int) -> None:
    """The neural estimators, dr and wdr around a neural FQE model of the target policy (no q_function given),
    against the exact value by dynamic programming."""
    name = "random"
    mdp, (behaviour, target) = MDPS[name], POLICIES[name]
    data = sample_episodes(mdp, behaviour, 1000, seed=0)
    budget = NeuralTraining(steps=steps)
    result = estimate(data, target_module(mdp, target), method=method, gamma=mdp.gamma, neural=budget, n_bootstrap=50)
    exact = exact_value(mdp, target)
    assert abs(result.value - exact) < 0.1 * exact, (result, exact)
    assert result.ci_low <= result.value <= result.ci_high and result.n_episodes == 1000


def test_selection_fits_a_q_model_per_policy_for_doubly_robust_methods() -> None:
    """select with neural dr/wdr and no q_function: each candidate's estimate comes from its own FQE model
    (as estimate alone gives it, policy by policy) and lies within 10 % of its exact value."""
    from opere_rl.ope import select

    mdp, (behaviour, target) = MDPS["random"], POLICIES["random"]
    data = sample_episodes(mdp, behaviour, 1000, seed=0)
    policies = {"target": target, "behaviour": behaviour}
    budget = NeuralTraining(steps=2000)
    modules = {name: target_module(mdp, policy) for name, policy in policies.items()}
    selection = select(data, modules, methods=("dr", "wdr"), gamma=mdp.gamma, neural=budget, n_bootstrap=20)
    for method in ("dr", "wdr"):
        for name, policy in policies.items():
            alone = estimate(data, modules[name], method=method, gamma=mdp.gamma, neural=budget, n_bootstrap=20)
            assert selection.estimates[method][name].value == alone.value
            exact = exact_value(mdp, policy)
            assert abs(alone.value - exact) < 0.1 * exact, (method, name, alone, exact)


def test_neural_estimates_are_deterministic_by_seed() -> None:
    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    data = sample_episodes(mdp, behaviour, 50, seed=0)
    budget = NeuralTraining(steps=20, batch_size=32)

    def run(method: str, seed: int) -> float:
        return estimate(data, target_module(mdp, target), method=method, gamma=mdp.gamma, neural=budget, seed=seed, n_bootstrap=2).value

    for method in ("fqe", "dualdice"):
        assert run(method, 0) == run(method, 0) != run(method, 1)


def test_neural_dice_needs_a_budget() -> None:
    mdp, (behaviour, target) = MDPS["chain"], POLICIES["chain"]
    with pytest.raises(ValueError, match="neural=NeuralTraining"):
        estimate(sample_episodes(mdp, behaviour, 10, 0), target_module(mdp, target), method="bestdice", gamma=0.9)


def test_fqe_and_bc_honour_the_loss_mask_and_need_no_candidate_mask() -> None:
    """("collector", "mask") drops steps from the loss; without candidate_mask every candidate counts."""
    td = transitions()
    keep = torch.tensor([True, True, False, True, False, True])
    fqe = FQELoss(q_network(), gamma=0.9)
    masked = td.clone()
    masked["collector", "mask"] = keep
    masked["next", "reward"][~keep] = float("nan")
    torch.testing.assert_close(fqe(masked)["loss_qvalue"], fqe(td[keep].clone())["loss_qvalue"])
    unmasked = td.clone()
    del unmasked["next", "candidate_mask"]
    all_valid = td.clone()
    all_valid["next", "candidate_mask"] = torch.ones_like(td["next", "candidate_mask"])
    torch.testing.assert_close(fqe(unmasked)["loss_qvalue"], fqe(all_valid)["loss_qvalue"])

    policy = TensorDictModule(nn.Linear(3, K), in_keys=["observation"], out_keys=["logits"])
    bc = BehaviourCloningLoss(policy)
    with_mask = td.select("observation", "action")
    with_mask["collector", "mask"] = keep
    torch.testing.assert_close(bc(with_mask)["loss_bc"], bc(td.select("observation", "action")[keep])["loss_bc"])
