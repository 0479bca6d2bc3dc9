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

``kth`` in ``envs`` stands for real buildings: the floor plans of ``plans``, left out in turn
(``plans.folds`` groups, every plan held out once). The predictors are fitted on behaviour episodes from
n start poses in each of the other plans, for each n of ``plans.subsets``, and tested on
``plans.test_starts`` target-policy episodes in each held-out plan. Its gain is the mean over held-out
plans, with an interval that resamples the plans and then their episodes. It is skipped, with a
line saying so, where the plans are absent.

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
from opere_rl.argtypes import is_integer
from opere_rl.atomic import write_results
from opere_rl.envs import BehaviourPolicy, TargetPolicy
from opere_rl.envs.simulate import WorldEpisode, episode_seed, simulate_in_worlds
from opere_rl.envs.splits import WORLDS_PER_RUN, check_env_names
from opere_rl.errors import OpereError, run_command
from opere_rl.metrics import bootstrap_interval, gain_over_baseline as gain
from opere_rl.plotting import signal_figure
from opere_rl.predictors import (
    COVERAGE_ONLY, MAP_STATISTICS, TIME_ONLY, CoverageOnlyPredictor, MapStatisticsPredictor, TimeOnlyPredictor,
)
from shared_data import floor_plan_folder

#: The name in ``envs`` that stands for the real floor plans of ``plans``.
PLANS = "kth"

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
    return simulate(cfg, env_name, train), simulate(cfg, env_name, test)


def simulate(cfg: DictConfig, env_name: str, episodes: list[WorldEpisode]) -> list:
    """The trajectories of ``episodes`` in worlds of ``env_name`` (a generator's name or a floor plan's file)."""
    return simulate_in_worlds(env_name, episodes, env_kwargs=dict(cfg.env), gamma=cfg.gamma, keep=KEEP,
                              processes=cfg.processes, progress=cfg.progress)


def plan_files(cfg: DictConfig) -> list[Path] | None:
    """The occupancy grids of ``plans.names`` under ``plans.folder``, or None where any is absent."""
    files = [floor_plan_folder(cfg.plans.folder) / str(name) / "occ_map.npy" for name in cfg.plans.names]
    return files if all(f.is_file() for f in files) else None


def plan_episodes(cfg: DictConfig, files: list[Path]) -> list[tuple[list, list]]:
    """Per floor plan, its behaviour trajectories (one from each of ``max(plans.subsets)`` start poses) and its
    target-policy test trajectories (``plans.test_starts`` other start poses). A start pose is drawn from a
    world seed of run ``cfg.seed``'s block: training starts from its start, test starts from its end."""
    block, starts = WORLDS_PER_RUN * cfg.seed, max(cfg.plans.subsets)
    out = []
    for p, path in enumerate(files):
        train = []
        for i in range(starts):
            policy = BehaviourPolicy(cfg.seed * 100_000 + p * 1_000 + i)
            policy.reset(0)
            train.append(WorldEpisode(block + i, policy, episode_seed(cfg.seed, p * 1_000 + i)))
        test = [WorldEpisode(block + WORLDS_PER_RUN - 1 - j, TargetPolicy(), episode_seed(cfg.seed + 1, p * 1_000 + j))
                for j in range(cfg.plans.test_starts)]
        out.append((simulate(cfg, str(path), train), simulate(cfg, str(path), test)))
    return out


def predictors(folds: int) -> dict:
    return {
        TIME_ONLY: lambda: TimeOnlyPredictor(),
        COVERAGE_ONLY: lambda: CoverageOnlyPredictor(folds=folds),
        MAP_STATISTICS: lambda: MapStatisticsPredictor(folds=folds),
    }


def squared_errors(cfg: DictConfig, train: list, test: list) -> tuple[dict[str, list[torch.Tensor]], dict[str, float | None]]:
    """Each predictor fitted on the ``train`` trajectories: its squared errors on each ``test`` trajectory
    against the MC return, and its fitted ridge strength (None for Time-only)."""
    test_data = torch.cat(test)
    truth = test_data.get(keys.MC_RETURN)[:, 0].double()
    fitted = {name: make().fit(torch.cat(train)) for name, make in predictors(cfg.folds).items()}
    errors = {name: list(((p.predict(test_data) - truth) ** 2).split([len(e) for e in test])) for name, p in fitted.items()}
    return errors, {name: getattr(p, "alpha", None) for name, p in fitted.items()}


