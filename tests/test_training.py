"""train_offline: the shared offline loop reaches the least-squares solution, is a function of its seed,
drops one-step batches; train_choosing_epoch keeps the best-scored epoch's weights and stops on patience;
OutputScale and the per-candidate networks."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from opere_rl.modules import CandidateScoreNet, DualEncoderValueNet, MinEnsembleValue, OutputScale, set_output_scale, squash_features
from opere_rl.objectives import MCValueLoss
from opere_rl.training import OfflineTraining, adam, batches_per_epoch, recalibrate_batchnorm, train_choosing_epoch, train_offline


def regression_data(n: int = 256) -> tuple[TensorDict, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, 3, generator=g)
    y = x @ torch.tensor([1.5, -2.0, 0.5]) + 3.0 + 0.1 * torch.randn(n, generator=g)
    return TensorDict(observation=x, mc_return=y[:, None], batch_size=[n]), y


def test_adam_is_fused_on_the_cpu_and_steps_as_torchs_own_adam() -> None:
    """The fused Adam the loop uses against torch's default (for-loop) Adam: the same weights after 20
    steps with weight decay, up to float rounding."""
    torch.manual_seed(0)
    nets = [nn.Sequential(nn.Linear(5, 16), nn.ReLU(), nn.Linear(16, 1)) for _ in range(2)]
    nets[1].load_state_dict(nets[0].state_dict())
    start = copy.deepcopy(nets[0].state_dict())
    optimisers = [adam(list(nets[0].parameters()), lr=1e-2, weight_decay=0.01),
                  torch.optim.Adam(nets[1].parameters(), lr=1e-2, weight_decay=0.01)]
    assert optimisers[0].defaults["fused"] and not optimisers[1].defaults["fused"]
    x, y = torch.randn(64, 5), torch.randn(64, 1)
    for _ in range(20):
        for net, optimiser in zip(nets, optimisers):
            optimiser.zero_grad()
            (net(x) - y).square().mean().backward()
            optimiser.step()
    for p, q in zip(nets[0].parameters(), nets[1].parameters()):
        torch.testing.assert_close(p, q, rtol=1e-5, atol=1e-6)
    assert all((p - start[name]).abs().max() > 1e-2 for name, p in nets[0].state_dict().items())  # 20 steps moved every tensor


def test_mc_training_reaches_least_squares() -> None:
    data, y = regression_data()
    value = MinEnsembleValue(nn.Linear(3, 1), num_members=2, in_keys=("observation",), seed=0)
    history = train_offline(MCValueLoss(value), data, OfflineTraining(epochs=60, batch_size=32, lr=3e-2), seed=0, progress=False)
    design = torch.cat([data["observation"], torch.ones(len(y), 1)], dim=1)
    solution = torch.linalg.lstsq(design, y[:, None]).solution[:, 0]  # independent: the normal equations
    for member in value.members:
        torch.testing.assert_close(torch.cat([member.weight[0], member.bias]).detach(), solution, atol=5e-2, rtol=0)
    assert len(history) == 60 and history[-1]["loss_value"] < 0.05 < history[0]["loss_value"]
    assert not value.training  # left in eval mode


def test_same_seed_same_weights_other_seed_other_order() -> None:
    data, _ = regression_data(64)

    def weights(seed: int) -> torch.Tensor:
        torch.manual_seed(0)
        net = nn.Linear(3, 1)
        value = MinEnsembleValue(net, num_members=1, in_keys=("observation",), seed=0)
        train_offline(MCValueLoss(value), data, OfflineTraining(epochs=2, batch_size=16, lr=1e-2), seed=seed, progress=False)
        return value.members[0].weight.detach().clone()

    assert torch.equal(weights(1), weights(1))
    assert not torch.equal(weights(1), weights(2))


def scripted_choice(scores: list[float], epochs: int, patience: int | None):
    """train_choosing_epoch on the regression with ``score()`` returning ``scores`` in turn; with the
    weights ``on_epoch`` saw after each epoch (before it is scored) and the final ones."""
    data, _ = regression_data(64)
    value = MinEnsembleValue(nn.Linear(3, 1), num_members=1, in_keys=("observation",), seed=0)
    turn = iter(scores)
    seen = [copy.deepcopy(value.state_dict())]  # epoch 0: before training
    history, got = train_choosing_epoch(
        MCValueLoss(value), data, OfflineTraining(epochs=epochs, batch_size=16, lr=1e-2), module=value, score=lambda: next(turn),
        seed=0, patience=patience, on_epoch=lambda epoch, metrics: seen.append(copy.deepcopy(value.state_dict())), progress=False)
    return history, got, seen, value.state_dict()


def test_train_choosing_epoch_keeps_the_first_best_epoch() -> None:
    scores = [5.0, 3.0, 4.0, 2.0, 6.0, 2.0]  # epoch 3 is best; epoch 5 only ties it
    history, got, seen, final = scripted_choice(scores, epochs=5, patience=None)
    assert got == scores and len(history) == 5 and len(seen) == 6
    assert all(torch.equal(final[k], seen[3][k]) for k in final)
    assert not torch.equal(final["members.0.weight"], seen[5]["members.0.weight"])  # the weights did move on


def test_train_choosing_epoch_stops_after_patience_epochs_without_a_new_best() -> None:
    history, got, seen, final = scripted_choice([5.0, 3.0, 4.0, 2.0, 6.0, 7.0, 1.0], epochs=6, patience=2)
    assert got == [5.0, 3.0, 4.0, 2.0, 6.0, 7.0] and len(history) == 5  # epochs 4 and 5 did not beat epoch 3
    assert all(torch.equal(final[k], seen[3][k]) for k in final)
    history, got, seen, final = scripted_choice([1.0, 2.0, 3.0], epochs=2, patience=None)
    assert all(torch.equal(final[k], seen[0][k]) for k in final)  # no epoch beats the untrained weights: they stay
    with pytest.raises(ValueError, match="patience must be at least 1"):
        scripted_choice([1.0], epochs=1, patience=0)


def test_train_choosing_epoch_on_a_real_validation_score() -> None:
    """Scored by the mean squared error on held-out steps of another regression (a shifted target), the
    kept weights are those of the lowest-error epoch, recomputed here from the weights ``on_epoch`` saw."""
    data, _ = regression_data(64)
    held_out, y = regression_data(32)
    target = 0.5 * y  # half the training target: the weights pass its optimum on their way to the training fit
    value = MinEnsembleValue(nn.Linear(3, 1), num_members=1, in_keys=("observation",), seed=0)

    def error(state: dict) -> float:
        weight, bias = state["members.0.weight"], state["members.0.bias"]
        return float(((held_out["observation"] @ weight[0] + bias - target) ** 2).mean())

    seen = [copy.deepcopy(value.state_dict())]
    _, got = train_choosing_epoch(
        MCValueLoss(value), data, OfflineTraining(epochs=8, batch_size=16, lr=2e-1), module=value,
        score=lambda: error(value.state_dict()), seed=0, on_epoch=lambda e, m: seen.append(copy.deepcopy(value.state_dict())),
        progress=False)
    expected = [error(state) for state in seen]
    assert got == pytest.approx(expected, rel=1e-6)
    best = min(range(len(expected)), key=expected.__getitem__)
    assert 0 < best < 8  # an interior epoch: it is neither untrained nor the last
    assert all(torch.equal(value.state_dict()[k], seen[best][k]) for k in seen[best])


def test_batches_per_epoch_drops_a_single_trailing_step() -> None:
    assert [batches_per_epoch(n, 32) for n in (64, 65, 66, 10)] == [2, 2, 3, 1]
    with pytest.raises(ValueError):
        OfflineTraining(batch_size=1)


def test_output_scale_is_affine_and_saved() -> None:
    torch.manual_seed(0)
    net = DualEncoderValueNet(hidden=8, inputs=("map_image",))
    images = torch.randint(0, 255, (4, 3, 32, 32), dtype=torch.uint8)
    net.eval()
    raw = net(images)
    set_output_scale(net, 10.0, 4.0)
    torch.testing.assert_close(net(images), 10.0 + 4.0 * raw)
    state = net.state_dict()
    assert float(state["output.shift"]) == 10.0 and float(state["output.scale"]) == 4.0
    with pytest.raises(ValueError):
        OutputScale().set(0.0, 0.0)


def test_candidate_scores_are_the_head_on_state_and_candidate_features() -> None:
    torch.manual_seed(0)
    net = CandidateScoreNet(hidden=8, inputs=("map_image",)).eval()
    images = torch.randint(0, 255, (2, 3, 32, 32), dtype=torch.uint8)
    candidates = torch.randn(2, 5, 7) * torch.tensor([5.0, 5.0, 7.0, 3.0, 100.0, 1000.0, 1.0])  # keys.CANDIDATE_FEATURES
    scores = net(images, candidates)
    assert scores.shape == (2, 5)
    state = net.encoders[0](images)  # a second path: the head on [state features, squashed candidate k]
    for k in range(5):
        expected = net.head(torch.cat([state, squash_features(candidates[:, k])], dim=-1))[:, 0]
        torch.testing.assert_close(scores[:, k], expected)
    torch.testing.assert_close(squash_features(torch.tensor([-(torch.e - 1), 0.0, torch.e**2 - 1])), torch.tensor([-1.0, 0.0, 2.0]))
    only_candidates = CandidateScoreNet(hidden=8, inputs=())
    assert only_candidates(candidates).shape == (2, 5)


def image_regression_data(n: int = 64) -> TensorDict:
    """uint8 camera and map images [n, 3, 32, 32]; the return is the camera image's mean brightness."""
    g = torch.Generator().manual_seed(0)
    pixels = torch.randint(0, 256, (n, 3, 32, 32), generator=g, dtype=torch.uint8)
    map_image = torch.randint(0, 256, (n, 3, 32, 32), generator=g, dtype=torch.uint8)
    mc_return = pixels.float().mean(dim=(1, 2, 3))[:, None] / 10
    return TensorDict(pixels=pixels, map_image=map_image, mc_return=mc_return, batch_size=[n])


