"""Out-of-core training: one epoch over a memmap dataset larger than the memory training may use, in bounded RSS.

Builds a dataset of at least ``--size-gb`` GB (1 GB = 10^9 bytes) of images
(``pixels`` and ``map_image`` at s and s', uint8 [3, S, S] each, S =
``--image-size``) and trains the min-ensemble value module on it for one
epoch, checking that the training process's peak resident set (VmHWM, file
pages included) stays under ``--rss-limit-gb``:

- the build (a child process): ``--episodes`` real episodes of
  ``--episode-steps`` steps are simulated with ``ExplorationEnv`` (corridor
  world, ``BehaviourPolicy``, camera and map at S px) and written through
  :func:`~opere_rl.data.build_dataset`'s iterable path again and again under
  new episode ids until the images reach the size. The content repeats: this
  measures memory, not learning.
- the epoch (a fresh child process): :func:`~opere_rl.data.load_dataset`,
  then :func:`~opere_rl.training.train_offline` of ``MCValueLoss`` on the
  N=2 min-ensemble (two MobileNetV3-Small encoders per member, random init)
  over every row: one epoch of batches of ``--batch-size`` (32, Adam, lr
  1e-3: the recipe's settings; 1 torch thread) and the precise-BatchNorm pass
  that ends it, in batches of ``--precise-bn-batch-size`` (128).
  ``--through-mapping`` gathers the batches with plain ``data[index]`` (how
  ``train_offline`` read memmap data before :func:`~opere_rl.data.gather_rows`),
  for comparison: its RSS grows with the dataset (0.5 GB: peak 2.26 GB).

Where the training process's memory goes at 128 px (measured; none of it
depends on the dataset's size): importing torch, torchrl and opere_rl and
opening the dataset ~0.8 GB; the activations of a batch of 32 kept for
backward bring the peak to ~1.7 GB, the precise-BN pass to ~1.8 GB (~1.9 GB
with the library's default batch of 256). 224 px is not the default: a batch
of 32 alone peaks at 3.1 GB. The defaults (4 GB at 128 px: 20,400 steps)
took 592 s on this project's 2-core CPU: build 27 s, epoch 392 s (52
samples/s), precise BN 163 s; peak RSS 1.76 GB. The dataset lives in a temporary folder (under ``--work``, default
the system's temporary folder), removed at the end; it needs about twice its
size free while building.

Prints a summary and writes JSON (``--out``): dataset size and steps, the
training process's peak RSS, the limit and whether it passed, samples/s, the
share of the epoch spent reading batches (the most a prefetching reader could
hide: 0.5 % here, with the dataset in the page cache), the build and epoch
times and the machine.

    python benchmarks/bench_outofcore.py [--size-gb 4.0] [--image-size 128] [--quick] [--out F.json] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from opere_rl import keys  # noqa: E402
from opere_rl.data import build_dataset, load_dataset, read_meta  # noqa: E402
from opere_rl.envs import ExplorationEnv  # noqa: E402
from opere_rl.envs.policies import BehaviourPolicy  # noqa: E402
from opere_rl.envs.rollout import candidate_policy, run_episode  # noqa: E402
from opere_rl.envs.simulate import episode_seed  # noqa: E402
from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue, set_output_scale  # noqa: E402
from opere_rl.objectives import MCValueLoss  # noqa: E402
from opere_rl.training import OfflineTraining, train_offline  # noqa: E402

from machine import describe_machine, write_json  # noqa: E402

GB = 10**9
IMAGE_KEYS = (keys.PIXELS, keys.MAP_IMAGE)


def memory() -> dict[str, int]:
    """This process's VmHWM (peak RSS), VmRSS, RssAnon, RssFile and RssShmem, in bytes (/proc/self/status)."""
    fields = {}
    with open("/proc/self/status") as status:
        for line in status:
            name, _, value = line.partition(":")
            if name in ("VmHWM", "VmRSS", "RssAnon", "RssFile", "RssShmem"):
                fields[name] = int(value.split()[0]) * 1024
    return fields


