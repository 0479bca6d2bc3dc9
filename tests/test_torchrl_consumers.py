"""The real default value module (a min-ensemble of two dual-encoder MobileNetV3-Small nets on uint8 images)
inside TorchRL's own consumers: value estimators (with and without their vmap path), PPO, A2C and IQL.

Images are 32 px to keep CPU time low; the module and its encoders are the defaults users run.
Estimator outputs are checked against a second code path: the module called directly on s and on s',
then the estimator's recursion written out by hand.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torch.distributions import Categorical
from torchrl.modules import ProbabilisticActor
from torchrl.objectives import A2CLoss, ClipPPOLoss, DiscreteIQLLoss, KLPENPPOLoss
from torchrl.objectives.value import GAE, TD0Estimator, TD1Estimator, TDLambdaEstimator

from opere_rl.keys import NUM_CANDIDATE_FEATURES
from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue, candidate_score_module

PX, B, T, K = 32, 2, 3, 4
GAMMA, LMBDA = 0.9, 0.8


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def default_value(**kwargs) -> MinEnsembleValue:
    return MinEnsembleValue(lambda: DualEncoderValueNet(), num_members=2, **kwargs)


def images() -> torch.Tensor:
    return torch.randint(0, 256, (B, T, 3, PX, PX), dtype=torch.uint8)


def batch(seed: int = 0) -> TensorDict:
    """[B, T] steps as a collector writes them: images, candidates, an action and its log-probability, next flags."""
    torch.manual_seed(seed)
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[0, -1] = True  # one episode ends inside the batch
    obs = lambda: dict(pixels=images(), map_image=images(), candidates=torch.randn(B, T, K, NUM_CANDIDATE_FEATURES))  # noqa: E731
    return TensorDict(
        {
            **obs(),
            "action": torch.randint(0, K, (B, T)),
            "action_log_prob": torch.full((B, T), -torch.log(torch.tensor(float(K)))),
            "logits": torch.zeros(B, T, K),  # the uniform behaviour policy's (KL-penalty PPO reads them)
            "next": {**obs(), "reward": torch.randn(B, T, 1), "done": done, "terminated": done.clone()},
        },
        batch_size=[B, T],
        names=[None, "time"],
    )


def direct_values(value: MinEnsembleValue, td: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
    """V(s), V(s') [B, T, 1] from the module called on s and s' apart, in its current mode (no estimator)."""
    with torch.no_grad():
        return value(td.copy())["state_value"], value(td["next"].copy())["state_value"]


def td_lambda_by_hand(reward, v, v_next, terminated, done, gamma, lmbda):
    """TD(lambda) returns [B, T, 1] by the backward recursion G_t = r_t + γ(1 - term)((1 - λ)V' + λ G_{t+1}), cut at done."""
    returns = torch.zeros_like(reward)
    following = torch.zeros_like(reward[:, 0])
    for t in reversed(range(reward.shape[1])):
        not_term = 1.0 - terminated[:, t].float()
        if t == reward.shape[1] - 1:
            bootstrap = v_next[:, t]
        else:  # an episode ending at t bootstraps from V(s'_t) alone
            bootstrap = torch.where(done[:, t], v_next[:, t], (1 - lmbda) * v_next[:, t] + lmbda * following)
        returns[:, t] = reward[:, t] + gamma * not_term * bootstrap
        following = returns[:, t]
    return returns


def gae_by_hand(reward, v, v_next, terminated, done, gamma, lmbda):
    """GAE advantages [B, T, 1]: A_t = δ_t + γλ(1 - done) A_{t+1}, δ_t = r_t + γ(1 - term)V' - V."""
    adv = torch.zeros_like(reward)
    following = torch.zeros_like(reward[:, 0])
    for t in reversed(range(reward.shape[1])):
        delta = reward[:, t] + gamma * (1.0 - terminated[:, t].float()) * v_next[:, t] - v[:, t]
        adv[:, t] = delta + gamma * lmbda * (1.0 - done[:, t].float()) * following
        following = adv[:, t]
    return adv


ESTIMATORS = {
    "TD0": (lambda v, dv: TD0Estimator(gamma=GAMMA, value_network=v, deactivate_vmap=dv), 0.0),
    "TD1": (lambda v, dv: TD1Estimator(gamma=GAMMA, value_network=v, deactivate_vmap=dv), 1.0),
    "TDLambda": (lambda v, dv: TDLambdaEstimator(gamma=GAMMA, lmbda=LMBDA, value_network=v, deactivate_vmap=dv), LMBDA),
    "GAE": (lambda v, dv: GAE(gamma=GAMMA, lmbda=LMBDA, value_network=v, deactivate_vmap=dv), LMBDA),
}


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimator_eval_mode_matches_hand_recursion(name):
    torch.manual_seed(1)
    value = default_value().eval()
    td = batch()
    v, v_next = direct_values(value, td)
    nxt = td["next"]
    make, lmbda = ESTIMATORS[name]
    if name == "GAE":
        expected = gae_by_hand(nxt["reward"], v, v_next, nxt["terminated"], nxt["done"], GAMMA, lmbda)
    else:
        expected = td_lambda_by_hand(nxt["reward"], v, v_next, nxt["terminated"], nxt["done"], GAMMA, lmbda) - v
    for deactivate_vmap in (False, True):
        out = make(value, deactivate_vmap)(td.copy())
        torch.testing.assert_close(out["advantage"], expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_estimator_train_mode_vmap_matches_loop(name):
    """Train mode (BatchNorm on batch statistics): the vmap path gives the loop path's values and keeps the running stats."""
    torch.manual_seed(2)
    value = default_value().train()
    td = batch()
    make, _ = ESTIMATORS[name]
    stats = {k: b.clone() for k, b in value.named_buffers() if "running" in k}
    vmapped = make(value, False)(td.copy())
    assert all(torch.equal(b, stats[k]) for k, b in value.named_buffers() if "running" in k)
    looped = make(value, True)(td.copy())
    assert any(not torch.equal(b, stats[k]) for k, b in value.named_buffers() if "running" in k)  # the loop updates them
    torch.testing.assert_close(vmapped["advantage"], looped["advantage"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(vmapped["value_target"], looped["value_target"], rtol=1e-4, atol=1e-5)


def test_vmap_vectorized_ensemble_inside_estimator():
    """The ensemble's own vmap path (members stacked) nested in the estimator's vmap, train and eval."""
    torch.manual_seed(3)
    looped, stacked = default_value(seed=0), default_value(seed=0, vectorize="vmap")
    stacked.load_state_dict(looped.state_dict())
    td = batch()
    for mode in ("train", "eval"):
        a = TD0Estimator(gamma=GAMMA, value_network=getattr(looped, mode)())(td.copy())
        b = TD0Estimator(gamma=GAMMA, value_network=getattr(stacked, mode)())(td.copy())
        torch.testing.assert_close(a["advantage"], b["advantage"], rtol=1e-4, atol=1e-5)


def test_select_out_keys_state_value_only():
    torch.manual_seed(4)
    value = default_value().eval()
    td = batch()
    full = TD0Estimator(gamma=GAMMA, value_network=value)(td.copy())
    value.select_out_keys("state_value")
    assert value.out_keys == ["state_value"]
    out = TD0Estimator(gamma=GAMMA, value_network=value)(td.copy())
    assert "state_value_members" not in out.keys()
    torch.testing.assert_close(out["advantage"], full["advantage"])


def actor() -> ProbabilisticActor:
    """A categorical policy over the K candidates from CandidateScoreNet's scores (the real per-candidate network)."""
    scores = candidate_score_module("logits")
    return ProbabilisticActor(scores, in_keys=["logits"], distribution_class=Categorical, return_log_prob=True)


@pytest.mark.parametrize("loss_class", [ClipPPOLoss, KLPENPPOLoss, A2CLoss])
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_policy_gradient_losses(loss_class, mode):
    torch.manual_seed(5)
    policy, value = actor(), default_value()
    getattr(policy, mode)(), getattr(value, mode)()
    loss = loss_class(policy, value)
    loss.make_value_estimator(gamma=GAMMA, lmbda=LMBDA)
    loss.set_keys(sample_log_prob="action_log_prob")
    td = batch()
    with torch.no_grad():
        loss.value_estimator(td)  # as a training loop does before its PPO epochs
    # the critic's target: GAE computed from the same module called directly, by hand
    v, v_next = direct_values(value, td)
    nxt = td["next"]
    target = gae_by_hand(nxt["reward"], v, v_next, nxt["terminated"], nxt["done"], GAMMA, LMBDA) + v
    torch.testing.assert_close(td["value_target"], target, rtol=1e-4, atol=1e-5)
    out = loss(td)
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    assert torch.isfinite(total)
    total.backward()
    for net in (policy, value):  # gradients reach both networks (the critic's through the minimum's members)
        assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in net.parameters() if p.requires_grad)
        assert sum(p.grad.abs().sum() for p in net.parameters()) > 0


@pytest.mark.parametrize("mode", ["train", "eval"])
def test_discrete_iql_value_network(mode):
    """IQL's V network is the min-ensemble, its Q networks CandidateScoreNet (Q of each candidate)."""
    torch.manual_seed(6)
    policy, value = actor(), default_value()
    qvalue = candidate_score_module("action_value")
    for net in (policy, value, qvalue):
        getattr(net, mode)()
    loss = DiscreteIQLLoss(policy, qvalue, value, action_space="categorical", num_qvalue_nets=2)
    loss.set_keys(state_action_value="action_value")
    loss.make_value_estimator(gamma=GAMMA)
    td = batch()
    out = loss(td)
    assert {"loss_actor", "loss_qvalue", "loss_value"} <= set(out.keys())
    out["loss_value"].backward()
    assert all(torch.isfinite(out[k]) for k in ("loss_actor", "loss_qvalue", "loss_value"))
    grads = [p.grad for m in value.members for p in m.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert sum(p.grad.abs().sum() for p in value.parameters()) > 0


def test_candidate_score_net_under_vmap():
    """CandidateScoreNet as a value-like network: vmapped over a leading dim gives the per-slice outputs."""
    torch.manual_seed(7)
    scores = candidate_score_module("action_value").eval()
    td = batch()
    stacked = torch.stack([td.select("pixels", "map_image", "candidates"), td["next"].select("pixels", "map_image", "candidates")])
    out = torch.vmap(scores, (0,))(stacked)["action_value"]
    with torch.no_grad():
        torch.testing.assert_close(out.detach(), torch.stack([scores(stacked[0].copy())["action_value"], scores(stacked[1].copy())["action_value"]]), rtol=1e-4, atol=1e-5)