def gain_units(groups: list[dict[str, list[torch.Tensor]]], name: str) -> list[list[tuple[float, float]]]:
    """Per group (the squared errors per test episode by predictor: all test worlds as one group, or a
    held-out floor plan each), per episode: (``name``'s, Time-only's) summed squared errors, what :func:`~opere_rl.metrics.gain_over_baseline` reads."""
    return [[(float(e.sum()), float(b.sum())) for e, b in zip(group[name], group[TIME_ONLY])] for group in groups]


def entry(cfg: DictConfig, groups: list[dict[str, list[torch.Tensor]]], name: str) -> dict:
    """One predictor's MSE over every test row and its gain over Time-only: the mean over ``groups``
    (:func:`gain_units`) of the gain on that group's episodes, with its 95 % bootstrap interval (groups, then episodes)."""
    units = gain_units(groups, name)
    gains = [g for g in map(gain, units) if g is not None]  # None: Time-only exact on a group
    return {"mse": float(torch.cat([e for group in groups for e in group[name]]).mean()),
            "gain": sum(gains) / len(gains) if gains else None,
            "ci": bootstrap_interval(units, gain, resamples=cfg.n_bootstrap, seed=cfg.seed)}


def scores(cfg: DictConfig, train: list, test: list) -> dict[str, dict]:
    """Per predictor and training subset (the first n training worlds): test MSE, gain over Time-only and
    its interval, and the fitted ridge strength."""
    out: dict[str, dict] = {name: {} for name in predictors(cfg.folds)}
    for n in cfg.subsets:
        errors, alphas = squared_errors(cfg, train[:n], test)
        for name in out:
            out[name][n] = {**entry(cfg, [errors], name), "alpha": alphas[name]}
    return out


def plan_scores(cfg: DictConfig, per_plan: list[tuple[list, list]]) -> dict[str, dict]:
    """Leave-plans-out: per predictor and n of ``plans.subsets``, fitted (once per fold) on the first n
    behaviour trajectories of every plan outside the fold and tested on the fold's plans; the gain is the
    mean over held-out plans, with each plan's gain (``per_plan``, in ``plans.names`` order) and each fold's
    ridge strength."""
    folds = [list(range(f, len(per_plan), cfg.plans.folds)) for f in range(cfg.plans.folds)]
    out: dict[str, dict] = {name: {} for name in predictors(cfg.folds)}
    for n in cfg.plans.subsets:
        by_plan, alphas = {}, {name: [] for name in out}
        for held in folds:
            train = [t for p, (trajectories, _) in enumerate(per_plan) if p not in held for t in trajectories[:n]]
            for p in held:
                by_plan[p], fold_alphas = squared_errors(cfg, train, per_plan[p][1])
            for name in out:
                alphas[name].append(fold_alphas[name])
        groups = [by_plan[p] for p in range(len(per_plan))]
        for name in out:
            per_plan_gain = [gain(units) for units in gain_units(groups, name)]
            out[name][n] = {**entry(cfg, groups, name), "per_plan": per_plan_gain, "alpha": alphas[name]}
    return out


def verdict(entry: dict) -> str:
    """"gains" / "loses" where the interval excludes 0, else "cannot tell"."""
    if entry["ci"] is None:
        return "cannot tell"
    low, high = entry["ci"]
    return "gains" if low > 0 else "loses" if high < 0 else "cannot tell"


def cell(entry: dict) -> str:
    if entry["gain"] is None:
        return "n/a (Time-only exact)"
    interval = "" if entry["ci"] is None else f" [{100 * entry['ci'][0]:+.1f}, {100 * entry['ci'][1]:+.1f}]"
    return f"{100 * entry['gain']:+.1f} %{interval} ({verdict(entry)})"


def check_config(cfg: DictConfig) -> None:
    check_env_names([name for name in cfg.envs if name != PLANS])
    if PLANS in cfg.envs:
        plans = cfg.plans
        if not 2 <= plans.folds <= len(plans.names):
            raise OpereError(f"plans.folds must be in [2, {len(plans.names)} plans], got {plans.folds}", "plans.folds")
        if not plans.subsets or not all(is_integer(n) and n >= 1 for n in (*plans.subsets, plans.test_starts)):
            raise OpereError(f"plans.subsets (start poses per training plan) and plans.test_starts must be integers >= 1, "
                             f"got {list(plans.subsets)} and {plans.test_starts}", "plans.subsets")
        if max(plans.subsets) + plans.test_starts > WORLDS_PER_RUN:
            raise OpereError(f"plans.subsets and plans.test_starts must fit in one run's {WORLDS_PER_RUN} world seeds", "plans.subsets")
    if not cfg.subsets or not all(is_integer(n) and 2 <= n <= cfg.train_worlds for n in cfg.subsets):
        raise OpereError(f"subsets must be training-world counts in [2, train_worlds={cfg.train_worlds}], got {list(cfg.subsets)}", "subsets")
    counts = (cfg.train_worlds, cfg.test_worlds, cfg.test_episodes, cfg.processes, cfg.folds, cfg.n_bootstrap)
    if not all(is_integer(n) for n in counts) or min(cfg.test_worlds, cfg.test_episodes, cfg.processes) < 1 or cfg.folds < 2 \
            or cfg.n_bootstrap < 10:
        raise OpereError("need integers: test_worlds, test_episodes, processes >= 1, folds >= 2 and n_bootstrap >= 10", "config")
    if cfg.train_worlds + cfg.test_worlds > WORLDS_PER_RUN:
        raise OpereError(f"train_worlds + test_worlds must fit in one run's {WORLDS_PER_RUN} world seeds", "train_worlds")


