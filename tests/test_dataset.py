"""Tests of opere_rl.data: building, reopening (memmap, another process), splits, samplers, atomicity, errors."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data.replay_buffers import RandomSampler, SamplerWithoutReplacement, SliceSampler
from torchrl.objectives.value.functional import reward2go

from opere_rl import keys
from opere_rl.data import (
    build_dataset,
    episode_ids,
    episodes_of,
    load_dataset,
    read_meta,
    select_episodes,
    slice_sampler,
    split_episodes,
    transition_sampler,
)
from opere_rl.data.dataset import BUILDER_FILE
from opere_rl.errors import OpereError
from tests.memory import HAS_PROC, NEEDS_PROC, dataset_mb, figures_in_fresh_process

K, F = 4, keys.NUM_CANDIDATE_FEATURES


def make_trajectory(lengths: list[int], first_episode: int = 0, seed: int = 0, map_size: int = 8) -> TensorDict:
    """Whole episodes of the given lengths in the key contract, flat [N], random observations."""
    g = torch.Generator().manual_seed(seed)
    n = sum(lengths)
    ends = torch.tensor(lengths).cumsum(0) - 1
    done = torch.zeros(n, 1, dtype=torch.bool)
    done[ends] = True

    def observations() -> dict[str, torch.Tensor]:
        return {
            keys.MAP_IMAGE: torch.randint(0, 256, (n, 3, map_size, map_size), dtype=torch.uint8, generator=g),
            keys.POSE: torch.randn(n, 3, generator=g),
            keys.COVERAGE: torch.rand(n, 3, generator=g) * 100,
            keys.CANDIDATES: torch.randn(n, K, F, generator=g),
            keys.CANDIDATE_MASK: torch.rand(n, K, generator=g) > 0.3,
        }

    return TensorDict(
        {
            **observations(),
            keys.ACTION: torch.randint(0, K, (n,), generator=g),
            keys.ACTION_LOG_PROB: -torch.rand(n, generator=g),
            keys.EPISODE: torch.cat([torch.full((length,), first_episode + i) for i, length in enumerate(lengths)]),
            keys.STEP: torch.cat([torch.arange(length) for length in lengths]),
            keys.NEXT: {
                **observations(),
                keys.REWARD: torch.rand(n, 1, generator=g) * 3,
                keys.DONE: done,
                keys.TERMINATED: done.clone(),
                keys.TRUNCATED: torch.zeros_like(done),
            },
        },
        batch_size=[n],
    )


def random_lengths(count: int, seed: int) -> list[int]:
    g = torch.Generator().manual_seed(seed)
    return torch.randint(1, 30, (count,), generator=g).tolist()


@pytest.fixture
def trajectories() -> list[TensorDict]:
    """Three trajectories of several random-length episodes each (ids 0..11)."""
    return [make_trajectory(random_lengths(4, seed), first_episode=4 * seed, seed=seed) for seed in range(3)]


@pytest.fixture
def dataset_path(tmp_path: Path, trajectories: list[TensorDict]) -> Path:
    path = tmp_path / "dataset"
    build_dataset(iter(trajectories), path, gamma=0.9)
    return path


def stored(rb) -> TensorDictBase:
    """All rows of a dataset buffer's storage (memmap views)."""
    return rb.storage[:]


def assert_same_rows(got: TensorDictBase, want: TensorDictBase) -> None:
    assert set(got.keys(True, True)) == set(want.keys(True, True))
    for key in want.keys(True, True):
        assert got.get(key).dtype == want.get(key).dtype, key
        assert torch.equal(got.get(key).as_subclass(torch.Tensor), want.get(key)), key