def in_child(function: Callable[..., dict], *args: Any) -> dict:
    """``function(*args)`` in a fresh (spawned) process: its memory is its own, none of this one's."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(function, *args).result()


def image_bytes_per_step(episode: TensorDictBase) -> int:
    """Bytes of the image leaves (``pixels``, ``map_image``, at s and under ``next``) of one step."""
    return sum(
        leaf[0].numel() * leaf.element_size()
        for key, leaf in episode.items(include_nested=True, leaves_only=True)
        if (key if isinstance(key, str) else key[-1]) in IMAGE_KEYS
    )


def repeated(episodes: list[TensorDictBase], min_steps: int) -> Iterator[TensorDictBase]:
    """The ``episodes`` in turn, each copy under a new episode id, until ``min_steps`` steps are out."""
    steps = copies = 0
    while steps < min_steps:
        for episode in episodes:
            copy = episode.clone()
            copy.set(keys.EPISODE, torch.full_like(episode.get(keys.EPISODE), copies))
            yield copy
            steps, copies = steps + episode.shape[0], copies + 1
            if steps >= min_steps:
                return


def build(path: str, size_gb: float, image_size: int, episodes: int, episode_steps: int, seed: int, threads: int) -> dict:
    """Simulate the episodes, write the dataset at ``path``; its size, step counts, times and this process's peak RSS."""
    torch.set_num_threads(threads)
    started = time.perf_counter()
    env = ExplorationEnv("corridor", camera_size=image_size, map_size=image_size, max_steps=episode_steps)
    policy = BehaviourPolicy(seed)
    real = []
    for index in range(episodes):
        policy.reset(index)
        real.append(run_episode(env, candidate_policy(policy), seed=episode_seed(seed, index), episode=index))
    simulated = time.perf_counter()
    per_step = image_bytes_per_step(real[0])
    build_dataset(repeated(real, math.ceil(size_gb * GB / per_step)), path)
    built = time.perf_counter()
    meta = read_meta(path)
    image_files = [e for e in meta["keys"] if e["key"][-1] in IMAGE_KEYS]
    return {
        "simulated_episodes": episodes,
        "simulated_steps": sum(e.shape[0] for e in real),
        "steps": meta["num_steps"],
        "episodes": meta["num_episodes"],
        "image_bytes_per_step": per_step,
        "image_files": {"/".join(e["key"]): e["bytes"] for e in image_files},
        "image_bytes": sum(e["bytes"] for e in image_files),
        "dataset_bytes": sum(e["bytes"] for e in meta["keys"]),
        "simulate_seconds": simulated - started,
        "build_seconds": built - simulated,
        "build_process_peak_rss_bytes": memory()["VmHWM"],
    }


