"""train_offline under torch.distributed (2 CPU processes, gloo): one DDP step equals the single-process
step on the union of the ranks' batches; after the same steps the ranks hold identical weights."""

from __future__ import annotations

import os
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from tensordict import TensorDict
from torch import nn

from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue
from opere_rl.objectives import MCValueLoss
from opere_rl.training import OfflineTraining, shard, train_offline

N = 16


def linear_data() -> TensorDict:
    g = torch.Generator().manual_seed(0)
    x = torch.randn(N, 3, generator=g)
    return TensorDict(observation=x, mc_return=(x @ torch.tensor([1.0, -2.0, 0.5]) + 1.0)[:, None], batch_size=[N])


def image_data() -> TensorDict:
    g = torch.Generator().manual_seed(1)
    images = torch.randint(0, 255, (N, 3, 32, 32), dtype=torch.uint8, generator=g)
    return TensorDict(map_image=images, mc_return=torch.randn(N, 1, generator=g), batch_size=[N])


def linear_value() -> MinEnsembleValue:
    return MinEnsembleValue(nn.Linear(3, 1), num_members=2, in_keys=("observation",), seed=0)


def image_value() -> MinEnsembleValue:
    torch.manual_seed(0)
    return MinEnsembleValue(lambda: DualEncoderValueNet(hidden=8, inputs=("map_image",)), num_members=2, in_keys=("map_image",))


def _worker(rank: int, world: int, init: str, out: str) -> None:
    torch.set_num_threads(1)
    dist.init_process_group("gloo", init_method=init, rank=rank, world_size=world)
    try:
        one_step = linear_value()  # one step: a batch of N / world rows per rank
        train_offline(MCValueLoss(one_step), linear_data(), OfflineTraining(epochs=1, batch_size=N // world, lr=1e-2), seed=3, progress=False)
        mobile = image_value()  # rank-dependent init on purpose: DDP broadcasts rank 0's weights
        if rank == 1:
            with torch.no_grad():
                for p in mobile.parameters():
                    p.add_(1.0)
        train_offline(MCValueLoss(mobile), image_data(), OfflineTraining(epochs=2, batch_size=4, lr=1e-3), seed=3, progress=False)
        torch.save({"linear": one_step.state_dict(), "mobile": mobile.state_dict()}, Path(out) / f"rank{rank}.pt")
    finally:
        dist.destroy_process_group()


def test_ddp_step_is_the_union_step_and_ranks_agree(tmp_path: Path) -> None:
    os.environ.pop("WORLD_SIZE", None)
    mp.spawn(_worker, args=(2, f"file://{tmp_path / 'init'}", str(tmp_path)), nprocs=2, join=True)
    ranks = [torch.load(tmp_path / f"rank{r}.pt", weights_only=True) for r in (0, 1)]
    for name in ("linear", "mobile"):
        for key, value in ranks[0][name].items():
            assert torch.equal(value, ranks[1][name][key]), (name, key)
    single = linear_value()  # one step on the whole union (N rows) in this process
    train_offline(MCValueLoss(single), linear_data(), OfflineTraining(epochs=1, batch_size=N, lr=1e-2), seed=3, progress=False)
    for key, value in single.state_dict().items():
        torch.testing.assert_close(ranks[0]["linear"][key], value, rtol=1e-5, atol=1e-6)
    assert not torch.equal(single.state_dict()["members.0.weight"], linear_value().state_dict()["members.0.weight"])  # it moved


def test_shards_are_disjoint_equal_and_cover_the_union() -> None:
    order = torch.randperm(11, generator=torch.Generator().manual_seed(0))
    parts = [shard(order, r, 2) for r in (0, 1)]
    assert [len(p) for p in parts] == [5, 5]
    assert not set(parts[0].tolist()) & set(parts[1].tolist())
    assert set(torch.cat(parts).tolist()) <= set(order.tolist())