def test_build_stores_everything_with_mc_return(tmp_path: Path, trajectories: list[TensorDict]) -> None:
    rb = build_dataset(iter(trajectories), tmp_path / "d", gamma=0.9)
    data = torch.cat(trajectories)
    assert len(rb) == data.shape[0]
    rows = stored(rb)
    assert rows.get(keys.MC_RETURN).dtype == torch.float32
    assert rows.get(keys.MC_RETURN).shape == (data.shape[0], 1)
    assert_same_rows(rows.exclude(keys.MC_RETURN), data)
    meta = read_meta(tmp_path / "d")
    assert (meta["gamma"], meta["num_episodes"], meta["num_steps"], meta["format_version"]) == (0.9, 12, data.shape[0], 1)
    listed = {tuple(entry["key"]): (entry["dtype"], entry["shape"]) for entry in meta["keys"]}
    assert listed[(keys.MC_RETURN,)] == ("float32", [1])
    assert listed[(keys.NEXT, keys.MAP_IMAGE)] == ("uint8", [3, 8, 8])
    assert len(listed) == len(list(rows.keys(True, True)))


def test_input_is_not_modified(tmp_path: Path) -> None:
    data = make_trajectory([3, 4])
    build_dataset(data, tmp_path / "d")
    assert keys.MC_RETURN not in data.keys()


def test_mc_return_by_hand(tmp_path: Path) -> None:
    data = make_trajectory([3, 2])
    data[keys.NEXT, keys.REWARD] = torch.tensor([[1.0], [2.0], [3.0], [4.0], [5.0]])
    rb = build_dataset(data, tmp_path / "d", gamma=0.9)
    # episode 0: G2 = 3, G1 = 2 + 0.9·3 = 4.7, G0 = 1 + 0.9·4.7 = 5.23; episode 1: G1 = 5, G0 = 4 + 0.9·5 = 8.5
    expected = torch.tensor([[5.23], [4.7], [3.0], [8.5], [5.0]])
    torch.testing.assert_close(stored(rb).get(keys.MC_RETURN).as_subclass(torch.Tensor), expected)
    rb1 = build_dataset(data, tmp_path / "d1", gamma=1.0)
    torch.testing.assert_close(
        stored(rb1).get(keys.MC_RETURN).as_subclass(torch.Tensor), torch.tensor([[6.0], [5.0], [3.0], [9.0], [5.0]])
    )


@pytest.mark.parametrize("gamma", [1.0, 0.9, 0.5])
def test_mc_return_matches_reward2go_per_episode(tmp_path: Path, trajectories: list[TensorDict], gamma: float) -> None:
    rows = stored(build_dataset(trajectories, tmp_path / "d", gamma=gamma))
    for episode in episode_ids(rows).tolist():
        steps = rows[rows.get(keys.EPISODE) == episode]
        reward = steps.get((keys.NEXT, keys.REWARD)).as_subclass(torch.Tensor)
        done = steps.get((keys.NEXT, keys.DONE)).as_subclass(torch.Tensor)
        want = reward2go(reward, done, gamma, time_dim=-2)
        torch.testing.assert_close(steps.get(keys.MC_RETURN).as_subclass(torch.Tensor), want, rtol=1e-5, atol=1e-5)


def test_iterable_equals_single_tensordict(tmp_path: Path, trajectories: list[TensorDict]) -> None:
    from_iterable = stored(build_dataset((t for t in trajectories), tmp_path / "a", gamma=0.9))
    from_single = stored(build_dataset(torch.cat(trajectories), tmp_path / "b", gamma=0.9))
    assert_same_rows(from_iterable, from_single)


LOAD_SCRIPT = textwrap.dedent(
    """
    import sys, torch
    from tensordict import MemoryMappedTensor
    from opere_rl.data import load_dataset
    path, expected = sys.argv[1], sys.argv[2]
    rb = load_dataset(path, batch_size=8)
    rows = rb.storage[:]
    want = torch.load(expected)
    rows = rows.flatten_keys("/")
    assert sorted(rows.keys()) == sorted(want)
    for key in want:
        leaf = rows.get(key)
        assert isinstance(leaf, MemoryMappedTensor), (key, type(leaf))
        assert leaf.filename.startswith(path), leaf.filename
        assert torch.equal(leaf.as_subclass(torch.Tensor), want[key]), key
    assert rb.sample().shape == (8,)
    print("OK", len(rb))
    """
)


