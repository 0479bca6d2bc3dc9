"""OnlineTDAdapter: convergence on a 2-state MDP, skipping, reset, offline module untouched; the divergence
guard (huge rewards, self-loops, NaN/inf pixels) and its own thread count on the default module at 32 px."""

from __future__ import annotations

import copy

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue, set_output_scale
from opere_rl.online import OnlineTDAdapter
from opere_rl.online.guard import ValueBand

GAMMA = 0.9
A, B = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
#: A -> B with reward 1, then B -> end (terminated) with reward 2: V(B) = 2, V(A) = 1 + 0.9 * 2.
EXACT = {"A": 1 + GAMMA * 2, "B": 2.0}


def transition(obs: torch.Tensor, next_obs: torch.Tensor, reward: float, terminated: bool) -> TensorDict:
    flag = torch.tensor([terminated])
    return TensorDict(
        observation=obs,
        next=TensorDict(observation=next_obs, reward=torch.tensor([reward]), done=flag, terminated=flag),
    )


def episode() -> TensorDict:
    """The two transitions of one episode, stacked: a TensorDict [2]."""
    return torch.stack([transition(A, B, 1.0, False), transition(B, A, 2.0, True)])


def ensemble() -> MinEnsembleValue:
    torch.manual_seed(0)
    return MinEnsembleValue(nn.Linear(2, 1, bias=False), num_members=2, in_keys=("observation",), seed=0)


def snapshot(module: nn.Module) -> list[torch.Tensor]:
    return [t.detach().clone() for t in module.state_dict().values()]


def assert_same(module: nn.Module, weights: list[torch.Tensor]) -> None:
    assert all(torch.equal(a, b) for a, b in zip(module.state_dict().values(), weights))


def test_td0_converges_to_exact_values_and_offline_module_untouched() -> None:
    offline = ensemble()
    before = snapshot(offline)
    adapter = OnlineTDAdapter(offline, lr=0.05, gamma=GAMMA, updates_per_step=2)
    for _ in range(300):
        adapter.run(episode(), progress=False)
    data = TensorDict(observation=torch.stack([A, B]), batch_size=[2])
    members = adapter.module.member_values(data).squeeze(-1)  # [2 states, E]
    exact = torch.tensor([EXACT["A"], EXACT["B"]]).unsqueeze(-1).expand_as(members)
    torch.testing.assert_close(members, exact, atol=2e-2, rtol=0)
    torch.testing.assert_close(adapter.predict(data).squeeze(-1), exact[:, 0], atol=2e-2, rtol=0)
    assert adapter.skipped == 0
    assert_same(offline, before)


def test_step_returns_the_prediction_before_the_update() -> None:
    offline = ensemble()
    adapter = OnlineTDAdapter(offline, lr=0.1, gamma=GAMMA)
    first = transition(A, B, 1.0, False)
    expected = offline(first.reshape(1).copy())["state_value"].reshape(())
    got = adapter.step(first)
    assert got.shape == () and torch.equal(got, expected.detach())
    assert not torch.equal(adapter.step(first), got)  # the update moved θ'
    predictions = adapter.run(iter([first, transition(B, A, 2.0, True)]), progress=False)  # any iterator
    assert predictions.shape == (2,)


def test_non_finite_update_is_skipped_and_reset_restores() -> None:
    offline = ensemble()
    adapter = OnlineTDAdapter(offline, lr=0.1, gamma=GAMMA, max_grad_norm=1.0)
    weights = snapshot(adapter.module)
    prediction = adapter.step(transition(A, B, float("nan"), False))
    assert torch.isfinite(prediction) and adapter.skipped == 1
    assert_same(adapter.module, weights)
    adapter.run(episode(), progress=False)
    assert adapter.skipped == 1
    assert not torch.equal(adapter.module.members[0].weight, offline.members[0].weight)
    adapter.reset()
    assert_same(adapter.module, snapshot(offline))
    assert adapter.skipped == 0 and not adapter.optimizer.state


