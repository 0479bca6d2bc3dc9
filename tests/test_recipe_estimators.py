"""The recipe's own estimators (``train_fqe``, ``train_is``, ``train_dice`` and the per-state readers of
``opere_mc_td_utils``, on the models ``make_models`` builds from the recipe's YAML: hidden width 128,
finite-horizon over the mission budget) against exact backward induction on a finite-horizon random MDP
(:mod:`tests.finite_mdp`: γ = 1, horizon 10, time in the state, ends truncated as the simulator writes them,
batch 32, target ≠ behaviour).

One thing differs from the recipe: each MobileNetV3-Small image encoder is replaced by the image's mean
colour (3 features), which is all that tells the MDP's states apart in its images. On this machine (one
shared core) a MobileNetV3 step at batch 32 takes 0.5-1 s, so the few thousand steps these fits need
would take an hour; everything after the encoders (the 128-wide heads, b(τ), the losses, the training
loops) is the recipe's.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torch import nn

import opere_rl.modules.candidates
import opere_rl.modules.value
from opere_rl import keys
from opere_rl.errors import OpereError
from opere_rl.metrics import nrmse
from opere_rl.modules import FiniteHorizonValueNet, DualEncoderValueNet
from opere_rl.modules.encoders import to_normalised_float
from opere_rl.training import OfflineTraining
from tests.finite_mdp import HORIZON, N_STATES, FiniteMDP, logged_episodes, random_mdp

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
from opere_mc_td_utils import (  # noqa: E402
    dice_estimate, ensemble_predictions, make_models, q_state_values, target_scale, train_dice, train_fqe, train_is,
)

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "opere_mc_td.yaml"
TOLERANCE = 0.05  # of the exact values' range over the logged (τ, s)

pytestmark = pytest.mark.usefixtures("one_torch_thread")


class MeanColour(nn.Module):
    """An image's mean colour [..., 3], ImageNet-normalised: the stand-in for MobileNetV3 (module docstring)."""

    out_features = 3

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return to_normalised_float(images).mean(dim=(-2, -1))


@pytest.fixture
def cheap_encoders(monkeypatch) -> None:
    for module in (opere_rl.modules.candidates, opere_rl.modules.value):
        monkeypatch.setattr(module, "build_encoder", lambda *args, **kwargs: MeanColour())


def recipe_config(**baselines):
    cfg = OmegaConf.load(CONFIG)
    cfg.data.gamma = 1.0
    for k, v in baselines.items():
        cfg.baselines[k] = v
    return cfg


def models(cfg, data: TensorDict) -> dict:
    return make_models(cfg.model, cfg.baselines, HORIZON, 0, target_scale(data.get(keys.MC_RETURN)), torch.device("cpu"))


def cell_errors(mdp: FiniteMDP, data: TensorDict, states: torch.Tensor, predicted: torch.Tensor,
                policy: np.ndarray | None = None) -> tuple[float, float]:
    """(worst over the logged (τ, s) of the largest |predicted − V^π_τ(s)|, the exact values' range)."""
    tau = data.get(keys.TIME_LEFT)[:, 0].long()
    exact = torch.as_tensor(mdp.values(mdp.target if policy is None else policy))[tau, states]
    error = (predicted.double() - exact).abs()
    worst = max(float(error[(tau == t) & (states == s)].max()) for t in range(1, HORIZON + 1) for s in range(N_STATES)
                if ((tau == t) & (states == s)).any())
    return worst, float(exact.max() - exact.min())