def test_load_in_new_process_is_identical_and_memmapped(dataset_path: Path, tmp_path: Path) -> None:
    expected = tmp_path / "expected.pt"
    torch.save(stored(load_dataset(dataset_path)).flatten_keys("/").clone().to_dict(), expected)
    result = subprocess.run(
        [sys.executable, "-c", LOAD_SCRIPT, str(dataset_path.resolve()), str(expected)], capture_output=True, text=True
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.split()[-2:] == ["OK", str(read_meta(dataset_path)["num_steps"])]


RSS_SCRIPT = textwrap.dedent(
    """
    import sys
    from opere_rl.data import load_dataset

    rss, anon = rss_mb("VmRSS:"), rss_mb("RssAnon:")
    rb = load_dataset(sys.argv[1], batch_size=64)
    opened = rss_mb("VmRSS:") - rss
    for _ in range(10):
        rb.sample()
    print(opened, rss_mb("RssAnon:") - anon)
    """
)


@pytest.mark.slow
@pytest.mark.skipif(not HAS_PROC, reason=NEEDS_PROC)
def test_load_does_not_read_data_into_memory(tmp_path: Path) -> None:
    """A ~190 MB dataset (64×64 map images) opens with no RSS growth and samples without copying it.

    Sampling maps file pages (page cache, counted in RssFile, reclaimable), so
    the check after sampling is on anonymous memory.
    """
    path = tmp_path / "big"
    parts = (make_trajectory([200] * 10, first_episode=10 * i, seed=i, map_size=64) for i in range(4))
    build_dataset(parts, path)
    data_mb = dataset_mb(path)
    assert data_mb > 150
    opened_mb, anon_mb = figures_in_fresh_process(RSS_SCRIPT, path)
    assert opened_mb < 0.05 * data_mb, f"opening grew the RSS by {opened_mb:.0f} MB for a {data_mb:.0f} MB dataset"
    assert anon_mb < 0.05 * data_mb, f"sampling grew anonymous memory by {anon_mb:.0f} MB for a {data_mb:.0f} MB dataset"


def test_loaded_dataset_is_read_only(dataset_path: Path) -> None:
    rb = load_dataset(dataset_path)
    with pytest.raises(RuntimeError, match="doesn't allow writing"):
        rb.extend(make_trajectory([2], first_episode=99))


def test_episode_ids_and_select(dataset_path: Path, trajectories: list[TensorDict]) -> None:
    rb = load_dataset(dataset_path)
    assert episode_ids(rb).tolist() == list(range(12))
    data = torch.cat(trajectories)
    assert episode_ids(data).tolist() == list(range(12))
    chosen = select_episodes(rb, [7, 2])
    want = data[(data.get(keys.EPISODE) == 2) | (data.get(keys.EPISODE) == 7)]
    assert_same_rows(chosen.exclude(keys.MC_RETURN), want)
    with pytest.raises(ValueError, match=r"episodes not in the data: \[42\]"):
        select_episodes(rb, [1, 42])


def test_episodes_of_gives_each_episode_whole_in_order(dataset_path: Path, trajectories: list[TensorDict]) -> None:
    episodes = episodes_of(load_dataset(dataset_path).storage[:])
    data = torch.cat(trajectories)
    assert len(episodes) == 12
    for number, episode in enumerate(episodes):
        assert_same_rows(episode.exclude(keys.MC_RETURN), data[data.get(keys.EPISODE) == number])
    interleaved = data[torch.tensor([0, int((data.get(keys.EPISODE) == 0).sum()), 1])]
    with pytest.raises(OpereError, match="the steps of episode 0 are not contiguous"):
        episodes_of(interleaved)
    with pytest.raises(OpereError, match="the steps of episode 0 are not contiguous"):
        split_episodes(interleaved)


@pytest.mark.parametrize("fractions", [(0.8, 0.2), (0.5, 0.25, 0.25), (1.0,)])
def test_split_episodes_whole_disjoint_deterministic(dataset_path: Path, fractions: tuple[float, ...]) -> None:
    rb = load_dataset(dataset_path)
    episode = stored(rb).get(keys.EPISODE).as_subclass(torch.Tensor)
    parts = split_episodes(rb, fractions, seed=3)
    assert len(parts) == len(fractions)
    everything = torch.cat(parts)
    assert sorted(everything.tolist()) == list(range(len(rb)))  # disjoint and covering
    episode_sets = [set(episode[part].tolist()) for part in parts]
    for part, ids in zip(parts, episode_sets):
        assert (part.diff() > 0).all()  # ascending: episodes stay contiguous, in time order
        assert part.numel() == int(torch.isin(episode, torch.tensor(sorted(ids), dtype=torch.long)).sum())  # whole
    assert sum(len(ids) for ids in episode_sets) == 12
    assert [len(ids) for ids in episode_sets] == [round(12 * sum(fractions[: i + 1])) - round(12 * sum(fractions[:i])) for i in range(len(fractions))]
    again = split_episodes(rb, fractions, seed=3)
    assert all(torch.equal(a, b) for a, b in zip(parts, again))


def test_split_depends_on_seed(dataset_path: Path) -> None:
    rb = load_dataset(dataset_path)
    splits = {tuple(split_episodes(rb, (0.5, 0.5), seed=seed)[0].tolist()) for seed in range(5)}
    assert len(splits) > 1


@pytest.mark.parametrize("fractions", [(0.8, 0.3), (1.2, -0.2), ()])
def test_split_rejects_bad_fractions(dataset_path: Path, fractions: tuple[float, ...]) -> None:
    with pytest.raises(ValueError, match="fractions"):
        split_episodes(load_dataset(dataset_path), fractions)


def test_transition_samplers(dataset_path: Path) -> None:
    assert isinstance(transition_sampler(without_replacement=False), RandomSampler)
    rb = load_dataset(dataset_path, batch_size=7, sampler=transition_sampler())
    assert isinstance(rb.sampler, SamplerWithoutReplacement)
    n = len(rb)
    seen = torch.cat([rb.sample().get("index").reshape(-1) for _ in range(n // 7)])
    assert len(set(seen.tolist())) == len(seen)  # an epoch without repeats
    rb = load_dataset(dataset_path, batch_size=16, sampler=transition_sampler(without_replacement=False))
    batch = rb.sample()
    assert batch.shape == (16,) and batch.get(keys.MAP_IMAGE).shape == (16, 3, 8, 8)


@pytest.mark.filterwarnings("ignore:SliceSampler returned a short flat batch")
def test_slice_sampler_gives_contiguous_same_episode_slices(dataset_path: Path) -> None:
    sampler = slice_sampler(6)
    assert isinstance(sampler, SliceSampler) and sampler.traj_key == keys.EPISODE and not sampler.strict_length
    rb = load_dataset(dataset_path, batch_size=24, sampler=sampler)
    for _ in range(20):
        batch = rb.sample()
        ends = batch.get((keys.NEXT, keys.TRUNCATED)).reshape(-1) | batch.get((keys.NEXT, keys.DONE)).reshape(-1)
        assert bool(ends[-1])
        stops = (torch.nonzero(ends).squeeze(1) + 1).tolist()
        starts = [0, *stops[:-1]]
        for start, stop in zip(starts, stops):
            piece = batch[start:stop]
            assert 1 <= piece.shape[0] <= 6
            index = piece.get("index").reshape(-1)
            assert (index.diff() == 1).all()
            assert (piece.get(keys.EPISODE) == piece.get(keys.EPISODE)[0]).all()
            assert (piece.get(keys.STEP).diff() == 1).all()


def test_exception_mid_iteration_leaves_nothing(tmp_path: Path, trajectories: list[TensorDict]) -> None:
    def failing():
        yield trajectories[0]
        yield trajectories[1]
        raise RuntimeError("the log reader failed")

    path = tmp_path / "out" / "dataset"
    with pytest.raises(RuntimeError, match="the log reader failed"):
        build_dataset(failing(), path)
    assert not path.exists()
    assert list(path.parent.iterdir()) == []  # no temporary folder left behind


def test_interrupt_leaves_nothing(tmp_path: Path, trajectories: list[TensorDict]) -> None:
    def interrupted():
        yield trajectories[0]
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        build_dataset(interrupted(), tmp_path / "dataset")
    assert list(tmp_path.iterdir()) == []


def test_failed_overwrite_keeps_the_old_dataset(dataset_path: Path, trajectories: list[TensorDict]) -> None:
    before = stored(load_dataset(dataset_path)).clone()

    def failing():
        yield trajectories[0]
        raise RuntimeError("boom")

    with pytest.raises(RuntimeError, match="boom"):
        build_dataset(failing(), dataset_path, overwrite=True)
    assert_same_rows(stored(load_dataset(dataset_path)), before)
    assert sorted(p.name for p in dataset_path.parent.iterdir()) == ["dataset"]


def test_overwrite_rules(dataset_path: Path, tmp_path: Path) -> None:
    with pytest.raises(OpereError, match="already exists"):
        build_dataset(make_trajectory([2]), dataset_path)
    rb = build_dataset(make_trajectory([2, 3], first_episode=50), dataset_path, overwrite=True)
    assert len(rb) == 5 and episode_ids(rb).tolist() == [50, 51]
    assert episode_ids(load_dataset(dataset_path)).tolist() == [50, 51]

    empty = tmp_path / "empty"
    empty.mkdir()
    assert len(build_dataset(make_trajectory([2]), empty, overwrite=True)) == 2

    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "precious.txt").write_text("keep me")
    with pytest.raises(OpereError, match="not an opere_rl dataset: refusing to overwrite"):
        build_dataset(make_trajectory([2]), foreign, overwrite=True)
    assert (foreign / "precious.txt").read_text() == "keep me"

    a_file = tmp_path / "file"
    a_file.write_text("x")
    with pytest.raises(OpereError, match="refusing to overwrite"):
        build_dataset(make_trajectory([2]), a_file, overwrite=True)


def test_rebuild_in_place_from_the_loaded_dataset(dataset_path: Path) -> None:
    """A dataset's own rows (memmap, with mc_return) rebuild it with another gamma, replacing it."""
    old = load_dataset(dataset_path)
    rb = build_dataset(old.storage[:], dataset_path, gamma=1.0, overwrite=True)
    rows = stored(rb)
    assert read_meta(dataset_path)["gamma"] == 1.0
    reward = rows.get((keys.NEXT, keys.REWARD)).as_subclass(torch.Tensor)
    done = rows.get((keys.NEXT, keys.DONE)).as_subclass(torch.Tensor)
    torch.testing.assert_close(rows.get(keys.MC_RETURN).as_subclass(torch.Tensor), reward2go(reward, done, 1.0))


def test_relative_path(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    build_dataset(make_trajectory([2, 3]), Path("sub") / "d")
    rb = load_dataset("sub/d")
    assert len(rb) == 5
    assert stored(rb).get(keys.POSE).filename.startswith(str(tmp_path / "sub" / "d"))


def _drop(data: TensorDict, key) -> TensorDict:
    return data.exclude(key)


def _with(data: TensorDict, key, value) -> TensorDict:
    data = data.clone()
    data.set(key, value)
    return data


def _invalid_inputs():
    good = make_trajectory([3, 4])
    n = good.shape[0]
    swapped_steps = _with(good, keys.STEP, torch.tensor([0, 1, 2, 1, 0, 2, 3]))
    late_start = _with(good, keys.STEP, good[keys.STEP] + 1)
    interleaved_ep = _with(good, keys.EPISODE, torch.tensor([0, 0, 1, 1, 0, 1, 1]))
    interleaved_ep = _with(interleaved_ep, keys.STEP, torch.tensor([0, 1, 0, 1, 2, 2, 3]))
    no_end = _with(good, (keys.NEXT, keys.DONE), torch.zeros(n, 1, dtype=torch.bool))
    early_done = good.clone()
    early_done[keys.NEXT, keys.DONE][0] = True
    nan_reward = good.clone()
    nan_reward[keys.NEXT, keys.REWARD][1] = float("nan")
    return {
        "missing episode": ([_drop(good, keys.EPISODE)], r"missing required key episode"),
        "missing step": ([_drop(good, keys.STEP)], r"missing required key step"),
        "missing reward": ([_drop(good, (keys.NEXT, keys.REWARD))], r"missing required key \('next', 'reward'\)"),
        "missing done": ([_drop(good, (keys.NEXT, keys.DONE))], r"missing required key \('next', 'done'\)"),
        "reward shape": ([_with(good, (keys.NEXT, keys.REWARD), torch.ones(n))], r"\('next', 'reward'\) must be float32 \[1\] per step, got float32 \[\]"),
        "done dtype": ([_with(good, (keys.NEXT, keys.DONE), torch.ones(n, 1))], r"must be bool \[1\] per step, got float32 \[1\]"),
        "episode dtype": ([_with(good, keys.EPISODE, good[keys.EPISODE].int())], r"episode must be int64"),
        "not flat": ([good.reshape(1, n)], r"expected a flat TensorDict of shape \[N\], got \[1, 7\]"),
        "not a tensordict": ([{"episode": torch.zeros(3)}], r"expected a TensorDict, got dict"),
        "steps out of order": ([swapped_steps], r"episode 1 has step 1 at row 3, expected 0 \(steps must be 0, 1, 2"),
        "steps not from 0": ([late_start], r"episode 0 has step 1 at row 0, expected 0"),
        "episode not contiguous": ([interleaved_ep], r"the steps of episode 0 are not contiguous"),
        "no final done": ([no_end], r"episode 0 does not end with done=True"),
        "done mid-episode": ([early_done], r"episode 0 has done=True at step 0, before its last step"),
        "nan reward": ([nan_reward], r"non-finite"),
        "episode in two trajectories": ([good, make_trajectory([2], first_episode=1)], r"trajectory 1: episodes \[1\] also appear"),
        "keys differ": ([good, _drop(make_trajectory([2], first_episode=5), keys.POSE)], r"trajectory 1: keys differ.*missing \['pose'\]"),
        "shapes differ": ([good, make_trajectory([2], first_episode=5, map_size=16)], r"trajectory 1: key map_image is uint8 \[3, 16, 16\] per step but uint8 \[3, 8, 8\]"),
        "empty": ([], r"no steps to store"),
        "only empty": ([good[:0]], r"no steps to store"),
    }


INVALID = _invalid_inputs()


@pytest.mark.parametrize("case", sorted(INVALID))
def test_invalid_input(tmp_path: Path, case: str) -> None:
    inputs, message = INVALID[case]
    path = tmp_path / "dataset"
    with pytest.raises(OpereError, match=message) as info:
        build_dataset(iter(inputs), path)
    assert str(path) in str(info.value)
    assert list(tmp_path.iterdir()) == []


def test_bad_gamma_leaves_nothing(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="gamma"):
        build_dataset(make_trajectory([2]), tmp_path / "d", gamma=1.5)
    assert list(tmp_path.iterdir()) == []


def test_load_rejects_what_is_not_a_dataset(dataset_path: Path, tmp_path: Path) -> None:
    with pytest.raises(OpereError, match="no meta.json"):
        load_dataset(tmp_path / "absent")
    plain = tmp_path / "plain"
    plain.mkdir()
    with pytest.raises(OpereError, match="not an opere_rl dataset: no meta.json"):
        load_dataset(plain)
    (plain / "meta.json").write_text("{not json")
    with pytest.raises(OpereError, match="unreadable meta.json"):
        load_dataset(plain)
    (plain / "meta.json").write_text(json.dumps({"format": "something else"}))
    with pytest.raises(OpereError, match="not an opere_rl dataset"):
        load_dataset(plain)


def _edit_meta(path: Path, **changes) -> None:
    meta = json.loads((path / "meta.json").read_text())
    meta.update(changes)
    (path / "meta.json").write_text(json.dumps(meta))


def test_load_rejects_damaged_datasets(dataset_path: Path) -> None:
    meta = read_meta(dataset_path)
    image = next(entry for entry in meta["keys"] if entry["key"] == [keys.MAP_IMAGE])
    image_file = dataset_path / image["file"]
    with image_file.open("r+b") as file:
        file.truncate(image["bytes"] // 2)
    with pytest.raises(OpereError, match=r"damaged dataset: storage/map_image.memmap has \d+ bytes, expected"):
        load_dataset(dataset_path)
    assert image_file.stat().st_size == image["bytes"] // 2  # the check runs before mapping (which would extend it)
    image_file.unlink()
    with pytest.raises(OpereError, match="incomplete dataset: storage/map_image.memmap is missing"):
        load_dataset(dataset_path)
    (dataset_path / "storage" / "storage_metadata.json").unlink()
    with pytest.raises(OpereError, match="storage_metadata.json is missing"):
        load_dataset(dataset_path)
    _edit_meta(dataset_path, format_version=99)
    with pytest.raises(OpereError, match="format version 99"):
        load_dataset(dataset_path)
    _edit_meta(dataset_path, format_version=1, keys=None)
    with pytest.raises(OpereError, match="damaged meta.json"):
        load_dataset(dataset_path)


def test_load_rejects_meta_that_disagrees_with_storage(dataset_path: Path) -> None:
    meta = read_meta(dataset_path)
    _edit_meta(dataset_path, num_steps=meta["num_steps"] + 1)
    with pytest.raises(OpereError, match="steps but meta.json says"):
        load_dataset(dataset_path)
    _edit_meta(dataset_path, num_steps=meta["num_steps"], keys=meta["keys"][1:])
    with pytest.raises(OpereError, match="storage keys do not match meta.json"):
        load_dataset(dataset_path)


def test_a_new_build_removes_the_folders_of_killed_builds_and_only_those(tmp_path: Path) -> None:
    """A SIGKILLed build leaves a hidden ``.<name>.*.building`` folder; the next build beside it deletes those
    whose builder process is gone (or, without a builder file, unchanged for an hour), never a live one's
    nor another host's."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    alive = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    host = socket.gethostname()
    try:
        folders = {}
        for name, builder in (("dead", f"{host} {gone.pid}"), ("alive", f"{host} {alive.pid}"), ("elsewhere", f"other-host {gone.pid}"),
                              ("old", None), ("fresh", None)):
            folder = tmp_path / f".data.{name}.building"
            (folder / "chunks").mkdir(parents=True)
            if builder is not None:
                (folder / BUILDER_FILE).write_text(builder)
            folders[name] = folder
        os.utime(folders["old"], (0, 0))
        build_dataset(make_trajectory([3, 4]), tmp_path / "data")
        assert {name for name, folder in folders.items() if folder.exists()} == {"alive", "elsewhere", "fresh"}
        assert not any(p.name.endswith(".building") and p not in folders.values() for p in tmp_path.iterdir())  # its own is gone too
    finally:
        alive.kill()
        alive.wait()