def test_adapts_a_mobilenet_ensemble_on_single_transitions() -> None:
    """BatchNorm members update in eval mode on a batch of one (32 px map only)."""
    torch.manual_seed(0)
    net = DualEncoderValueNet(hidden=8, inputs=("map_image",))
    offline = MinEnsembleValue(net, in_keys=("map_image",), seed=0)
    image = torch.randint(0, 256, (3, 32, 32), dtype=torch.uint8)
    end = torch.ones(1, dtype=torch.bool)
    step = TensorDict(map_image=image, next=TensorDict(map_image=image, reward=torch.ones(1), done=end, terminated=end))
    adapter = OnlineTDAdapter(offline, lr=1e-3)
    before = adapter.step(step)
    after = adapter.predict(step.reshape(1)).reshape(())
    assert abs(after - 1) < abs(before - 1)  # moved towards the terminal target r = 1
    assert all(torch.equal(a, b) for a, b in zip(adapter.module.buffers(), offline.buffers()))  # stats untouched


def mobilenet_transition(px: int, terminated: bool, seed: int) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    image = lambda: torch.randint(0, 256, (3, px, px), dtype=torch.uint8, generator=g)  # noqa: E731
    flag = torch.tensor([terminated])
    reward = torch.rand(1, generator=g)
    return TensorDict(map_image=image(), next=TensorDict(map_image=image(), reward=reward, done=flag, terminated=flag))