def train_epoch(path: str, training: OfflineTraining, seed: int, threads: int, through_mapping: bool, progress: bool) -> dict:
    """``training`` (one epoch) of the N=2 min-ensemble on the dataset at ``path``, read whole;
    times, loss and this process's memory."""
    import opere_rl.training

    torch.set_num_threads(threads)
    read = (lambda data, index: data[index]) if through_mapping else opere_rl.training.gather_rows
    gathering = [0.0]  # seconds spent reading batches: the most a prefetching reader could hide

    def timed_read(data: TensorDictBase, index: torch.Tensor) -> TensorDictBase:
        start = time.perf_counter()
        try:
            return read(data, index)
        finally:
            gathering[0] += time.perf_counter() - start

    opere_rl.training.gather_rows = timed_read
    at_start = memory()
    data = load_dataset(path).storage[:]
    returns = data.get(keys.MC_RETURN)[:].double()
    value = MinEnsembleValue(DualEncoderValueNet(), num_members=2, seed=seed)
    set_output_scale(value, float(returns.mean()), max(float(returns.std()), 1e-3))
    at_open = memory()
    marks: dict[str, Any] = {}

    def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
        marks.update(time=time.perf_counter(), memory=memory(), metrics=metrics, gathering=gathering[0])

    started = time.perf_counter()
    train_offline(MCValueLoss(value), data, training, seed=seed, on_epoch=on_epoch, progress=progress, desc="epoch")
    ended = time.perf_counter()
    steps = data.shape[0]
    return {
        "steps": steps,
        "epoch_seconds": marks["time"] - started,
        "samples_per_s": steps / (marks["time"] - started),
        "batch_read_seconds": marks["gathering"],
        "batch_read_share_of_epoch": marks["gathering"] / (marks["time"] - started),
        "precise_bn_seconds": ended - marks["time"],
        "precise_bn_samples_per_s": steps / (ended - marks["time"]),
        "loss": marks["metrics"],
        "memory_at_start": at_start,
        "memory_after_open": at_open,
        "memory_at_epoch_end": marks["memory"],
        "memory_at_end": memory(),
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-gb", type=float, help="images in the dataset, GB (10^9 bytes; default 4.0, --quick 0.1)")
    parser.add_argument("--image-size", type=int, default=128, help="camera and map image side, px (default 128)")
    parser.add_argument("--episodes", type=int, help="real episodes simulated (default 4, --quick 2)")
    parser.add_argument("--episode-steps", type=int, default=100, help="steps per simulated episode at most (default 100)")
    parser.add_argument("--batch-size", type=int, default=32, help="training batch size (default 32)")
    parser.add_argument("--precise-bn-batch-size", type=int, default=128, help="precise-BatchNorm batch size (default 128)")
    parser.add_argument("--rss-limit-gb", type=float, default=2.0, help="the training process's peak RSS must stay under this (default 2.0)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--through-mapping", action="store_true", help="gather batches with data[index] (the old path), for comparison")
    parser.add_argument("--work", type=Path, help="folder for the temporary dataset (default: the system's temporary folder)")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 0.1 GB, 2 episodes (well under a minute)")
    parser.add_argument("--out", type=Path, help="write the JSON results here")
    args = parser.parse_args(argv)
    size_gb = args.size_gb if args.size_gb is not None else (0.1 if args.quick else 4.0)
    episodes = args.episodes if args.episodes is not None else (2 if args.quick else 4)
    training = OfflineTraining(epochs=1, batch_size=args.batch_size, lr=1e-3, precise_bn_batch_size=args.precise_bn_batch_size)

    result: dict[str, Any] = {"machine": describe_machine(), "quick": args.quick}
    started = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="bench_outofcore_", dir=args.work) as work:
        free = shutil.disk_usage(work).free
        if free < 2.2 * size_gb * GB:
            raise SystemExit(f"need about {2.2 * size_gb:.1f} GB free in {work} to build the dataset, have {free / GB:.1f} GB")
        path = str(Path(work) / "dataset")
        print(f"building {size_gb} GB of {args.image_size} px images ...", file=sys.stderr, flush=True)
        built = in_child(build, path, size_gb, args.image_size, episodes, args.episode_steps, args.seed, args.threads)
        print(f"built {built['image_bytes'] / GB:.2f} GB, {built['steps']} steps; training one epoch ...", file=sys.stderr, flush=True)
        trained = in_child(train_epoch, path, training, args.seed, args.threads, args.through_mapping, sys.stderr.isatty())
    peak = trained["memory_at_end"]["VmHWM"]
    passed = peak < args.rss_limit_gb * GB and built["image_bytes"] >= size_gb * GB
    result.update(
        {
            "gb": "10^9 bytes",
            "content": (
                f"{built['simulated_episodes']} simulated episodes ({built['simulated_steps']} real steps, corridor world, "
                "BehaviourPolicy) repeated under new episode ids: the content repeats (this measures memory, not learning)"
            ),
            "image_size": args.image_size,
            "size_gb_asked": size_gb,
            "dataset_gb": built["image_bytes"] / GB,
            "dataset_total_gb": built["dataset_bytes"] / GB,
            "steps": built["steps"],
            "read": "data[index] through the mapping" if args.through_mapping else "gather_rows (pread)",
            "peak_rss_gb": peak / GB,
            "rss_limit_gb": args.rss_limit_gb,
            "passed": passed,
            "dataset_over_peak_rss": built["image_bytes"] / peak,
            "samples_per_s": trained["samples_per_s"],
            "batch_read_share_of_epoch": trained["batch_read_share_of_epoch"],  # what prefetching could hide
            "build_seconds": built["simulate_seconds"] + built["build_seconds"],
            "epoch_seconds": trained["epoch_seconds"],
            "precise_bn_seconds": trained["precise_bn_seconds"],
            "training": {"epochs": training.epochs, "batch_size": training.batch_size, "lr": training.lr,
                         "precise_bn_batch_size": training.precise_bn_batch_size, "members": 2, "threads": args.threads},
            "build": built,
            "train_process": trained,
        }
    )
    result["machine"]["load_average_1min_at_end"] = os.getloadavg()[0]
    result["seconds"] = time.perf_counter() - started
    print(
        f"dataset {result['dataset_gb']:.2f} GB of images ({result['steps']} steps, {args.image_size} px); "
        f"training peak RSS {result['peak_rss_gb']:.2f} GB (limit {args.rss_limit_gb} GB: {'passed' if passed else 'FAILED'}); "
        f"{result['samples_per_s']:.1f} samples/s; build {result['build_seconds']:.0f} s, epoch {result['epoch_seconds']:.0f} s "
        f"+ precise BN {result['precise_bn_seconds']:.0f} s; total {result['seconds']:.0f} s"
    )
    print(json.dumps(result, indent=2))
    write_json(result, args.out)
    return result


if __name__ == "__main__":
    main()
