"""How much of the return beyond time the robot's observations explain: `python recipes/value_signal.py [key=value ...]`.

``value_headroom`` puts a ceiling on any value: the error of V(s), the value of the simulator's whole state,
which knows the rooms and objects the robot has not seen yet. This recipe measures what the observations give
without a learned encoder, and how that grows with the number of training worlds. Per environment:

- one behaviour-policy episode in each of ``train_worlds`` training worlds, and ``test_episodes``
  target-policy episodes in each of ``test_worlds`` other worlds (:func:`opere_rl.envs.simulate.simulate_in_worlds`);
- Time-only, Coverage-only and Map-statistics (:mod:`opere_rl.predictors`: the map image's class shares and
  its frontier and unknown in three rings, added to Coverage-only's regression) fitted on the first n
  training worlds, for each n of ``subsets``;
- each one's squared error against the test episodes' MC returns, and its gain over Time-only,
  1 − MSE / MSE(Time-only), with a 95 % bootstrap interval over test episodes (the same resamples for both).

A gain whose interval holds 0 is "cannot tell". Writes ``results.json``, ``results.md`` and
``figures/value_signal.png`` to ``output_dir``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from opere_rl import keys
from opere_rl.atomic import write_results
from opere_rl.envs import BehaviourPolicy, TargetPolicy
from opere_rl.envs.simulate import WorldEpisode, episode_seed, simulate_in_worlds
from opere_rl.envs.splits import WORLDS_PER_RUN, check_env_names
from opere_rl.errors import OpereError, run_command
from opere_rl.metrics import bootstrap_interval
from opere_rl.plotting import signal_figure
from opere_rl.predictors import (
    COVERAGE_ONLY, MAP_STATISTICS, TIME_ONLY, CoverageOnlyPredictor, MapStatisticsPredictor, TimeOnlyPredictor,
)

#: What the predictors read; the rest of each trajectory (camera images above all) is dropped.
KEEP = (keys.STEP, keys.EPISODE, keys.COVERAGE, keys.CANDIDATES, keys.CANDIDATE_MASK, keys.MAP_IMAGE, keys.MC_RETURN)


def worlds(cfg: DictConfig) -> tuple[list[int], list[int]]:
    """Training and test world seeds: run ``cfg.seed``'s block of :data:`WORLDS_PER_RUN` seeds, training
    worlds from its start and test worlds from its end."""
    block = WORLDS_PER_RUN * cfg.seed
    return [block + i for i in range(cfg.train_worlds)], [block + WORLDS_PER_RUN - 1 - j for j in range(cfg.test_worlds)]


def episodes(cfg: DictConfig, env_name: str) -> tuple[list, list]:
    """The training (behaviour policy) and test (target policy) trajectories of one environment."""
    train_worlds, test_worlds = worlds(cfg)
    train = []
    for i, world in enumerate(train_worlds):
        policy = BehaviourPolicy(cfg.seed * 100_000 + i)
        policy.reset(0)
        train.append(WorldEpisode(world, policy, episode_seed(cfg.seed, i)))
    test = [WorldEpisode(world, TargetPolicy(), episode_seed(cfg.seed + 1, j * cfg.test_episodes + k))
            for j, world in enumerate(test_worlds) for k in range(cfg.test_episodes)]
    common = dict(env_kwargs=dict(cfg.env), gamma=cfg.gamma, keep=KEEP, processes=cfg.processes, progress=cfg.progress)
    return simulate_in_worlds(env_name, train, **common), simulate_in_worlds(env_name, test, **common)


def predictors(folds: int) -> dict:
    return {
        TIME_ONLY: lambda: TimeOnlyPredictor(),
        COVERAGE_ONLY: lambda: CoverageOnlyPredictor(folds=folds),
        MAP_STATISTICS: lambda: MapStatisticsPredictor(folds=folds),
    }


def gain(units: list) -> float | None:
    """1 − Σ squared error / Σ Time-only's squared error over the units (episodes: (method's, Time-only's) sums)."""
    base = sum(u[1] for u in units)
    return None if base <= 0 else 1.0 - sum(u[0] for u in units) / base