def test_the_mdp_logs_as_the_simulator_writes_and_its_values_by_hand() -> None:
    mdp = random_mdp(0)
    data, states = logged_episodes(mdp, 3, seed=1)
    nexts = data.get(keys.NEXT)
    assert not nexts.get(keys.TERMINATED).any() and nexts.get(keys.TRUNCATED)[:, 0].tolist() == [t == HORIZON - 1 for t in data[keys.STEP].tolist()]
    assert data[keys.TIME_LEFT][:HORIZON, 0].tolist() == list(range(HORIZON, 0, -1)) and nexts[keys.TIME_LEFT][HORIZON - 1, 0] == 0
    v = mdp.values(mdp.target)  # V_1(s) = Σ_a π r, V_2(s) = Σ_a π (r + Σ_s' P V_1(s'))
    v1 = (mdp.target * mdp.reward).sum(-1)
    np.testing.assert_allclose(v[1], v1)
    np.testing.assert_allclose(v[2], (mdp.target * (mdp.reward + mdp.transition @ v1)).sum(-1))
    assert torch.equal(data[keys.PIXELS][:, :, 0, 0].argmax(-1), states)


def test_fqe_recovers_the_target_policys_values_not_the_behaviours(cheap_encoders) -> None:
    """FQE as the recipe runs it (a hard target copy after every epoch, b(τ) by backward induction over the whole
    horizon at each): within 5 % of the value range of V^π at every logged (τ, s), where the behaviour's values
    are 25 % of it off (a regression on the behaviour's returns fails; 2.1 % measured at 20 epochs, 4.1 % at 6)."""
    base = random_mdp(0)
    mdp = base.with_target(base.greedy_target())
    data, states = logged_episodes(mdp, 60, seed=1)
    loss = models(recipe_config(), data)["FQE"]
    assert train_fqe(loss, data, OfflineTraining(epochs=20, batch_size=32, lr=1e-3), 0, None) == []
    predicted = q_state_values(loss, data)
    worst, value_range = cell_errors(mdp, data, states, predicted)
    assert worst < TOLERANCE * value_range
    behaviour_gap, _ = cell_errors(mdp, data, states, predicted, policy=mdp.behaviour)
    assert behaviour_gap > 4 * TOLERANCE * value_range  # it is V^π it fits, not the behaviour's V


def test_is_regression_on_ours_finite_horizon_network(cheap_encoders) -> None:
    """IS on equal terms: the per-decision IS targets (unclipped: unbiased) regressed by Ours' finite-horizon
    network (b(τ) + image residual) with Ours' budget. Its error is IS's variance, not the network's: with
    importance ratios up to 2.4 over 10 steps the mean of the targets in a single (τ, s) cell is up to 49 % of
    the value range off at 150 episodes, and the regression, pooling the cells through b(τ), gets within 13 %
    (measured; 10 % at 300 episodes), so the bound here is 20 %, not 5 %. The paper's image-only network, which
    cannot read τ, is far off on the same targets."""
    mdp = random_mdp(0)
    data, states = logged_episodes(mdp, 150, seed=2)
    cfg = recipe_config(is_weights="clipped", is_clip=None, is_weight_clip=None)
    untrained = models(cfg, data)["IS"]
    assert all(isinstance(m, FiniteHorizonValueNet) for m in untrained.members)
    assert untrained.in_keys == [keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT]
    training = OfflineTraining(epochs=12, batch_size=32, lr=1e-3)
    train_is(untrained, data, cfg.model, training, cfg.baselines, 0, None)
    worst, value_range = cell_errors(mdp, data, states, ensemble_predictions(untrained, data)["value"])
    assert worst < 0.2 * value_range
    paper_cfg = recipe_config(is_weights="clipped", is_clip=None, is_weight_clip=None, is_network="image_only")
    paper = models(paper_cfg, data)["IS"]
    assert paper.in_keys == [keys.PIXELS, keys.MAP_IMAGE] and isinstance(paper.members[0], DualEncoderValueNet)
    train_is(paper, data, paper_cfg.model, training, paper_cfg.baselines, 0, None)
    paper_worst, _ = cell_errors(mdp, data, states, ensemble_predictions(paper, data)["value"])
    assert paper_worst > 2 * worst
    with pytest.raises(OpereError, match="is_network"):
        models(recipe_config(is_network="both"), data)