@pytest.mark.parametrize("updates_per_step", [1, 2])
def test_fused_step_matches_unfused(updates_per_step: int) -> None:
    """One (s, s') forward in eval mode == prediction + no-grad target + V(s) passes: same predictions and weights."""
    torch.manual_seed(0)
    net = DualEncoderValueNet(hidden=8, inputs=("map_image",))
    offline = MinEnsembleValue(net, in_keys=("map_image",), seed=0)
    kwargs = dict(lr=1e-3, gamma=GAMMA, updates_per_step=updates_per_step, optimizer_kwargs={"foreach": False})
    fused = OnlineTDAdapter(offline, fused=True, **kwargs)
    unfused = OnlineTDAdapter(offline, fused=False, **kwargs)
    assert OnlineTDAdapter(offline).fused and not OnlineTDAdapter(offline, train_mode=True).fused  # the defaults
    for i in range(4):
        step = mobilenet_transition(32, terminated=i == 3, seed=i)
        before = fused.module.member_values(step.reshape(1).copy()).detach().reshape(-1) if i == 0 else None
        torch.testing.assert_close(fused.step(step), unfused.step(step), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(fused.last_members, unfused.last_members, rtol=1e-4, atol=1e-5)
        if before is not None:  # the members' predictions before the update, whose minimum step returned
            torch.testing.assert_close(fused.last_members, before, rtol=1e-4, atol=1e-5)
    for a, b in zip(fused.module.state_dict().values(), unfused.module.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    assert all(torch.equal(a, b) for a, b in zip(fused.module.buffers(), offline.buffers()))  # eval mode: stats untouched
    assert fused.skipped == unfused.skipped == 0


def test_fused_linear_ensemble_converges_and_skips() -> None:
    adapter = OnlineTDAdapter(ensemble(), lr=0.05, gamma=GAMMA, fused=True, optimizer_kwargs={"fused": True})
    for _ in range(300):
        adapter.run(episode(), progress=False)
    data = TensorDict(observation=torch.stack([A, B]), batch_size=[2])
    torch.testing.assert_close(adapter.predict(data).squeeze(-1), torch.tensor([EXACT["A"], EXACT["B"]]), atol=2e-2, rtol=0)
    weights = snapshot(adapter.module)
    prediction = adapter.step(transition(A, B, float("nan"), False))
    assert torch.isfinite(prediction) and adapter.skipped == 1
    assert_same(adapter.module, weights)


def test_fused_needs_eval_mode() -> None:
    with pytest.raises(ValueError, match="train_mode"):
        OnlineTDAdapter(ensemble(), fused=True, train_mode=True)


@pytest.mark.parametrize("max_grad_norm", [None, 0.1])
def test_flat_parameters_give_the_per_tensor_update(max_grad_norm: float | None) -> None:
    """Adam over one flat view of θ' == Adam over each parameter: same predictions and weights, and
    gradients still land in the views after a user's ``zero_grad()`` replaced them."""
    torch.manual_seed(0)
    offline = MinEnsembleValue(DualEncoderValueNet(hidden=8, inputs=("map_image",)), in_keys=("map_image",), seed=0)
    kwargs = dict(lr=1e-3, gamma=GAMMA, max_grad_norm=max_grad_norm)
    flat, per_tensor = OnlineTDAdapter(offline, **kwargs), OnlineTDAdapter(offline, flat_parameters=False, **kwargs)
    storage = flat._flat.data_ptr()
    assert all(p.untyped_storage().data_ptr() == storage for p in flat.module.parameters())  # views of one tensor
    for i in range(5):
        if i == 2:
            flat.module.zero_grad(set_to_none=True)
        step = mobilenet_transition(32, terminated=i == 4, seed=10 + i)
        torch.testing.assert_close(flat.step(step), per_tensor.step(step), rtol=1e-5, atol=1e-6)
    for a, b in zip(flat.module.state_dict().values(), per_tensor.module.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)
    assert not torch.equal(flat._flat.detach(), torch.cat([p.detach().reshape(-1) for p in offline.parameters()]))  # it moved
    flat.reset()
    assert all(torch.equal(a, b) for a, b in zip(flat.module.parameters(), offline.parameters()))
    assert all(p.untyped_storage().data_ptr() == storage for p in flat.module.parameters())


# ---- divergence guard and threads: the real default module (DualEncoderValueNet, both images) at 32 px ----
SHIFT, STD = 5.0, 2.0  # the training returns' mean and std the offline module's output scale holds
BAND = (SHIFT - 10 * STD, SHIFT + 10 * STD)  # the default band: mean ± 10 std


@pytest.fixture(scope="module")
def default_offline() -> MinEnsembleValue:
    torch.manual_seed(0)
    value = MinEnsembleValue(lambda: DualEncoderValueNet(), num_members=2, seed=0).eval()
    set_output_scale(value, SHIFT, STD)
    return value


def camera_transition(seed: int, reward: float = 0.5, *, same_state: bool = False, nan_in: str | None = None,
                      bad: float = float("nan")) -> TensorDict:
    """A 32 px transition with float pixels in [0, 1] (so they can be NaN/inf: ``bad`` in s or s' per ``nan_in``)."""
    g = torch.Generator().manual_seed(seed)
    image = lambda: torch.rand(3, 32, 32, generator=g)  # noqa: E731
    s = {"pixels": image(), "map_image": image()}
    s_next = dict(s) if same_state else {"pixels": image(), "map_image": image()}
    if nan_in is not None:
        target = s if nan_in == "s" else s_next
        target["pixels"] = target["pixels"].clone()
        target["pixels"][0, 3, 4] = bad
    flag = torch.tensor([False])
    return TensorDict(**s, next=TensorDict(**s_next, reward=torch.tensor([reward]), done=flag, terminated=flag))


def huge_rewards(n: int) -> list[TensorDict]:
    return [camera_transition(i, 0.5 if i < 3 else 1e6) for i in range(n)]


def self_loops(n: int) -> list[TensorDict]:
    """Adversarial: s' = s with a modest reward, γ = 1, never terminal: TD(0) pushes V(s) up without end."""
    return [camera_transition(100 + i, 2.0, same_state=True) for i in range(n)]


def test_value_band_from_returns_and_output_scale(default_offline: MinEnsembleValue) -> None:
    assert ValueBand.from_returns(torch.tensor([0.0, 4.0, 10.0]), k=1.0) == ValueBand(-10.0, 20.0)
    assert ValueBand.from_output_scale(default_offline) == ValueBand(*BAND)
    assert ValueBand.from_output_scale(MinEnsembleValue(lambda: DualEncoderValueNet(hidden=8), num_members=1)) is None  # never set
    assert OnlineTDAdapter(ensemble()).band is None  # no OutputScale: only finiteness is guarded
    assert OnlineTDAdapter(default_offline, band=(0.0, 1.0)).band == ValueBand(0.0, 1.0)
    band = ValueBand(-1.0, 3.0)
    assert band.contains(torch.tensor([-1.0, 3.0])) and not band.contains(torch.tensor([3.5]))
    assert not band.contains(torch.tensor([float("nan")]))
    torch.testing.assert_close(band.clamp(torch.tensor([-5.0, 2.0, float("inf"), float("nan")])), torch.tensor([-1.0, 2.0, 3.0, 1.0]))


@pytest.mark.parametrize("stream", [huge_rewards, self_loops], ids=["huge rewards", "self-loops"])
def test_guard_keeps_adapted_values_in_the_band(default_offline: MinEnsembleValue, stream) -> None:
    transitions = stream(14)
    unguarded = OnlineTDAdapter(default_offline, lr=3e-3, band=(-float("inf"), float("inf")))
    free = torch.stack([unguarded.step(t) for t in transitions])
    assert free.max() > BAND[1]  # the control: this stream drives θ' out of the band
    adapter = OnlineTDAdapter(default_offline, lr=3e-3)
    assert adapter.band == ValueBand(*BAND)
    served, first_rollback, weights = [], None, []  # weights: θ' before each of the last two steps
    for i, t in enumerate(transitions):
        weights = [*weights[-1:], {k: v.clone() for k, v in adapter.module.state_dict().items()}]
        served.append(adapter.step(t))
        if adapter.rollbacks and first_rollback is None:
            first_rollback, good_weights = i, weights[0]
        assert adapter.last_members.shape == (2,) and torch.isfinite(adapter.last_members).all()
    served = torch.stack(served)
    assert adapter.rollbacks >= 1 and adapter.skipped == 0
    assert torch.isfinite(served).all() and served.min() >= BAND[0] and served.max() <= BAND[1]
    torch.testing.assert_close(served[:first_rollback], free[:first_rollback])  # the same until the first rollback
    # Rolled back to the weights that served the step before: a second module holding them predicts what was served.
    replay = copy.deepcopy(default_offline)
    replay.load_state_dict(good_weights)
    with torch.no_grad():
        expected = replay(transitions[first_rollback].reshape(1).copy())["state_value"].reshape(())
    torch.testing.assert_close(served[first_rollback], expected, rtol=1e-5, atol=1e-5)
    for t in transitions:  # θ' (guarded predict) in the band on every state of the stream
        value = adapter.predict(t.reshape(1))
        assert torch.isfinite(value).all() and BAND[0] <= float(value) <= BAND[1]
    assert all(torch.isfinite(p).all() for p in adapter.module.parameters())


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_non_finite_pixels_are_not_learnt_from_and_predictions_go_on(default_offline: MinEnsembleValue, bad: float) -> None:
    """A stream with NaN/inf pixels in s' and in s: θ' ends exactly where the stream without them leaves it."""
    good = [camera_transition(200 + i) for i in range(4)]
    stream = [good[0], camera_transition(300, nan_in="next", bad=bad), good[1], camera_transition(301, nan_in="s", bad=bad),
              good[2], good[3]]
    adapter = OnlineTDAdapter(default_offline, lr=1e-3)
    clean = OnlineTDAdapter(default_offline, lr=1e-3)
    served = [adapter.step(t) for t in stream]
    expected = [clean.step(t) for t in good]
    assert all(torch.isfinite(v) and BAND[0] <= float(v) <= BAND[1] for v in served)
    assert adapter.skipped == 2 and adapter.rollbacks == 0
    assert torch.equal(served[3], served[2])  # a non-finite s: the last good prediction again
    torch.testing.assert_close(torch.stack([served[i] for i in (0, 2, 4, 5)]), torch.stack(expected), rtol=0, atol=0)
    for a, b in zip(adapter.module.state_dict().values(), clean.module.state_dict().values()):
        assert torch.equal(a, b)
    assert not torch.equal(adapter._flat, OnlineTDAdapter(default_offline)._flat)  # it did adapt on the good ones


def test_step_runs_on_its_own_threads_and_restores_the_callers(default_offline: MinEnsembleValue) -> None:
    seen = []
    adapter = OnlineTDAdapter(default_offline, lr=1e-3)
    adapter.module.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
    before = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        adapter.step(camera_transition(0))
        adapter.predict(camera_transition(1).reshape(1))
        assert seen == [1, 1] and torch.get_num_threads() == 2
        OnlineTDAdapter(default_offline, threads=None).step(camera_transition(0))  # None: the caller's setting
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_head_only_adaptation_leaves_the_encoders_at_their_offline_weights() -> None:
    offline = MinEnsembleValue(DualEncoderValueNet(hidden=8, inputs=("map_image",)), in_keys=("map_image",), seed=0)
    adapter = OnlineTDAdapter(offline, lr=1e-2, trainable="head")
    for i in range(3):
        adapter.step(mobilenet_transition(32, terminated=True, seed=i))
    named = dict(offline.named_parameters())
    changed = {name for name, p in adapter.module.named_parameters() if not torch.equal(p, named[name])}
    assert changed and all(".head." in name for name in changed)
    assert not any(p.requires_grad for name, p in adapter.module.named_parameters() if ".encoders." in name)
    with pytest.raises(ValueError, match="trainable"):
        OnlineTDAdapter(offline, trainable="encoders")


def test_anchor_pulls_the_adapted_weights_back_to_the_offline_ones() -> None:
    """The same stream with and without an anchor (per-tensor and flat parameters): the anchored weights
    end far nearer the offline ones."""
    distances = {}
    for anchor in (0.0, 100.0):
        adapter = OnlineTDAdapter(ensemble(), lr=0.05, gamma=GAMMA, anchor=anchor, flat_parameters=anchor > 0)
        for _ in range(20):
            adapter.run(episode(), progress=False)
        offline = ensemble()
        distances[anchor] = sum(float((p - q).pow(2).sum()) for p, q in zip(adapter.module.parameters(), offline.parameters()))
    assert distances[100.0] < 0.1 * distances[0.0]


def chain(length: int) -> list[TensorDict]:
    """One episode along a chain of one-hot states 0 → 1 → … → ``length``-1 → end (terminated), reward 1 only at the end."""
    eye = torch.eye(length)
    return [transition(eye[i], eye[min(i + 1, length - 1)], 1.0 if i == length - 1 else 0.0, i == length - 1) for i in range(length)]


def tabular(length: int) -> MinEnsembleValue:
    """V ≡ 0 to start: a zero linear map of the one-hot state."""
    value = MinEnsembleValue(nn.Linear(length, 1, bias=False), num_members=2, in_keys=("observation",), seed=0)
    with torch.no_grad():
        for member in value.members:
            member.weight.zero_()
    return value


def test_windowed_td_lambda_carries_the_final_reward_back_in_one_pass_where_td0_does_not() -> None:
    """From V ≡ 0, one pass of a 6-step chain with the reward at its end: TD(0) moves only the last state's value
    (every earlier target is 0 + V(next) = 0, so their gradients are 0); TD(λ = 1) over a window of 6 regresses
    every state of the window on the return 1 at the last step."""
    first = torch.eye(6)[:1]
    values = {}
    for name, kwargs in {"td0": {}, "lambda": {"window": 6, "lmbda": 1.0}}.items():
        adapter = OnlineTDAdapter(tabular(6), lr=0.1, gamma=1.0, **kwargs)
        adapter.run(chain(6), progress=False)
        values[name] = float(adapter.predict(TensorDict(observation=first, batch_size=[1])))
    assert values["td0"] == 0.0
    assert values["lambda"] > 0.05


def test_windowed_adapter_runs_the_default_ensemble_and_checks_its_arguments(default_offline: MinEnsembleValue) -> None:
    adapter = OnlineTDAdapter(default_offline, lr=1e-3, window=4, lmbda=0.9)
    assert adapter.fused and adapter.window_loss is not None
    before = snapshot(adapter.module)
    predictions = adapter.run([camera_transition(i) for i in range(6)], progress=False)
    assert predictions.shape == (6,) and torch.isfinite(predictions).all() and adapter.skipped == 0
    assert not all(torch.equal(a, b) for a, b in zip(adapter.module.state_dict().values(), before))
    adapter.reset()
    assert_same(adapter.module, before)
    with pytest.raises(ValueError, match="window"):
        OnlineTDAdapter(default_offline, window=0)
    with pytest.raises(ValueError, match="lmbda needs window"):
        OnlineTDAdapter(default_offline, lmbda=0.5)
    with pytest.raises(ValueError, match="fused=True needs train_mode=False"):
        OnlineTDAdapter(default_offline, window=2, fused=True, train_mode=True)


def chained_camera_stream(length: int, break_at: int) -> list[TensorDict]:
    """``length`` transitions of the default inputs whose s' is the next step's s, except into step ``break_at``
    (a jump: its s is a fresh image pair, as where a stream crosses from one episode into the next)."""
    steps = [camera_transition(i) for i in range(length)]
    for i in range(1, length):
        if i != break_at:
            for key in ("pixels", "map_image"):
                steps[i][key] = steps[i - 1]["next", key].clone()
    return steps


@pytest.mark.parametrize("updates_per_step", [1, 2])
def test_fused_window_matches_unfused_on_the_default_ensemble(default_offline: MinEnsembleValue, updates_per_step: int) -> None:
    """TD(λ) over a window of 4 on the real default MobileNetV3 ensemble: one pass over the window's states and its
    last s' (next values read from the rows after) serves the same predictions and member values and ends at the
    same weights as the unfused prediction + V(s) + no-grad V(s') passes; windows holding the jump take the
    unfused path, all others the fused one."""
    kwargs = dict(lr=1e-3, window=4, lmbda=0.9, updates_per_step=updates_per_step, optimizer_kwargs={"foreach": False})
    fused = OnlineTDAdapter(default_offline, fused=True, **kwargs)
    unfused = OnlineTDAdapter(default_offline, fused=False, **kwargs)
    passes = []
    chain_values = fused._chain_values
    fused._chain_values = lambda steps: passes.append(steps.shape[0]) or chain_values(steps)
    for step in chained_camera_stream(7, break_at=4):
        torch.testing.assert_close(fused.step(step), unfused.step(step), rtol=1e-4, atol=1e-5)
        torch.testing.assert_close(fused.last_members, unfused.last_members, rtol=1e-4, atol=1e-5)
    for a, b in zip(fused.module.state_dict().values(), unfused.module.state_dict().values()):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)
    assert not all(torch.equal(a, b) for a, b in zip(fused.module.state_dict().values(), default_offline.state_dict().values()))
    # steps 0-3 learn from the windows [0], [0 1], [0 1 2], [0 1 2 3]: fused; steps 4-6 from [1 2 3 4], [2 3 4 5],
    # [3 4 5 6], each holding the jump into 4: unfused
    assert passes == [n for n in (1, 2, 3, 4) for _ in range(updates_per_step)]
    assert fused.skipped == unfused.skipped == 0 and fused.rollbacks == unfused.rollbacks == 0


def test_predict_episode_is_reset_then_step_by_step_and_calls_back_before_each_step() -> None:
    """predict_episode equals a hand-run reset + step loop on the same adapter, even after an earlier
    episode moved θ' (each episode starts from the offline weights), and calls ``before_step(t)`` for each t
    before step t's prediction."""
    steps = torch.stack(chain(5))
    adapter = OnlineTDAdapter(tabular(5), lr=0.1, gamma=1.0)
    adapter.run(chain(5), progress=False)  # θ' has moved away from the offline weights
    seen: list[tuple[int, torch.Tensor]] = []
    values, members = adapter.predict_episode(steps, lambda t: seen.append((t, adapter.predict(steps[t : t + 1]).reshape(()))))
    by_hand = OnlineTDAdapter(tabular(5), lr=0.1, gamma=1.0)
    expected, expected_members = [], []
    for t in range(5):
        expected.append(by_hand.step(steps[t : t + 1]))
        expected_members.append(by_hand.last_members)
    assert torch.equal(values, torch.stack(expected)) and torch.equal(members, torch.stack(expected_members))
    assert values.shape == (5,) and members.shape == (5, 2)
    assert [t for t, _ in seen] == list(range(5))
    torch.testing.assert_close(torch.stack([v for _, v in seen]), values)  # θ' as step t then predicts with it


class RecordedTargets:
    """Wraps a TD(λ) loss: records the observations [T, S] and per-member λ-returns [T, E, 1] of each window whose
    targets it is asked for (by the loss's forward on the unfused path, directly on the fused one)."""

    def __init__(self, loss):
        self.loss, self.windows = loss, []
        self.loss_function = loss.loss_function

    def targets(self, window: TensorDict, next_values: torch.Tensor | None = None) -> torch.Tensor:
        targets = self.loss.targets(window, next_values)
        self.windows.append((window["observation"].clone(), targets))
        return targets

    def __call__(self, window: TensorDict) -> TensorDict:
        self.targets(window)
        return self.loss(window)


@pytest.mark.parametrize("fused", [True, False])
@pytest.mark.parametrize("glitch", ["nan_next_state", "nan_reward"])
def test_td_lambda_window_restarts_after_a_skipped_step(glitch: str, fused: bool) -> None:
    """A 6-step chain, window 3, λ = 0.5, γ = 0.9; step 2 is skipped (a NaN next state: the guard does not learn from
    it; a NaN reward: its loss is not finite). Steps 3 and 4 then update on windows [3] and [3, 4] only, never on a
    window joining steps 1 and 3; the λ-returns of [3, 4] equal the hand recursion on the member values read from θ'
    just before step 4: G_4 = r_4 + γ V(s'_4), G_3 = r_3 + γ ((1 − λ) V(s'_3) + λ G_4)."""
    gamma, lmbda, length = 0.9, 0.5, 6
    offline = tabular(length)
    with torch.no_grad():
        for e, member in enumerate(offline.members):
            member.weight.copy_(torch.linspace(0.1, 0.6, length) * (e + 1))  # V_e(state i) = (e + 1) · w_i
    adapter = OnlineTDAdapter(offline, lr=0.01, gamma=gamma, window=3, lmbda=lmbda, fused=fused)
    adapter.window_loss = recorder = RecordedTargets(adapter.window_loss)
    steps = chain(length)
    for i, step in enumerate(steps):
        step["next", "reward"] = torch.tensor([0.3 * i])
    if glitch == "nan_next_state":
        steps[2]["next", "observation"] = torch.full((length,), float("nan"))
    else:
        steps[2]["next", "reward"] = torch.tensor([float("nan")])
    for step in steps[:4]:
        adapter.step(step)
    next_states = torch.stack([steps[3]["next", "observation"], steps[4]["next", "observation"]])
    v3, v4 = adapter.module.member_values(TensorDict(observation=next_states, batch_size=[2])).detach()  # [E, 1] each
    adapter.step(steps[4])
    assert adapter.skipped == 1
    observations = [obs.argmax(-1).tolist() for obs, _ in recorder.windows]
    expected = {"nan_next_state": [[0], [0, 1], [3], [3, 4]], "nan_reward": [[0], [0, 1], [0, 1, 2], [3], [3, 4]]}[glitch]
    assert observations == expected
    g4 = 0.3 * 4 + gamma * v4
    g3 = 0.3 * 3 + gamma * ((1 - lmbda) * v3 + lmbda * g4)
    torch.testing.assert_close(recorder.windows[-1][1], torch.stack([g3, g4]), rtol=1e-6, atol=1e-6)


def test_lr_zero_serves_the_offline_ensembles_own_values() -> None:
    """At lr 0 (the recipe's "none" setting) each step serves the offline default ensemble's value of s, and every
    member's, exactly as a batch prediction of the whole stream under the offline weights gives them."""
    from opere_rl.modules import make_value_ensemble

    torch.manual_seed(3)
    offline = make_value_ensemble(2, horizon=10, hidden=32, seed=0).eval()
    set_output_scale(offline, shift=5.0, scale=2.0)
    steps = 6
    states = TensorDict(
        pixels=torch.randint(0, 256, (steps + 1, 3, 32, 32), dtype=torch.uint8),
        map_image=torch.randint(0, 256, (steps + 1, 3, 32, 32), dtype=torch.uint8),
        time_left=torch.arange(steps, -1, -1, dtype=torch.float32).unsqueeze(-1),
        batch_size=[steps + 1],
    )
    flags = torch.zeros(steps, 1, dtype=torch.bool)
    stream = states[:-1].clone()
    stream["next"] = states[1:].clone().update({"reward": torch.ones(steps, 1), "done": flags, "terminated": flags})
    adapter = OnlineTDAdapter(offline, lr=0.0, gamma=1.0)
    served, members = adapter.predict_episode(stream)
    with torch.no_grad():
        expected = offline(states[:-1].clone())
    torch.testing.assert_close(served, expected["state_value"][:, 0], rtol=0, atol=1e-6)
    torch.testing.assert_close(members, expected["state_value_members"][..., 0], rtol=0, atol=1e-6)
    assert adapter.skipped == 0 and adapter.rollbacks == 0
    assert_same(adapter.module, snapshot(offline))


def robot_stream(length: int, jump_at: int, px: int = 32) -> list[TensorDict]:
    """Transitions as a robot's loop builds them, double-buffered: s is the buffer pair that was the previous step's
    s', and s' the other pair, overwritten in place with the new frame (so each step overwrites the s of the step
    before it); into step ``jump_at`` s's buffers are overwritten with fresh images (a jump)."""
    g = torch.Generator().manual_seed(11)
    frame = lambda: torch.randint(0, 256, (3, px, px), dtype=torch.uint8, generator=g)  # noqa: E731
    buffers = [{"pixels": frame(), "map_image": frame()} for _ in range(2)]
    flag = torch.tensor([False])

    def steps():
        for t in range(length):
            s, s_next = buffers[t % 2], buffers[(t + 1) % 2]
            for key in s_next:
                if t == jump_at:
                    s[key].copy_(frame())
                s_next[key].copy_(frame())
            yield TensorDict(**s, time_left=torch.tensor([float(length - t)]), next=TensorDict(
                **s_next, time_left=torch.tensor([float(length - t - 1)]), reward=torch.tensor([0.1 * t]), done=flag,
                terminated=flag))

    return steps()


#: The states the cache encodes over robot_stream(8, jump_at=5), each once: with TD(0) every s' and the jump's s
#: (10); with a window of 4 the same up to the jump (6), then, the windows holding the jump taking the unfused path
#: (the loss encodes its own states), each step's s alone (3); at lr 0 each step's s (8).
ENCODED = {"head TD(0)": 10, "head TD(lambda) window 4": 9, "lr 0": 8}


@pytest.mark.parametrize("name, setting", [("head TD(0)", dict(trainable="head", lr=1e-4)),
                                           ("head TD(lambda) window 4", dict(trainable="head", lr=1e-4, window=4, lmbda=0.9)),
                                           ("lr 0", dict(trainable="all", lr=0.0))], ids=list(ENCODED))
def test_unchanging_encoders_encode_each_state_once_with_the_same_values(name: str, setting: dict) -> None:
    """Where the encoders cannot change (heads-only, or lr 0), the default MobileNetV3 ensemble's adapter keeps the
    features of the stream's latest states: over a robot's double-buffered stream (one jump) it
    serves the predictions and member values, and ends at the weights, of the same adapter encoding every state of
    every pass, while encoding each state once. The encoders' BatchNorm statistics are estimated on images first, as
    in every trained module: then a state's features at batch 1 and in a pair differ in float rounding (~1e-6), so
    learning settings agree to rounding (the learning rate small: Adam turns the rounding of a gradient near 0 into
    a step of ±lr); at lr 0 each state is encoded alone either way, and agrees to the bit."""
    from opere_rl.modules import make_value_ensemble
    from opere_rl.training import recalibrate_batchnorm

    offline = make_value_ensemble(2, horizon=20, hidden=128, seed=0)
    g = torch.Generator().manual_seed(3)
    images = lambda: torch.randint(0, 256, (32, 3, 32, 32), dtype=torch.uint8, generator=g)  # noqa: E731
    calibration = TensorDict(pixels=images(), map_image=images(), time_left=torch.ones(32, 1), batch_size=[32])
    recalibrate_batchnorm(offline, calibration, offline.in_keys, batch_size=16, seed=0)  # leaves it in eval mode
    for member in offline.members:  # a trained-looking head, so that TD moves the values
        torch.nn.init.normal_(member.residual.head[-1].weight, 0, 0.1, generator=g)
    cached, uncached = OnlineTDAdapter(offline, **setting), OnlineTDAdapter(offline, **setting)
    assert cached._features is not None
    uncached._features = None
    learns = setting["lr"] > 0
    same = (lambda a, b: torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-4)) if learns else (
        lambda a, b: torch.testing.assert_close(a, b, rtol=0, atol=0))
    length, jump_at = 8, 5
    for a, b in zip(robot_stream(length, jump_at), robot_stream(length, jump_at)):
        same(cached.step(a), uncached.step(b))
        same(cached.last_members, uncached.last_members)
    for p, q in zip(cached.module.state_dict().values(), uncached.module.state_dict().values()):
        same(p, q)
    assert learns == any(not torch.equal(p, q) for p, q in zip(cached.module.parameters(), offline.parameters()))
    assert cached._features.encoded == ENCODED[name]
    assert cached.skipped == uncached.skipped == 0