def table_rows(env_name: str, by_predictor: dict[str, dict]) -> list[str]:
    """The markdown rows of one environment: each predictor's MSE (fewest → most training data) and gains, then Time-only's MSEs."""
    rows = []
    for name, by_subset in by_predictor.items():
        if name != TIME_ONLY:
            rows.append(f"| {env_name} | {name} | {by_subset[min(by_subset)]['mse']:.1f} → {by_subset[max(by_subset)]['mse']:.1f} | "
                        + " | ".join(cell(e) for e in by_subset.values()) + " |")
    return rows + [f"| {env_name} | Time-only MSE | | " + " | ".join(f"{e['mse']:.1f}" for e in by_predictor[TIME_ONLY].values()) + " |"]


def run(cfg: DictConfig) -> None:
    check_config(cfg)
    out, t0 = Path(cfg.output_dir), time.perf_counter()
    results, rows, plan_rows, skipped = {}, [], [], {}
    for env_name in cfg.envs:
        if env_name != PLANS:
            results[env_name] = scores(cfg, *episodes(cfg, env_name))
            rows += table_rows(env_name, results[env_name])
            continue
        files = plan_files(cfg)
        if files is None:
            skipped[PLANS] = f"no floor plans {list(cfg.plans.names)} under {floor_plan_folder(cfg.plans.folder)}"
            print(f"value_signal: {PLANS} skipped: {skipped[PLANS]}", file=sys.stderr)
            continue
        results[PLANS] = plan_scores(cfg, plan_episodes(cfg, files))
        plan_rows = table_rows(PLANS, results[PLANS])
    n_test = cfg.test_worlds * cfg.test_episodes
    plans, lines = cfg.plans, []
    if rows:
        lines += [
            f"# What the observations explain beyond time ({n_test} target-policy test episodes in {cfg.test_worlds} worlds; "
            f"one behaviour episode per training world)",
            "",
            "Gain over Time-only: 1 − MSE / MSE(Time-only) against the test episodes' MC returns [95 % bootstrap interval over test episodes].",
            "",
            "| env | predictor | MSE (fewest → most worlds) | " + " | ".join(f"{n} training worlds" for n in cfg.subsets) + " |",
            "|---|---|---|" + "---|" * len(cfg.subsets),
            *rows,
            "",
        ]
    if plan_rows:
        lines += [
            f"# Real floor plans, leave-plans-out ({len(plans.names)} plans in {plans.folds} folds, each held out once; "
            f"{plans.test_starts} target-policy test episodes per plan)",
            "",
            "Gain over Time-only, the mean over held-out plans [95 % bootstrap interval: plans, then their episodes]; "
            "fitted on behaviour episodes from n start poses in each plan outside the fold.",
            "",
            "| env | predictor | MSE (fewest → most starts) | " + " | ".join(f"{n} starts per plan" for n in plans.subsets) + " |",
            "|---|---|---|" + "---|" * len(plans.subsets),
            *plan_rows,
            "",
        ]
    text = "\n".join(lines or [f"# Nothing measured: {skipped}", ""])
    print(text)
    gains = {env: {m: v for m, v in r.items() if m != TIME_ONLY} for env, r in results.items()}
    xlabels = {PLANS: "start poses per training plan"}
    figure = signal_figure(gains, out / "figures" / "value_signal.png", xlabels) if gains else None
    seconds = time.perf_counter() - t0
    write_results(out, {"config": OmegaConf.to_container(cfg, resolve=True), "signal": results, "skipped": skipped,
                        "seconds": seconds}, text)
    print(f"done in {seconds:.0f} s; results in {out}" + (f" (figure {figure.name})" if figure else ""))


@hydra.main(config_path=".", config_name="value_signal", version_base=None)
def main(cfg: DictConfig) -> None:
    status = run_command("value_signal", lambda: run(cfg))
    if status:
        sys.exit(status)


if __name__ == "__main__":
    main()