def test_is_self_normalised_by_default_and_closer_than_unbiased_is(cheap_encoders) -> None:
    """The recipe's default IS targets (``is_weights=self_normalised``: WPDIS, biased at a finite number of missions
    but bounded) regressed as above, on four logged datasets of 150 episodes: the worst (τ, s) error is below the
    unbiased per-decision targets' in at least 3 of 4 and its median under 10 % of the value range (measured:
    4.4-16.6 %, median 7 %, against 13-27 % unbiased)."""
    mdp = random_mdp(0)
    training = OfflineTraining(epochs=12, batch_size=32, lr=1e-3)
    errors = {"self_normalised": [], "unbiased": []}
    for seed in (2, 3, 4, 7):
        data, states = logged_episodes(mdp, 150, seed=seed)
        for name, cfg in (("self_normalised", recipe_config()),
                          ("unbiased", recipe_config(is_weights="clipped", is_clip=None, is_weight_clip=None))):
            value = models(cfg, data)["IS"]
            train_is(value, data, cfg.model, training, cfg.baselines, 0, None)
            worst, value_range = cell_errors(mdp, data, states, ensemble_predictions(value, data)["value"])
            errors[name].append(worst / value_range)
    assert sum(a < b for a, b in zip(errors["self_normalised"], errors["unbiased"])) >= 3
    assert float(np.median(errors["self_normalised"])) < 0.1
    with pytest.raises(OpereError, match="is_weights"):
        models_cfg = recipe_config(is_weights="normalised")
        train_is(models(models_cfg, data)["IS"], data, models_cfg.model, training, models_cfg.baselines, 0, None)


@pytest.mark.xfail(strict=True, reason="measured: DICE's gradient descent-ascent (Adam, constant lr, the recipe's loop) does not "
                   "converge here: value 3.75, 6.47, 3.56, 1.63, 1.18, 1.21 after 10, 20, ..., 60 epochs for an exact 5.09, "
                   "normaliser 0.66, 0.96, 1.02, 1.91, 1.21, 1.22")
def test_bestdice_policy_value_and_its_normaliser(cheap_encoders) -> None:
    """BestDICE (ζ ≥ 0, λ) on the finite-horizon ν and ζ: its self-normalised policy value within 5 % of the
    exact E_{μ₀}[V^π_H], its normaliser E_D[ζ n] within 5 % of 1."""
    mdp = random_mdp(0)
    data, _ = logged_episodes(mdp, 60, seed=3)
    cfg = recipe_config(dice="bestdice")
    loss = models(cfg, data)["DICE"]
    train_dice(loss, data, OfflineTraining(epochs=60, batch_size=32, lr=1e-3), cfg.baselines, 0, None)
    estimate = dice_estimate(loss, data)
    assert abs(estimate["value"] - mdp.target_value()) < TOLERANCE * mdp.target_value()
    assert abs(estimate["normaliser"] - 1.0) < TOLERANCE


@pytest.mark.xfail(strict=True, reason="measured: the primal setting's gradient descent-ascent (the recipe's Adam, constant lr) "
                   "oscillates instead of converging: worst (τ, s) error 21 % of the value range after one epoch (ν starts "
                   "from the MC returns), lowest 13 % at epochs 5-6, then between 39 % and 112 % (112 % at epoch 60) at "
                   "lr 1e-4; at lr 1e-3 19 % after one epoch, then 31-1008 % over 40 epochs, and with α_Q = 0.1 31-2238 %: "
                   "ζ's objective is linear (α_ζ = 0), and the swings grow. Also measured: Adam with ν and ζ at separate "
                   "rates (ζ 10 or 100 × slower), optimistic Adam, extragradient Adam, a proximal term on ζ: lowest 11 % "
                   "(optimistic Adam at lr 1e-4, epoch 8), none settling (41-1192 % at epoch 40). The saddle point is "
                   "right and the gradient field slow: with ν and ζ tabular over (τ, s), full-batch descent-ascent on "
                   "this loss reaches the linear solve's saddle only after 10,000 steps at its largest stable step "
                   "(test_baselines' finite-horizon DICE test), against the 1,140 minibatch steps here; FQE's network "
                   "on these same episodes gets within 4.5 %")