def test_adapters_whose_encoders_learn_or_batch_norms_move_keep_no_features(default_offline: MinEnsembleValue) -> None:
    assert OnlineTDAdapter(default_offline, lr=1e-3)._features is None
    assert OnlineTDAdapter(default_offline, lr=1e-3, trainable="head", train_mode=True)._features is None
    assert OnlineTDAdapter(default_offline, lr=1e-3, trainable="head")._features is not None


def test_a_window_keeps_its_own_copy_of_each_transition() -> None:
    """TD(λ) over a window of 4 on the default ensemble, fed a robot's double-buffered stream (each step overwrites
    the buffers of the s before it): the same predictions and weights as fed fresh copies of the same transitions.
    Holding the caller's tensors instead, the window's older steps would turn into the newest frames (its chain
    broken, its targets wrong)."""
    from opere_rl.modules import make_value_ensemble

    offline = make_value_ensemble(2, horizon=20, hidden=32, seed=0).eval()
    for member in offline.members:
        torch.nn.init.normal_(member.residual.head[-1].weight, 0, 0.1)
    setting = dict(lr=1e-3, window=4, lmbda=0.9)
    aliased, copied = OnlineTDAdapter(offline, **setting), OnlineTDAdapter(offline, **setting)
    for step in robot_stream(6, jump_at=6):
        assert torch.equal(aliased.step(step), copied.step(step.clone()))
    assert all(torch.equal(p, q) for p, q in zip(aliased.module.parameters(), copied.module.parameters()))