def scores(cfg: DictConfig, train: list, test: list) -> dict[str, dict]:
    """Per predictor and training subset: test MSE, gain over Time-only and its interval, and the fitted ridge strength."""
    test_data = torch.cat(test)
    truth = test_data.get(keys.MC_RETURN)[:, 0].double()
    lengths = [len(e) for e in test]
    out: dict[str, dict] = {name: {} for name in predictors(cfg.folds)}
    for n in cfg.subsets:
        fitted = {name: make().fit(torch.cat(train[:n])) for name, make in predictors(cfg.folds).items()}
        errors = {name: ((p.predict(test_data) - truth) ** 2).split(lengths) for name, p in fitted.items()}
        base = [float(e.sum()) for e in errors[TIME_ONLY]]
        for name, per_episode in errors.items():
            units = [(float(e.sum()), b) for e, b in zip(per_episode, base)]
            interval = bootstrap_interval([units], gain, resamples=cfg.n_bootstrap, seed=cfg.seed)
            out[name][n] = {"mse": float(torch.cat(list(per_episode)).mean()), "gain": gain(units), "ci": interval,
                            "alpha": getattr(fitted[name], "alpha", None)}
    return out


def verdict(entry: dict) -> str:
    """"gains" / "loses" where the interval excludes 0, else "cannot tell"."""
    if entry["ci"] is None:
        return "cannot tell"
    low, high = entry["ci"]
    return "gains" if low > 0 else "loses" if high < 0 else "cannot tell"


def cell(entry: dict) -> str:
    interval = "" if entry["ci"] is None else f" [{100 * entry['ci'][0]:+.1f}, {100 * entry['ci'][1]:+.1f}]"
    return f"{100 * entry['gain']:+.1f} %{interval} ({verdict(entry)})"


def check_config(cfg: DictConfig) -> None:
    check_env_names(cfg.envs)
    if min(cfg.subsets, default=0) < 2 or max(cfg.subsets) > cfg.train_worlds:
        raise OpereError(f"subsets must be training-world counts in [2, train_worlds={cfg.train_worlds}], got {list(cfg.subsets)}", "subsets")
    if cfg.test_worlds < 1 or cfg.test_episodes < 1 or cfg.processes < 1 or cfg.folds < 2 or cfg.n_bootstrap < 10:
        raise OpereError("need test_worlds, test_episodes, processes >= 1, folds >= 2 and n_bootstrap >= 10", "config")
    if cfg.train_worlds + cfg.test_worlds > WORLDS_PER_RUN:
        raise OpereError(f"train_worlds + test_worlds must fit in one run's {WORLDS_PER_RUN} world seeds", "train_worlds")


def run(cfg: DictConfig) -> None:
    check_config(cfg)
    out, t0 = Path(cfg.output_dir), time.perf_counter()
    results, rows = {}, []
    for env_name in cfg.envs:
        train, test = episodes(cfg, env_name)
        results[env_name] = scores(cfg, train, test)
        for name, by_subset in results[env_name].items():
            if name == TIME_ONLY:
                continue
            cells = [cell(e) for e in by_subset.values()]
            rows.append(f"| {env_name} | {name} | {by_subset[min(by_subset)]['mse']:.1f} → {by_subset[max(by_subset)]['mse']:.1f} | "
                        + " | ".join(cells) + " |")
        rows.append(f"| {env_name} | Time-only MSE | | " + " | ".join(f"{e['mse']:.1f}" for e in results[env_name][TIME_ONLY].values()) + " |")
    n_test = cfg.test_worlds * cfg.test_episodes
    text = "\n".join([
        f"# What the observations explain beyond time ({n_test} target-policy test episodes in {cfg.test_worlds} worlds; "
        f"one behaviour episode per training world)",
        "",
        "Gain over Time-only: 1 − MSE / MSE(Time-only) against the test episodes' MC returns [95 % bootstrap interval over test episodes].",
        "",
        "| env | predictor | MSE (fewest → most worlds) | " + " | ".join(f"{n} training worlds" for n in cfg.subsets) + " |",
        "|---|---|---|" + "---|" * len(cfg.subsets),
        *rows,
        "",
    ])
    print(text)
    figure = signal_figure({env: {m: v for m, v in r.items() if m != TIME_ONLY} for env, r in results.items()}, out / "figures" / "value_signal.png")
    seconds = time.perf_counter() - t0
    write_results(out, {"config": OmegaConf.to_container(cfg, resolve=True), "signal": results, "seconds": seconds}, text)
    print(f"done in {seconds:.0f} s; results in {out} (figure {figure.name})")


@hydra.main(config_path=".", config_name="value_signal", version_base=None)
def main(cfg: DictConfig) -> None:
    status = run_command("value_signal", lambda: run(cfg))
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
