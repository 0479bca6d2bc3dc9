"""Out-of-core reading: gather_rows equals indexing, training on a memmap dataset gives the in-memory
weights exactly, and reading a dataset whole keeps a process's RSS far below the dataset's size."""

from __future__ import annotations

import os
import textwrap
from pathlib import Path

import pytest
import torch
from tensordict import MemoryMappedTensor, TensorDict, TensorDictBase

from opere_rl import keys
from opere_rl.data import build_dataset, gather_rows, load_dataset
from opere_rl.data import rows as rows_module
from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue
from opere_rl.objectives import MCValueLoss
from opere_rl.training import OfflineTraining, torch_threads, train_offline
from tests.memory import HAS_PROC, NEEDS_PROC, dataset_mb, figures_in_fresh_process


def image_episodes(lengths: list[int], px: int, first_episode: int = 0, seed: int = 0) -> TensorDict:
    """Whole episodes [N] with random uint8 [3, px, px] ``pixels`` and ``map_image`` at s and s'."""
    g = torch.Generator().manual_seed(seed)
    n = sum(lengths)
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[torch.tensor(lengths).cumsum(0) - 1] = True

    def images() -> torch.Tensor:
        return torch.randint(0, 256, (n, 3, px, px), dtype=torch.uint8, generator=g)

    return TensorDict(
        {
            keys.PIXELS: images(),
            keys.MAP_IMAGE: images(),
            keys.POSE: torch.randn(n, 3, generator=g),
            keys.EPISODE: torch.cat([torch.full((length,), first_episode + i) for i, length in enumerate(lengths)]),
            keys.STEP: torch.cat([torch.arange(length) for length in lengths]),
            keys.NEXT: {keys.PIXELS: images(), keys.MAP_IMAGE: images(), keys.REWARD: torch.rand(n, 1, generator=g), keys.DONE: done},
        },
        batch_size=[n],
    )


@pytest.fixture
def stored(tmp_path: Path) -> TensorDictBase:
    """All rows of a small memmap dataset (5 episodes, 60 steps, 32 px images): memmap leaves."""
    build_dataset(image_episodes([9, 14, 5, 20, 12], px=32), tmp_path / "d", gamma=0.9)
    return load_dataset(tmp_path / "d").storage[:]


def assert_same(got: TensorDictBase, want: TensorDictBase) -> None:
    assert got.batch_size == want.batch_size and got.get(keys.NEXT, got).batch_size == want.get(keys.NEXT, want).batch_size
    assert set(got.keys(True, True)) == set(want.keys(True, True))
    for key, value in want.items(True, True):
        assert type(got.get(key)) is torch.Tensor, key
        assert got.get(key).dtype == value.dtype and torch.equal(got.get(key), value.as_subclass(torch.Tensor)), key


def test_gather_rows_equals_indexing(stored: TensorDictBase) -> None:
    assert all(isinstance(leaf, MemoryMappedTensor) for leaf in stored.values(True, True))
    n = stored.shape[0]
    generator = torch.Generator().manual_seed(0)
    mixed = stored.copy()
    mixed.set("in_memory", torch.arange(n, dtype=torch.float32)[:, None])  # as the recipe adds target probabilities
    for data in (stored, stored[7:], stored.select(keys.PIXELS, (keys.NEXT, keys.DONE)), mixed, stored.clone()):
        index = torch.randint(-data.shape[0], data.shape[0], (25,), generator=generator)
        assert_same(gather_rows(data, index), data[index])
    empty = torch.zeros(0, dtype=torch.int64)
    assert_same(gather_rows(stored, empty), stored[empty])
    with pytest.raises(IndexError):
        gather_rows(stored, torch.tensor([0, n]))


def test_training_on_memmap_gives_the_in_memory_weights(stored: TensorDictBase, monkeypatch: pytest.MonkeyPatch) -> None:
    """Same seed: training on the memmap rows (read with preadv) and on an in-memory copy (plain indexing)
    gives bit-identical weights, BatchNorm statistics included."""
    reads = []
    preadv = os.preadv
    monkeypatch.setattr(rows_module.os, "preadv", lambda *args: reads.append(1) or preadv(*args))

    def trained(data: TensorDictBase) -> dict[str, torch.Tensor]:
        value = MinEnsembleValue(DualEncoderValueNet(hidden=8), num_members=2, seed=0)
        budget = OfflineTraining(epochs=2, batch_size=16, lr=1e-3, precise_bn_batch_size=32)
        with torch_threads(1):  # 2 threads crawl on a shared 2-core machine
            train_offline(MCValueLoss(value), data, budget, seed=3, progress=False)
        return value.state_dict()

    from_memory = trained(stored.clone())
    assert not reads
    from_files = trained(stored)
    assert reads  # the memmap leaves went through preadv
    assert from_files.keys() == from_memory.keys()
    for name, tensor in from_memory.items():
        assert torch.equal(from_files[name], tensor), name


RSS_SCRIPT = textwrap.dedent(
    """
    import sys
    import torch
    from opere_rl.data import gather_rows, load_dataset

    def epoch_growth(data, gather):
        before = rss_mb()
        order = torch.randperm(data.shape[0], generator=torch.Generator().manual_seed(0))
        for start in range(0, len(order), 32):
            gather(data, order[start : start + 32])
        return rss_mb() - before

    data = load_dataset(sys.argv[1]).storage[:]
    print(epoch_growth(data, gather_rows), epoch_growth(data, lambda d, i: d[i]))
    """
)


@pytest.mark.skipif(not HAS_PROC, reason=NEEDS_PROC)
def test_reading_a_dataset_whole_keeps_rss_bounded(tmp_path: Path) -> None:
    """A ~400 MB dataset (128 px images) read whole in shuffled batches of 32: gather_rows grows a fresh
    process's RSS by a small fraction of it; plain indexing (then, in the same process) by most of it."""
    path = tmp_path / "big"
    build_dataset((image_episodes([250] * 2, px=128, first_episode=2 * i, seed=i) for i in range(4)), path)
    data_mb = dataset_mb(path)
    assert data_mb > 350
    gathered_mb, indexed_mb = figures_in_fresh_process(RSS_SCRIPT, path)
    assert gathered_mb < 0.1 * data_mb, f"gather_rows grew the RSS by {gathered_mb:.0f} MB for a {data_mb:.0f} MB dataset"
    assert indexed_mb > 0.5 * data_mb, f"indexing grew the RSS by {indexed_mb:.0f} MB only: the check would not see the problem"
