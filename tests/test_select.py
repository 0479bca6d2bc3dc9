"""Off-policy selection: metrics by hand, rankings on a bandit with known arm values, paired bootstrap intervals."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from opere_rl.ope import estimate, plot_selection, select, selection_metrics

MEANS = torch.tensor([0.1, 0.3, 0.5, 0.7, 0.9])


def bandit(n: int, seed: int = 0) -> TensorDict:
    """One-step episodes of a 5-armed bandit under a uniform behaviour policy (rewards: arm mean + N(0, 0.1²))."""
    g = torch.Generator().manual_seed(seed)
    action = torch.randint(0, 5, (n,), generator=g)
    reward = MEANS[action] + 0.1 * torch.randn(n, generator=g)
    return TensorDict(
        {
            "action": action,
            "action_log_prob": torch.full((n,), -math.log(5.0)),
            "episode": torch.arange(n),
            "next": {"reward": reward.unsqueeze(-1), "done": torch.ones(n, 1, dtype=torch.bool)},
        },
        [n],
    )


def softmax_policy(temperature: float):
    """π(a) ∝ exp(mean_a / temperature): lower temperature, higher value."""
    probs = (MEANS / temperature).softmax(-1)
    return probs, lambda td: td.set(("target", "action_probs"), probs.expand(td.shape[0], 5))


POLICIES = {f"T={t}": softmax_policy(t) for t in (0.05, 0.1, 0.3, 1.0, 3.0)}
TRUTH = {name: float(probs @ MEANS) for name, (probs, _) in POLICIES.items()}


def test_metrics_by_hand():
    est, true = [3.0, 1.0, 2.0, 0.0], [2.0, 3.0, 1.0, 0.0]
    m = selection_metrics(est, true, k=2, threshold=1.5)
    # ranks of est (3, 1, 2, 0) -> [4, 2, 3, 1]; of true -> [3, 4, 2, 1]; d² = 1 + 4 + 1 + 0 = 6; ρ = 1 - 6·6/(4·15)
    assert m["spearman"] == pytest.approx(1 - 36 / 60)
    assert m["regret@2"] == pytest.approx(3.0 - 2.0)  # top-2 by estimate: policies 0 and 2, best true 2
    assert m["nmse"] == pytest.approx(((1 + 4 + 1 + 0) / 4) / 1.25)  # var(true) = 1.25
    assert m["type_i"] == pytest.approx(1 / 2)  # truly below 1.5: policies 2 (est 2 ≥ 1.5) and 3 (est 0)
    assert m["type_ii"] == pytest.approx(1 / 2)  # truly above: 0 (est 3) and 1 (est 1 < 1.5)
    assert selection_metrics([1.0, 2.0], [1.0, 2.0], k=1)["regret@1"] == 0.0
    with pytest.raises(ValueError):
        selection_metrics([1.0], [1.0])


def test_select_ranks_by_estimate_and_scores_against_truth(tmp_path):
    data = bandit(3000)
    policies = {name: policy for name, (_, policy) in POLICIES.items()}
    result = select(data, policies, methods=("is", "wis"), gamma=1.0, true_values=TRUTH, k=1, threshold=0.6, n_bootstrap=100)
    for method in ("is", "wis"):
        values = {n: estimate(data, policies[n], method=method, gamma=1.0, n_bootstrap=100).value for n in policies}
        assert result.ranking[method] == sorted(policies, key=lambda n: -values[n])
        hand = selection_metrics([values[n] for n in policies], [TRUTH[n] for n in policies], k=1, threshold=0.6)
        for name, value in hand.items():
            metric = result.metrics[method][name]
            assert metric.value == pytest.approx(value)
            assert metric.ci_low <= metric.ci_high
    assert result.ranking["wis"] == sorted(TRUTH, key=lambda n: -TRUTH[n])  # 3000 steps rank these five right
    assert result.metrics["wis"]["spearman"].value == pytest.approx(1.0)
    path = plot_selection(result, tmp_path / "selection.png")
    assert path.stat().st_size > 1000 and path.read_bytes()[:4] == b"\x89PNG"


def test_bootstrap_resamples_pair_up_across_policies():
    """The same seed draws the same episodes for every policy: identical policies get identical resamples,
    and the interval of a metric that cannot vary (two policies whose order never flips) collapses."""
    data = bandit(500, seed=1)
    far_apart = {"best": softmax_policy(0.05)[1], "worst": lambda td: td.set(("target", "action_probs"), torch.tensor([0.96, 0.01, 0.01, 0.01, 0.01]).expand(td.shape[0], 5))}
    truth = {"best": TRUTH["T=0.05"], "worst": 0.96 * 0.1 + 0.01 * 2.4}
    result = select(data, far_apart, methods=("wis",), gamma=1.0, true_values=truth, n_bootstrap=60)
    regret = result.metrics["wis"]["regret@1"]
    assert regret.value == regret.ci_low == regret.ci_high == 0.0
    twin = select(data, {"a": far_apart["best"], "b": far_apart["best"]}, methods=("is",), gamma=1.0, n_bootstrap=30)
    assert twin.estimates["is"]["a"].resamples == twin.estimates["is"]["b"].resamples
    assert len(twin.estimates["is"]["a"].resamples) == 30
