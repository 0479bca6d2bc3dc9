"""Online TD(0) (or TD(λ) over a window of the latest steps) adaptation of a copy of an offline value
module while an episode streams in."""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Callable, Iterable
from contextlib import nullcontext
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.objectives.utils import distance_loss
from tqdm import tqdm

from opere_rl.keys import NEXT
from opere_rl.modules.value import eval_mode
from opere_rl.objectives.value import TD0ValueLoss, TDLambdaValueLoss, member_values_of
from opere_rl.online.features import FeatureCache
from opere_rl.online.guard import DEFAULT_BAND_STDS, ValueBand, WeightSnapshot
from opere_rl.training import module_device, torch_threads

#: Adam options used unless ``optimizer_kwargs`` says otherwise: the single-tensor
#: CPU default costs ~25 ms per step on a 2-member MobileNetV3 ensemble; the fused
#: kernel is about 3x cheaper, multi-tensor "foreach" barely (benchmarks/bench_value.py).
DEFAULT_ADAM_KWARGS: dict[str, Any] = {"fused": True}


def flatten_parameters(params: list[torch.nn.Parameter]) -> tuple[torch.nn.Parameter, list[torch.Tensor]]:
    """Make ``params`` views of one flat parameter [P] and their ``.grad`` views of its gradient [P].

    Adam is elementwise, so Adam over the flat parameter is Adam over them all,
    with one tensor to loop over instead of hundreds (the optimiser's
    per-tensor Python work is ~3 ms of an online step of a 2-member
    MobileNetV3 ensemble). Backward accumulates into the gradient views in
    place. Returns the flat parameter (its ``.grad`` set) and the gradient views.
    """
    if len({p.dtype for p in params}) > 1 or len({p.device for p in params}) > 1:
        raise ValueError("flat parameters need one dtype and one device")
    flat = torch.nn.Parameter(torch.cat([p.detach().reshape(-1) for p in params]))
    flat.grad = torch.zeros_like(flat)
    grads, offset = [], 0
    for param in params:
        n = param.numel()
        param.data = flat.data[offset : offset + n].view_as(param)
        param.grad = flat.grad[offset : offset + n].view_as(param)
        grads.append(param.grad)
        offset += n
    return flat, grads