def batchnorm_stats(module: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().clone() for k, v in module.state_dict().items() if "running_" in k}


@pytest.mark.parametrize("calibrate", [True, False])
def test_on_epoch_sees_the_batchnorm_statistics_eval_mode_will_use(one_torch_thread, calibrate: bool) -> None:
    """With ``calibrate_each_epoch``, every epoch ends with the precise-BN pass, so the network that
    ``on_epoch`` evaluates (early stopping) is the one eval mode uses: its statistics are a fresh
    re-estimation's (recalibrate_batchnorm run again on a copy changes nothing) and the last epoch's are
    the final ones. Without it, ``on_epoch`` sees MobileNetV3's momentum-0.01 running statistics, far from
    the ones the final pass computes."""
    data = image_regression_data()
    value = MinEnsembleValue(DualEncoderValueNet(hidden=8), num_members=2, seed=0)
    seen: list[dict[str, torch.Tensor]] = []
    budget = OfflineTraining(epochs=2, batch_size=16, lr=1e-3, precise_bn_batch_size=32)
    train_offline(MCValueLoss(value), data, budget, seed=0, progress=False, calibrate_each_epoch=calibrate,
                  on_epoch=lambda epoch, metrics: seen.append(batchnorm_stats(value)))
    final = batchnorm_stats(value)
    assert len(seen) == 2 and final
    again = copy.deepcopy(value)
    recalibrate_batchnorm(again, data, list(value.in_keys), batch_size=32, seed=0)
    recomputed = batchnorm_stats(again)
    gaps = [float((seen[-1][k] - recomputed[k]).abs().max()) for k in final]
    if calibrate:
        assert all(torch.equal(seen[-1][k], final[k]) for k in final)
        assert max(gaps) < 1e-5
    else:
        assert max(gaps) > 0.1  # the running statistics the final pass replaced