def test_primal_dice_per_state_values(cheap_encoders) -> None:
    """The primal-regularised DICE (the recipe's per-state column): Σ_a π ν within 5 % of the value range of V^π
    at every logged (τ, s)."""
    mdp = random_mdp(0)
    data, states = logged_episodes(mdp, 60, seed=3)
    cfg = recipe_config(dice="primal")
    loss = models(cfg, data)["DICE"]
    train_dice(loss, data, OfflineTraining(epochs=60, batch_size=32, lr=1e-4), cfg.baselines, 0, None)
    worst, value_range = cell_errors(mdp, data, states, q_state_values(loss, data))
    assert worst < TOLERANCE * value_range


def test_every_estimator_keeps_the_epoch_its_validation_missions_chose(cheap_encoders) -> None:
    """With validation missions (the target policy's), IS, FQE and DICE score each epoch as Ours does (NRMSE against
    the missions' MC returns, epoch 0 before any gradient step) and keep the best: recomputed from the returned
    models, the validation NRMSE is the curve's minimum, and patience stops a run that stops improving."""
    mdp = random_mdp(0)
    data, _ = logged_episodes(mdp, 20, seed=5)
    validation, _ = logged_episodes(mdp, 6, seed=6, policy=mdp.target)
    truth = validation.get(keys.MC_RETURN)[:, 0]
    cfg = recipe_config()
    fitted = models(cfg, data)
    training = OfflineTraining(epochs=5, batch_size=32, lr=1e-3)
    curves = {
        "IS": train_is(fitted["IS"], data, cfg.model, training, cfg.baselines, 0, None, validation=validation),
        "FQE": train_fqe(fitted["FQE"], data, training, 0, None, validation=validation),
        "DICE": train_dice(fitted["DICE"], data, training, cfg.baselines, 0, None, validation=validation),
    }
    kept = {"IS": ensemble_predictions(fitted["IS"], validation)["value"],
            "FQE": q_state_values(fitted["FQE"], validation), "DICE": q_state_values(fitted["DICE"], validation)}
    for name, curve in curves.items():
        assert len(curve) == training.epochs + 1
        assert nrmse(kept[name], truth) == pytest.approx(min(curve), rel=1e-5), name
    assert any(0 < int(np.argmin(c)) < training.epochs for c in curves.values())  # a middle epoch was restored
    stopped = train_dice(models(cfg, data)["DICE"], data, training, cfg.baselines, 0, None, validation=validation, patience=1)
    first_worse = next((i for i in range(1, len(curves["DICE"])) if curves["DICE"][i] >= min(curves["DICE"][:i])), None)
    assert stopped == (curves["DICE"] if first_worse is None else curves["DICE"][: first_worse + 1])


def test_train_dice_refuses_gamma_one_without_an_end_and_weights_the_first_steps(cheap_encoders) -> None:
    mdp = random_mdp(0)
    data, _ = logged_episodes(mdp, 4, seed=4)
    cfg = recipe_config()
    no_time = data.exclude(keys.TIME_LEFT, (keys.NEXT, keys.TIME_LEFT))
    loss = models(cfg, data)["DICE"]
    with pytest.raises(OpereError, match="time left"):
        train_dice(loss, no_time, OfflineTraining(epochs=1), cfg.baselines, 0, None)
    train_dice(loss, data, OfflineTraining(epochs=1), cfg.baselines, 0, None)
    assert loss.first_step_share == pytest.approx(1 / HORIZON)
    # the mission's end (no time left, truncated) is terminal for DICE; the steps before it are not
    discount = loss.discount(data.get(keys.NEXT))[:, 0]
    assert discount.tolist() == [0.0 if t == HORIZON - 1 else 1.0 for t in data[keys.STEP].tolist()]