class OnlineTDAdapter:
    """Adapt θ' (a deep copy of an offline value module) by TD(0) on each incoming transition.

    The offline module is never mutated: its weights are snapshotted at
    construction and :meth:`reset` returns θ' to them.

    Args:
        value_module: the offline value network (e.g. a
            :class:`~opere_rl.modules.MinEnsembleValue`), writing ``state_value``.
        lr: Adam learning rate; 0: no adaptation (each step predicts only, under the offline weights:
            what an Adam step at lr 0 would leave, without its backward pass).
        gamma: discount of the TD(0) target.
        updates_per_step: TD(0) updates per transition.
        max_grad_norm: clip the gradient norm to this where given.
        train_mode: run updates with θ' in train mode. The default (``False``)
            updates in eval mode: one transition's BatchNorm batch statistics
            are meaningless (and fail on 1x1 feature maps).
        fused: compute V(s) (with gradient) and V(s') (the TD target, detached)
            in one forward pass of the stacked pair (s, s'), and take the
            returned prediction from that same pass (it is V(s) under θ' before
            the update, in eval mode). With ``window`` > 1, one pass over the
            window's states s_0 … s_{T-1} and its last s'_{T-1}, the next values
            being the values of the states after (s'_t is s_{t+1}; a window where
            that does not hold on every input takes the unfused path). Equivalent
            to the unfused path (prediction, targets under ``no_grad``, V(s):
            2T + 1 states for a window of T, against T + 1) up to float rounding,
            because in eval mode every sample of a batch is computed
            independently; about 2x faster for one transition.
            ``None`` (default): fused when ``train_mode`` is ``False`` (in
            train mode BatchNorm would mix s and s' batch statistics, so the
            unfused path is used) and the loss's functional parameters are
            θ''s own. ``True`` where either does not hold is an error.
        optimizer_kwargs: extra keyword arguments for ``torch.optim.Adam``
            (default :data:`DEFAULT_ADAM_KWARGS`: the fused kernel).
        flat_parameters: make θ''s parameters views of one flat tensor
            (:func:`flatten_parameters`) that Adam updates in one go: the same
            update up to float rounding, ~5 ms less per step here. ``False``:
            Adam over each parameter tensor.
        band: the values θ' may produce (a :class:`~opere_rl.online.guard.ValueBand`
            or ``(low, high)``). ``None`` (default): the offline module's output
            scale, the training returns' mean ± ``band_stds`` std
            (:meth:`ValueBand.from_output_scale`; ``train_mc`` and
            ``set_output_scale`` set it); where the module has no (or an
            identity) :class:`~opere_rl.modules.OutputScale`, only finiteness
            is guarded. ``ValueBand.from_returns(returns, k)`` gives k × the
            returns' range.
        band_stds: the default band's half-width in the returns' std.
        trainable: ``"all"`` (every parameter of θ') or ``"head"`` (only the
            parameters of the members' MLP heads, those named ``...head...``:
            the encoders stay at their offline weights and get no gradient).
            Where the encoders do not change (``"head"``, or ``lr`` 0) on a
            groupable module in eval mode, the encoders' features of the
            stream's latest states are kept
            (:class:`~opere_rl.online.features.FeatureCache`): each state is
            encoded once, not as s' and again as s (and T + 1 times in a
            window of T): the same values up to float rounding (a state
            encoded alone instead of in a pair), to the bit at ``lr`` 0.
        anchor: weight of an L2 pull of the trained parameters back to their
            offline values, added to the TD(0) loss (0: none).
        window: with ``window`` > 1, each update is semi-gradient TD(λ) over
            the latest ``window`` transitions of the stream
            (:class:`~opere_rl.objectives.TDLambdaValueLoss`: λ-returns cut at
            episode ends, bootstrapped at the newest step), so a reward reaches
            the values of the states before it without waiting for TD(0) to
            carry it back step by step. 1 (default): TD(0) on the new transition.
            A window holds only consecutive steps, each learnt from: a step
            the guard skips (non-finite s, s' or loss, or values outside the
            band under the offline weights too) empties it, and the next
            window starts at the step after. The λ-return chains r_t, V(s'_t)
            and G^λ_{t+1} on the premise that s'_t is the state of the next
            step in the window; dropping the skipped step alone would join the
            steps on either side (its reward lost, s'_{t-1} taken to lead to
            s_{t+1}), and keeping it would put the very values or inputs the
            guard refused into every target before it.
        lmbda: λ of the windowed update (needs ``window`` > 1; 0 there is TD(0)
            on every transition of the window).
        grouped: run θ''s members' encoders as one grouped network (``vectorize="grouped"``
            on its copy: the same values and gradients, ~1.2–1.3× faster steps at 32–64 px,
            ``benchmarks/bench_speed.py``). ``None`` (default): where the module allows it
            (:attr:`~opere_rl.modules.MinEnsembleValue.groupable`).
        threads: torch intra-op threads for :meth:`step` (the caller's setting
            is restored after each step); ``None`` leaves them alone. One thread
            is the fastest for one transition and the only robust choice on
            cores other processes keep busy (``benchmarks/bench_value.py``,
            "under load").

    Divergence guard: each step checks the member values of s (and s' on the
    fused path; a window's newest s and s') of θ' against the band (all finite and inside). Weights that
    pass are kept as the last good ones; weights that fail are rolled back to
    the last good ones (Adam restarted), then to the offline ones if those
    fail too, counted in ``rollbacks``, and the step's prediction is computed
    again from the restored weights. Where even the offline weights leave the
    band on this state, the prediction is clamped into it and the update
    skipped. A transition with non-finite floating-point inputs (NaN or inf
    pixels) is not learnt from; with a non-finite s the last good prediction
    is served again.

    Speed (one transition, 2-member MobileNetV3 ensemble, 2-core CPU; see
    ``benchmarks/bench_value.py``): the fused pass, flat parameters and fused
    Adam make a step about 2x faster than the three-pass, per-tensor,
    single-tensor-Adam path on the same thread count. It runs on one thread
    (``threads=1``): batch-1 work does not gain from a second thread, and
    with other processes busy on the cores libgomp's spin-waiting makes 2
    threads many times slower (``OMP_WAIT_POLICY=PASSIVE`` avoids that
    collapse). The guard costs one copy of θ' per step (~2 ms here) and a
    second forward pass only on a step that rolls back.

    Attributes:
        module: θ', the adapted copy.
        band: the guard's :class:`~opere_rl.online.guard.ValueBand`, or ``None`` (finiteness only).
        skipped: updates skipped since the last :meth:`reset` (non-finite inputs, loss or
            gradient, or values outside the band under the offline weights too).
        rollbacks: times since the last :meth:`reset` θ' left the band and was rolled back.
        last_members: every member's prediction ``[E]`` from the last :meth:`step` (the spread behind its minimum).
    """

    def __init__(
        self,
        value_module: TensorDictModuleBase,
        lr: float = 1e-4,
        gamma: float = 1.0,
        updates_per_step: int = 1,
        max_grad_norm: float | None = None,
        train_mode: bool = False,
        fused: bool | None = None,
        optimizer_kwargs: dict[str, Any] | None = None,
        flat_parameters: bool = True,
        *,
        band: ValueBand | tuple[float, float] | None = None,
        band_stds: float = DEFAULT_BAND_STDS,
        threads: int | None = 1,
        trainable: str = "all",
        anchor: float = 0.0,
        window: int = 1,
        lmbda: float = 0.0,
        grouped: bool | None = None,
    ):
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        if lmbda and window == 1:
            raise ValueError("lmbda needs window > 1 (TD(λ) over one transition is TD(0))")
        if trainable not in ("all", "head"):
            raise ValueError(f"trainable must be 'all' or 'head', got {trainable!r}")
        if not anchor >= 0:
            raise ValueError(f"anchor must be >= 0, got {anchor}")
        if fused and train_mode:
            raise ValueError("fused=True needs train_mode=False (BatchNorm in eval mode)")
        self.module = copy.deepcopy(value_module).train(train_mode)
        groupable = bool(getattr(self.module, "groupable", False))
        if grouped and not groupable:
            raise ValueError("grouped=True needs a MinEnsembleValue whose members can run grouped")
        if groupable if grouped is None else grouped:
            self.module.vectorize = "grouped"
        self._device = module_device(self.module)  # where inputs go: found once, not on every step
        self._offline_state = {k: v.detach().clone() for k, v in value_module.state_dict().items()}
        self.loss = TD0ValueLoss(self.module, gamma=gamma)
        self.window_loss = TDLambdaValueLoss(self.module, gamma=gamma, lmbda=lmbda) if window > 1 else None
        self.window, self.lmbda = int(window), float(lmbda)
        self._recent: deque[TensorDictBase] = deque(maxlen=self.window)
        self.lr = lr
        self.updates_per_step = updates_per_step
        self.max_grad_norm = max_grad_norm
        self.optimizer_kwargs = dict(DEFAULT_ADAM_KWARGS if optimizer_kwargs is None else optimizer_kwargs)
        fusable = not train_mode and self._loss_uses_module_parameters()
        if fused and not fusable:
            raise ValueError("fused=True needs a value module whose parameters the TD loss uses as they are")
        self.fused = fusable if fused is None else fused
        if trainable == "head":
            for name, param in self.module.named_parameters():
                param.requires_grad_("head" in name.split("."))
        self.trainable, self.anchor = trainable, float(anchor)
        frozen_encoders = trainable == "head" or lr == 0
        self._features = FeatureCache(self.module, self.window + 1) if frozen_encoders and groupable and not train_mode else None
        self._params = [p for p in self.module.parameters() if p.requires_grad]
        if not self._params:
            raise ValueError(f"the value module has no parameters to adapt (trainable={trainable!r})")
        self._flat, self._grads = flatten_parameters(self._params) if flat_parameters else (None, [])
        self._anchor_at = [p.detach().clone() for p in self._optimised()] if self.anchor else []
        self.band = ValueBand(*band) if isinstance(band, tuple) else band or ValueBand.from_output_scale(value_module, band_stds)
        self.threads = threads
        changing_buffers = [b for b in self.module.buffers() if b.is_floating_point()] if train_mode else []
        self._good = WeightSnapshot([*self._optimised(), *changing_buffers])
        self.reset()

    def _loss_uses_module_parameters(self) -> bool:
        """Whether the loss's functional parameters are θ' itself (so calling θ' directly is the loss's forward)."""
        if self.loss.value_network is not self.module:
            return False
        params = self.loss.value_network_params.flatten_keys(".")
        return all(params.get(name, default=None) is p for name, p in self.module.named_parameters())

    def reset(self) -> None:
        """θ' back to the offline weights (also the last good ones), a fresh Adam optimiser, the counters to 0."""
        self._restart(offline=True)
        self.skipped = 0
        self.rollbacks = 0
        self._recent.clear()
        if self._features is not None:
            self._features.clear()
        self.last_members: torch.Tensor | None = None
        self._last_good_prediction: torch.Tensor | None = None
        self._last_good_members: torch.Tensor | None = None

    def _restart(self, offline: bool) -> None:
        """θ' to the offline weights (``offline``) or the last good ones, with a fresh Adam optimiser."""
        if offline:
            self.module.load_state_dict(self._offline_state)  # copies into the flat parameter's views
            self._good.save()
        else:
            self._good.restore()
        self.optimizer = torch.optim.Adam(self._optimised(), lr=self.lr, **self.optimizer_kwargs)

    def _in_band(self, values: torch.Tensor) -> bool:
        return self.band.contains(values) if self.band is not None else bool(torch.isfinite(values).all())

    def _guarded(self, compute: Callable[[], tuple[torch.Tensor, ...]], checked: int) -> tuple[tuple[torch.Tensor, ...], bool]:
        """``compute()`` under θ' if its output ``checked`` (member values) is in the band, else under the
        last good weights, else under the offline ones; with whether the weights used passed."""
        out = compute()
        if self._in_band(out[checked]):
            if self.lr:  # at lr 0 θ' stays at the offline weights, the last good ones already
                self._good.save()
            return out, True
        self.rollbacks += 1
        for offline in (False, True):
            self._restart(offline)
            out = compute()
            if self._in_band(out[checked]):
                return out, True
        return out, False

    def _finite_inputs(self, transition: TensorDictBase) -> tuple[bool, bool]:
        """Whether the floating-point value inputs of s, and of s', are all finite."""
        def finite(td: TensorDictBase) -> bool:
            return all(bool(torch.isfinite(x).all()) for x in (td.get(k) for k in self.module.in_keys) if x.is_floating_point())

        return finite(transition), finite(transition.get(NEXT))

    def predict(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The min-ensemble estimate ``[..., 1]`` of θ' for the states in ``tensordict`` (eval mode, no
        gradient), guarded as :meth:`step` is (θ' may be rolled back; values outside the band even under
        the offline weights are clamped into it)."""
        tensordict = tensordict.to(self._device)
        with torch_threads(self.threads) if self.threads else nullcontext():
            (value, _), good = self._guarded(lambda: self._predict(tensordict), checked=1)
        return value if good or self.band is None else self.band.clamp(value)

    def _predict(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The estimate ``[..., 1]`` and the member values ``[..., E, 1]``."""
        keys = self.loss.tensor_keys
        with torch.no_grad(), eval_mode(self.module):
            if self._features is not None and tensordict.batch_size == (1,):  # a stream's state: cached
                members = self._features.member_values(tensordict)
                return members.min(dim=-2).values, members
            out = self.module(tensordict.copy())
            return out.get(keys.value), member_values_of(out, keys.value, keys.value_members)

    def _chained(self, steps: TensorDictBase) -> bool:
        """Whether each step's s' of ``steps`` ``[T]`` is the next step's s on every value input."""
        next_td = steps.get(NEXT)
        return all(torch.equal(next_td.get(key)[:-1], steps.get(key)[1:]) for key in self.module.in_keys)

    def _chain_values(self, steps: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One forward pass of θ' (its current mode, with gradient) on s_0 … s_{T-1} and s'_{T-1} of a chain
        of steps ``[T]`` (:meth:`_chained`; one transition: the pair (s, s')).

        Returns the member values ``[T + 1, E, 1]`` (row t: s_t, row T: s'_{T-1}), the
        min-ensemble estimate of the newest s ``[1, 1]`` (detached) and the member values
        of the newest s and s' ``[2, E, 1]`` (what the guard checks).
        """
        states = TensorDict(batch_size=[steps.shape[0] + 1])
        for key in self.module.in_keys:
            states.set(key, torch.cat([steps.get(key), steps.get(NEXT).get(key)[-1:]]))
        if self._features is not None:
            members = self._features.member_values(states)
            return members, members[-2:-1].min(dim=-2).values.detach(), members[-2:]
        out = self.module(states)
        keys = self.loss.tensor_keys
        members = member_values_of(out, keys.value, keys.value_members)
        return members, out.get(keys.value)[-2:-1].detach(), members[-2:]

    def _fused_loss(self, steps: TensorDictBase, members: torch.Tensor) -> torch.Tensor:
        """The TD loss of a chain of steps ``[T]`` from its fused pass's member values ``[T + 1, E, 1]``
        (each V(s'_t) is row t + 1, detached)."""
        loss = self.window_loss if self.window_loss is not None else self.loss
        targets = loss.targets(steps, next_values=members[1:])
        # the loss's regression: mean over members, then over the steps (no mask in a stream)
        return distance_loss(members[:-1], targets, loss.loss_function).mean()

    def _update(self, steps: TensorDictBase, members: torch.Tensor | None = None, fused: bool = False) -> bool:
        """One optimiser step on ``steps`` (the transition, or the window: :meth:`_steps_with`); ``fused`` (a chain
        of steps, :meth:`_chained`): from the fused pass's ``members``, a new pass where not given. False where
        skipped (non-finite loss or gradient)."""
        self._zero_grads()
        if fused and members is None:
            members = self._chain_values(steps)[0]
        if fused:
            loss = self._fused_loss(steps, members)
        elif self.window_loss is not None:
            loss = self.window_loss(steps)["loss_value"]
        else:
            loss = self.loss(steps)["loss_value"]
        if self.anchor:
            loss = loss + self.anchor * sum((p - p0).pow(2).sum() for p, p0 in zip(self._optimised(), self._anchor_at))
        if torch.isfinite(loss):
            loss.backward()
            if not self.max_grad_norm:  # only the finiteness check: no rescaling pass
                grads = [p.grad for p in self._optimised() if p.grad is not None]
                # One C++ loop over the gradients (get_total_norm loops in Python on CPU).
                norm = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads))) if grads else torch.zeros(())
            else:
                norm = torch.nn.utils.clip_grad_norm_(self._optimised(), self.max_grad_norm)
            if torch.isfinite(norm):
                self.optimizer.step()
                return True
        self._zero_grads()
        self.skipped += 1
        return False

    def _optimised(self) -> list[torch.nn.Parameter]:
        """The tensors Adam updates: the flat parameter, or every parameter."""
        return [self._flat] if self._flat is not None else self._params

    def _zero_grads(self) -> None:
        """Zero the flat gradient, re-linking any parameter whose ``.grad`` was replaced (e.g. by ``zero_grad()``)."""
        if self._flat is None:
            self.optimizer.zero_grad(set_to_none=True)
            return
        for param, grad in zip(self._params, self._grads):
            if param.grad is not grad:
                param.grad = grad
        self._flat.grad.zero_()

    def step(self, transition: TensorDictBase) -> torch.Tensor:
        """Predict V(s) of one transition (before updating), then run the TD(0) update(s) on it.

        ``transition`` holds one step (batch ``[]`` or ``[1]``) with the value
        inputs, ``("next", <inputs>)``, ``("next", "reward")`` and the end flags.
        Returns the prediction, a scalar tensor (guarded: see the class). Inputs are moved to θ''s
        device (the offline module's: move it to adapt on a GPU); outputs stay there.
        """
        if transition.numel() != 1:
            raise ValueError(f"step takes one transition, got batch size {tuple(transition.batch_size)}")
        with torch_threads(self.threads) if self.threads else nullcontext():
            return self._step(transition.reshape(1).to(self._device))

    def _steps_with(self, transition: TensorDictBase) -> TensorDictBase:
        """What an update on ``transition`` learns from: itself ``[1]``, or with ``window`` > 1 the latest
        transitions of the stream ending with it ``[T ≤ window]``."""
        if self.window_loss is None:
            return transition
        return torch.cat([*self._recent, transition][-self.window :])

    def _step(self, transition: TensorDictBase) -> torch.Tensor:
        finite_s, finite_next = self._finite_inputs(transition)
        if not finite_s:
            self.skipped += self.updates_per_step
            self._recent.clear()
            self.last_members = self._last_good_members
            return self._fallback_prediction()
        updates = 0 if self.lr == 0 else self.updates_per_step  # an Adam step at lr 0 leaves θ' as it is
        steps = self._steps_with(transition) if updates and finite_next else None
        if not self.fused or steps is None or not self._chained(steps):  # the guarded prediction, then any updates
            (prediction, members), good = self._guarded(lambda: self._predict(transition), checked=1)
            self.last_members = members.detach().reshape(-1)
            self._learn(transition, steps if good else None, updates)
            return self._served(prediction, good)
        # θ' before the update: the prediction, and the V(s') of the targets
        (members, prediction, _), good = self._guarded(lambda: self._chain_values(steps), checked=2)
        self.last_members = members[-2, :, 0].detach()
        self._learn(transition, steps if good else None, updates, members)
        return self._served(prediction, good)

    def _learn(self, transition: TensorDictBase, steps: TensorDictBase | None, updates: int, members: torch.Tensor | None = None) -> None:
        """``updates`` updates on ``steps``, fused where the fused pass's ``members`` are given (the first update
        from them, each later one from a pass of its own), the transition joining the window; ``steps`` ``None``
        (not learnt from): all counted skipped, the window emptied."""
        if steps is None:
            self.skipped += updates
            self._recent.clear()
            return
        if self.window_loss is not None:  # a copy: a caller may overwrite its buffers in place before the window is done
            self._recent.append(transition.clone())
        for done in range(updates):
            first = members if done == 0 else None
            if not self._update(steps, first, fused=members is not None):  # θ' did not change: the rest would repeat it
                self.skipped += updates - 1 - done
                self._recent.clear()
                return

    def _served(self, prediction: torch.Tensor, good: bool) -> torch.Tensor:
        """The scalar prediction to return: as computed where the weights passed the guard, else clamped
        into the band (``last_members`` too)."""
        prediction = prediction.detach().reshape(())
        if good:
            self._last_good_prediction, self._last_good_members = prediction, self.last_members
            return prediction
        if self.band is None:
            self.last_members = self._last_good_members
            return self._fallback_prediction()
        self.last_members = self.band.clamp(self.last_members)
        return self.band.clamp(prediction)

    def _fallback_prediction(self) -> torch.Tensor:
        """The last good prediction since :meth:`reset`, else the band's middle, else NaN."""
        if self._last_good_prediction is not None:
            return self._last_good_prediction
        return torch.tensor((self.band.low + self.band.high) / 2 if self.band is not None else float("nan"), dtype=torch.float32)

    def predict_episode(
        self, episode: TensorDictBase, before_step: Callable[[int], None] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Algorithm 2 over one episode ``episode`` [T] (steps in time order), from the offline weights
        (:meth:`reset` first: each episode is a new run): V(s_t) under θ' adapted on the steps before t, then
        its update on step t. ``before_step(t)`` is called before step t (to look at ``module`` then).

        Returns:
            the served predictions float32 [T] and every member's prediction [T, E].
        """
        self.reset()
        values, members = [], []
        for t in range(episode.shape[0]):
            if before_step is not None:
                before_step(t)
            values.append(self.step(episode[t : t + 1]).cpu())
            members.append(self.last_members.cpu())
        return torch.stack(values), torch.stack(members)

    def run(self, stream: Iterable[TensorDictBase], progress: bool = True) -> torch.Tensor:
        """:meth:`step` over a TensorDict ``[T]`` (row by row) or any iterator of transitions: predictions ``[T]``."""
        total = len(stream) if hasattr(stream, "__len__") else None
        predictions = [self.step(t) for t in tqdm(stream, total=total, desc="online TD(0)", disable=not progress)]
        return torch.stack(predictions) if predictions else torch.empty(0)
