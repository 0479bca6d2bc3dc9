"""Offline training loop shared by every estimator: epochs of shuffled minibatches through a loss module.

The loss is any :class:`torchrl.objectives.LossModule` returning ``loss_*``
entries (their sum is minimised); ``after_step`` runs after every optimiser
step (e.g. :meth:`~opere_rl.objectives.FQELoss.update_target`). Batches are
drawn under a generator seeded by ``seed``, so a run is a function of its seed
on a given machine.

Under ``torchrun`` (an initialised ``torch.distributed`` process group) the
loss runs inside :class:`~torch.nn.parallel.DistributedDataParallel`: every
rank draws the same shuffled order, takes its own shard of it
(``order[rank::world]``, equal lengths) and DDP averages the gradients, so one
step equals a single-process step on the union of the ranks' batches and the
ranks keep identical weights. BatchNorm normalises each rank's batch on its
own (SyncBatchNorm needs GPUs); the running statistics follow rank 0 (DDP
broadcasts buffers) until precise BN recomputes them identically everywhere.

After training, every BatchNorm's running statistics are recomputed over the
training data ("precise BN", :func:`recalibrate_batchnorm`): MobileNetV3's
BatchNorm layers average with momentum 0.01, so after a short training their
running statistics still mix in the activations of much earlier weights and
eval-mode predictions come out nearly constant.

:func:`train_choosing_epoch` runs the same loop with the epoch chosen on
held-out data: the network is scored before training and after every epoch
and the weights of the best-scored epoch are kept.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm.auto import tqdm

from opere_rl.data.augment import shift_images
from opere_rl.data.rows import gather_rows
from opere_rl.errors import OpereError


@dataclass(frozen=True)
class OfflineTraining:
    """The budget of one offline training run.

    Args:
        epochs: passes over the data.
        batch_size: steps per minibatch (the last, smaller batch of an epoch is dropped
            where it would hold a single step: BatchNorm cannot train on one sample).
        lr: Adam's learning rate.
        weight_decay: Adam's weight decay (an L2 penalty on every trained parameter).
        image_shift: pad of DrQ's random shift on each batch's images, s and s′ alike
            (:func:`~opere_rl.data.augment.shift_images`); 0: none. Precise BN sees them unshifted.
        max_grad_norm: clip the gradient norm to this where given.
        precise_bn: recompute BatchNorm statistics over the data after training.
        precise_bn_batch_size: batch size of that pass (large batches: better variance estimates).
    """

    epochs: int = 5
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.0
    image_shift: int = 0
    max_grad_norm: float | None = None
    precise_bn: bool = True
    precise_bn_batch_size: int = 256

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 2 or not self.lr > 0 or self.weight_decay < 0 or self.image_shift < 0:
            raise ValueError(f"need epochs >= 1, batch_size >= 2, lr > 0, weight_decay >= 0 and image_shift >= 0, got {self}")


DEVICES = ("cpu", "cuda", "auto")


def resolve_device(name: str) -> torch.device:
    """The torch device of a ``device`` setting: ``"cpu"``, ``"cuda"`` (an error where no GPU is visible)
    or ``"auto"`` (CUDA where available, else CPU).

    Raises:
        OpereError: an unknown name, or ``"cuda"`` without a CUDA device.
    """
    if name not in DEVICES:
        raise OpereError(f"device must be one of {', '.join(DEVICES)}, got {name!r}", "device")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise OpereError("device=cuda but torch sees no CUDA device (use device=cpu or device=auto)", "device")
    return torch.device(name)


def module_device(module: nn.Module) -> torch.device:
    """The device of ``module``'s first parameter (or buffer) that holds data; CPU for a module without
    any (TorchRL's functional losses keep their networks' own copies on the ``meta`` device)."""
    for tensor in (*module.parameters(), *module.buffers()):
        if tensor.device.type != "meta":
            return tensor.device
    return torch.device("cpu")


@contextmanager
def torch_threads(n: int) -> Iterator[None]:
    """torch's intra-op threads set to ``n`` inside, restored after (batch-1 online work runs fastest on one)."""
    before = torch.get_num_threads()
    torch.set_num_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def rank_and_world() -> tuple[int, int]:
    """(rank, world size) of the default ``torch.distributed`` process group; (0, 1) without one."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def shard(order: torch.Tensor, rank: int, world: int) -> torch.Tensor:
    """Rank ``rank``'s share of ``order``: every ``world``-th index from ``rank``, all shards cut to one length."""
    return order[rank::world][: len(order) // world]


def batches_per_epoch(n: int, batch_size: int) -> int:
    """Minibatches of one epoch over ``n`` steps (a trailing batch of one step is dropped)."""
    full, rest = divmod(n, batch_size)
    return full + (rest > 1)


def loss_networks(loss: nn.Module) -> list[tuple[nn.Module, TensorDictBase | None]]:
    """A loss's networks with the functional parameters it runs them with (None: their own).

    TorchRL's ``convert_to_functional`` keeps each ``<name>_network`` outside the
    loss's submodules and its parameters and buffers in ``<name>_network_params``.
    """
    found = []
    for name, value in vars(loss).items():
        if name.endswith("_network") and isinstance(value, nn.Module):
            found.append((value, getattr(loss, f"{name}_params", None)))
    return found


def recalibrate_batchnorm(module: nn.Module, data: TensorDictBase, in_keys: list, *, batch_size: int, seed: int) -> None:
    """Re-estimate every BatchNorm's running statistics over ``data`` under the current weights.

    One pass in train mode, without gradients, over shuffled batches of
    ``data``'s ``in_keys`` with a cumulative average (``momentum=None``);
    the module is left in eval mode. No-op without BatchNorm.
    """
    norms = [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return
    momenta = [m.momentum for m in norms]
    for norm in norms:
        norm.reset_running_stats()
        norm.momentum = None
    order = torch.randperm(data.shape[0], generator=torch.Generator().manual_seed(seed))
    inputs = data.select(*in_keys)
    module.train()
    with torch.no_grad():
        for start in range(0, data.shape[0], batch_size):
            batch = order[start : start + batch_size]
            if batch.numel() > 1:  # BatchNorm cannot normalise a batch of one
                module(gather_rows(inputs, batch).to(module_device(module)))
    for norm, momentum in zip(norms, momenta):
        norm.momentum = momentum
    module.eval()


def _recalibrate_loss(loss: nn.Module, data: TensorDictBase, batch_size: int, seed: int) -> None:
    for network, params in loss_networks(loss):
        # With functional parameters, the BatchNorm updates land in the loss's own buffers.
        with nullcontext() if params is None else params.to_module(network):
            recalibrate_batchnorm(network, data, list(getattr(network, "in_keys", [])), batch_size=batch_size, seed=seed)


def set_mode(loss: nn.Module, training: bool) -> None:
    """Train or eval mode for a loss and its networks: TorchRL's ``convert_to_functional`` keeps a
    loss's ``<name>_network`` modules outside its submodules, so ``loss.train()`` alone misses them."""
    loss.train(training)
    for network, _ in loss_networks(loss):
        network.train(training)


def adam(params: list[nn.Parameter], **kwargs: Any) -> torch.optim.Adam:
    """``torch.optim.Adam`` over ``params``, fused (one kernel over every tensor: 1.8 × faster a step for the
    default ensemble's 560 tensors on one CPU thread, the same update up to float rounding) where they are all
    floating point on the CPU or a CUDA device, which the fused implementation requires."""
    fused = bool(params) and all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
    return torch.optim.Adam(params, fused=fused or None, **kwargs)


def train_offline(
    loss: nn.Module,
    data: TensorDictBase,
    training: OfflineTraining,
    *,
    seed: int,
    after_step: Callable[[], None] | None = None,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
    progress: bool = True,
    desc: str = "train",
    calibrate_each_epoch: bool = False,
) -> list[dict[str, float]]:
    """Minimise the sum of ``loss(batch)``'s ``loss_*`` entries with Adam.

    Args:
        loss: a loss module; its parameters (network and loss's own) are optimised.
        data: flat [N] steps (in memory or memmap) holding the keys the loss reads;
            batches are gathered by index, memmap leaves read from their files
            (:func:`~opere_rl.data.gather_rows`), so a memmap dataset is never
            loaded whole and the resident memory stays bounded however large it is.
            Under ``torch.distributed``, the same data on every rank (each reads only its shard's rows).
        training: the budget.
        seed: seeds the batch order.
        after_step: called after every optimiser step.
        on_epoch: called with (epoch, the mean of each loss output over this rank's batches of the epoch);
            a return value of True stops training after that epoch (early stopping; under
            ``torch.distributed`` every rank must decide alike).
        progress: show a progress bar over the batches.
        desc: the progress bar's label.
        calibrate_each_epoch: with ``training.precise_bn``, re-estimate the BatchNorm statistics over
            ``data`` at the end of every epoch, before ``on_epoch``, so that a network evaluated there
            (early stopping) is the one eval mode will use; with the default, only after the last epoch.
            The running statistics of a few hundred batches at MobileNetV3's BatchNorm momentum (0.01)
            are still mostly their initial values: evaluated with them, the image network's output is
            nearly constant.

    Returns:
        per epoch, the mean of each scalar entry of the loss's output. The loss and its
        networks are left in eval mode.
    """
    n = data.shape[0]
    rank, world = rank_and_world()
    if n // world < 2:
        raise ValueError(f"need at least 2 steps per rank to train on, got {n} for {world} rank(s)")
    batch_size = min(training.batch_size, n // world)
    params = [p for p in loss.parameters() if p.requires_grad]
    device = module_device(loss)  # batches go where the loss's parameters are: move the loss to train on a GPU
    optimiser = adam(params, lr=training.lr, weight_decay=training.weight_decay)
    generator = torch.Generator().manual_seed(int(seed))
    shifts = torch.Generator().manual_seed(int(seed) + 1)  # its own stream: the batch order stays the seed's
    per_epoch = batches_per_epoch(n // world, batch_size)
    history: list[dict[str, float]] = []
    calibrated = False  # whether the last epoch run ended with a precise-BN pass
    set_mode(loss, True)
    model = DistributedDataParallel(loss) if world > 1 else loss
    with tqdm(total=training.epochs * per_epoch, desc=desc, unit="batch", disable=not progress or rank > 0, leave=False) as bar:
        for epoch in range(training.epochs):
            order = shard(torch.randperm(n, generator=generator), rank, world)
            sums: dict[str, float] = {}
            for b in range(per_epoch):
                batch = gather_rows(data, order[b * batch_size : (b + 1) * batch_size])
                if training.image_shift:
                    batch = shift_images(batch, training.image_shift, shifts)
                batch = batch.to(device)
                out = model(batch)
                total = sum(v for k, v in out.items() if k.startswith("loss_"))
                optimiser.zero_grad(set_to_none=True)
                total.backward()
                if training.max_grad_norm is not None:
                    nn.utils.clip_grad_norm_(params, training.max_grad_norm)
                optimiser.step()
                if after_step is not None:
                    after_step()
                for k, v in out.items():
                    if v.numel() == 1:
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
                bar.update()
                bar.set_postfix_str(f"epoch {epoch + 1} loss {float(total.detach()):.3g}")
            history.append({k: v / per_epoch for k, v in sums.items()})
            calibrated = calibrate_each_epoch and training.precise_bn
            if calibrated:
                _recalibrate_loss(loss, data, training.precise_bn_batch_size, seed)
                set_mode(loss, True)
            if on_epoch is not None and on_epoch(epoch, history[-1]) is True:
                break
    if training.precise_bn and not calibrated:
        _recalibrate_loss(loss, data, training.precise_bn_batch_size, seed)
    set_mode(loss, False)
    return history


def train_choosing_epoch(
    loss: nn.Module,
    data: TensorDictBase,
    training: OfflineTraining,
    *,
    module: nn.Module,
    score: Callable[[], float],
    seed: int,
    patience: int | None = None,
    on_epoch: Callable[[int, dict[str, float]], None] | None = None,
    progress: bool = True,
    desc: str = "train",
) -> tuple[list[dict[str, float]], list[float]]:
    """:func:`train_offline` with the epoch chosen on held-out data.

    ``score()`` (lower is better: e.g. ``module``'s NRMSE on validation episodes, computed in eval mode)
    is taken before training (epoch 0) and after every epoch, with the BatchNorm statistics re-estimated
    over ``data`` first where ``training.precise_bn`` (``calibrate_each_epoch``: the network scored is the
    one eval mode will use).
    At the end ``module`` gets back its state (parameters and buffers) of the first epoch with the lowest
    score. With ``patience``, training stops once that many epochs in a row did not beat the best.
    ``on_epoch`` gets (epoch, loss means) as in :func:`train_offline`, before that epoch is scored.

    Returns:
        the loss means per epoch run (:func:`train_offline`'s) and the scores per epoch, from 0
        (``len`` = epochs run + 1); the chosen epoch is the first index of the lowest score.
    """
    if patience is not None and patience < 1:
        raise ValueError(f"patience must be at least 1, got {patience}")
    scores: list[float] = []
    best: dict[str, Any] = {}

    def take_score(epoch: int) -> None:
        scores.append(float(score()))
        if len(scores) == 1 or scores[-1] < min(scores[:-1]):
            best["epoch"], best["state"] = epoch, {k: v.detach().clone() for k, v in module.state_dict().items()}

    def after_epoch(epoch: int, metrics: dict[str, float]) -> bool:
        if on_epoch is not None:
            on_epoch(epoch, metrics)
        take_score(epoch + 1)
        return patience is not None and epoch + 1 - best["epoch"] >= patience

    take_score(0)
    history = train_offline(loss, data, training, seed=seed, on_epoch=after_epoch, progress=progress, desc=desc,
                            calibrate_each_epoch=True)
    module.load_state_dict(best["state"])
    return history, scores
