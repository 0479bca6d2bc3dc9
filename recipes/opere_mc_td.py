"""OPERE end to end (Hu et al., RA-L 2023) on the four procedural worlds: `python recipes/opere_mc_td.py`.

Per environment and seed: simulate behaviour-policy (training) and
target-policy (test) episodes through MCAP logs into datasets; train the
min-ensemble offline on MC returns; stream each test episode through the
online TD(0) adapter; train the IS, FQE and DICE baselines on the same data
with the same encoders and budget; score decision regret at branching points
and coverage in closed loop. Writes results.json, results.md, figures/, logs/
(CSV) and checkpoints under ``output_dir``; a re-run with the same
``output_dir`` resumes at the first unfinished stage.
"""

from __future__ import annotations

import functools
import logging
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import hydra
import torch
import torch.distributed as dist
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

import numpy as np
from opere_mc_td_utils import (
    CHECKPOINTS, RunFolder, budget, check_train_config, datasets, decision_points,
    ensemble_predictions, epoch_logger, exploration_fraction, make_adapter, make_models, make_scorers, online_predictions,
    online_settings, q_state_values, rank, regret_picks, run_layout, save_atomic, stage_seed,
    target_scale, train_dice, train_fqe, train_is, train_mc,
)
from opere_mc_td_report import BASELINES, PLANNERS, aggregate, figures, write_report
from opere_rl import keys
from opere_rl.argtypes import is_integer, is_number
from opere_rl.data import episodes_of
from opere_rl.envs import ExplorationEnv, TargetPolicy, ground_truth_values
from opere_rl.envs.rollout import replay_states
from opere_rl.envs.simulate import episode_seed
from opere_rl.envs.splits import check_env_names
from opere_rl.evaluation import RunLayout, closed_loop_mission
from opere_rl.envs.value_planning import value_scorer
from opere_rl.errors import OpereError, run_command
from opere_rl.metrics import nrmse
from opere_rl.online import OnlineTDAdapter, pick_online_setting
from opere_rl.predictors import fit_baselines
from opere_rl.training import resolve_device, torch_threads


def start_distributed(cfg: DictConfig) -> None:
    """Under ``torchrun`` (``WORLD_SIZE`` > 1): join a gloo process group (the recipe trains on CPU) and
    take rank 0's output folder; the offline training then runs data-parallel (DDP) over the ranks
    while rank 0 alone simulates, predicts, evaluates and writes."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return
    dist.init_process_group("gloo")
    shared = [cfg.output_dir]
    dist.broadcast_object_list(shared, src=0)
    cfg.output_dir, cfg.workers = shared[0], 1
    if rank() > 0:
        cfg.progress = False


# ---- the stages of one (environment, seed) run ---------------------------------------------------
def train_models(cfg: DictConfig, folder: RunFolder, layout: RunLayout, train, validation, device: torch.device,
                 logger: CSVLogger) -> dict:
    """Every model by name, fitted on ``train`` (or loaded from its checkpoint): Ours and the single network on
    MC returns, IS, FQE and DICE (finite-horizon over ``layout.horizon``), each with the same budget and its epoch
    chosen on ``validation`` (early stopping, epoch 0 included: each curve saved before its checkpoint), and the
    image-free baselines (Pose too at a site)."""
    training, b = budget(cfg.train), cfg.baselines
    seed = stage_seed(folder.env_name, folder.seed, "models")
    curves = folder.validation_curves()  # an interrupted run's
    log = functools.partial(epoch_logger, logger, folder.env_name, folder.seed)

    def chosen(name: str, fit):
        """``fit(module) -> validation curve``, its curve saved before the module's checkpoint (so that a resumed
        run that loads the checkpoint finds it)."""
        def fitted(module):
            curves[name] = fit(module)
            if rank() == 0:
                save_atomic(curves, folder.curves_path)
        return fitted

    patience = cfg.train.patience
    fits = {
        "Ours": chosen("Ours", lambda value: train_mc(value, train, training, seed, log("Ours"), "Ours (MC)", validation,
                                                      patience, cfg.progress)),
        "single network": chosen("single network", lambda value: train_mc(
            value, train, training, seed, log("single network"), "single network (MC)", validation, patience, cfg.progress)),
        "IS": chosen("IS", lambda value: train_is(value, train, cfg.model, training, b, seed, log("IS"), cfg.progress,
                                                  validation, patience)),
        "FQE": chosen("FQE", lambda loss: train_fqe(loss, train, training, seed, log("FQE"), cfg.progress, epochs=b.fqe_epochs,
                                                    sweeps=b.fqe_sweeps, validation=validation, patience=patience)),
        "DICE": chosen("DICE", lambda loss: train_dice(loss, train, training, b, seed, log("DICE"), cfg.progress,
                                                       validation, patience)),
    }
    untrained = make_models(cfg.model, b, layout.horizon, seed, target_scale(train.get(keys.MC_RETURN)[:]), device)
    models = {name: folder.fitted(CHECKPOINTS[name], module, fits[name], seed) for name, module in untrained.items()}
    models.update(fit_baselines(train, pose=layout.protocol == "site"))
    return models


def adapter(cfg: DictConfig, value, setting: dict) -> OnlineTDAdapter:
    """The online adapter of ``value`` under ``setting``, with the config's online section and discount."""
    return make_adapter(value, setting, cfg.online, cfg.data.gamma)


def tuning(cfg: DictConfig, models: dict, validation, curves: dict[str, list[float]]) -> dict:
    """The online setting (learning rate × trainable parameters × anchor × λ, :func:`opere_mc_td_utils.online_settings`)
    with the lowest NRMSE on the validation worlds' episodes (adaptation only where it beats none by
    ``online.min_gain`` overall and is no worse on any episode, :func:`~opere_rl.online.pick_online_setting`),
    with each setting's NRMSE (overall and per episode) and mean shift (the
    mean of w/ TD − w/o TD predictions: drift), and the early-stopping epochs of the validation ``curves``."""
    episodes, truth = episodes_of(validation), validation.get(keys.MC_RETURN)[:, 0]
    lengths = [len(e) for e in episodes]
    offline = ensemble_predictions(models["Ours"], validation)["value"]
    scores, per_episode, shifts, settings = {}, {}, {}, online_settings(cfg.online)
    with torch_threads(1):
        for name, setting in settings.items():
            value = online_predictions(adapter(cfg, models["Ours"], setting), episodes, f"validation: online {name}", progress=cfg.progress)["value"]
            scores[name], shifts[name] = nrmse(value, truth), float((value - offline).mean())
            per_episode[name] = [nrmse(v, t) for v, t in zip(value.split(lengths), truth.split(lengths))]
    best = pick_online_setting(scores, cfg.online.min_gain, per_episode)
    return {"online": settings[best], "online_lr": settings[best]["lr"], "validation_nrmse_by_online_setting": scores,
            "validation_nrmse_by_online_setting_and_episode": per_episode,
            "validation_mean_shift_by_online_setting": shifts,
            "epochs": {name: int(np.argmin(c)) for name, c in curves.items() if c}}  # 0: the time baseline alone


def predictions(cfg: DictConfig, models: dict, data, episodes, points, online: dict, stride_m: float) -> dict:
    """V(s_t) of every method on every step of ``data`` (a test set), with the truth and the exploration %,
    and Ours' picks at the decision points (made online, by θ' adapted up to that step)."""
    with torch_threads(1):
        ours = online_predictions(adapter(cfg, models["Ours"], online), episodes, "Ours: online TD(0)", points, stride_m, cfg.progress)
        single = online_predictions(adapter(cfg, models["single network"], online), episodes, "single network: online TD(0)", progress=cfg.progress)
    offline = ensemble_predictions(models["Ours"], data)
    return {
        "truth": data.get(keys.MC_RETURN)[:, 0].clone(),
        "x": torch.cat([exploration_fraction(e) for e in episodes]),
        "episode": data.get(keys.EPISODE)[:].clone(),
        "Ours": ours["value"], "Ours members": ours["members"], "Ours picks": ours["picks"],
        "w/o TD": offline["value"], "w/o TD members": offline["members"],
        "single network": single["value"],
        "IS": ensemble_predictions(models["IS"], data)["value"],
        "FQE": q_state_values(models["FQE"], data),
        "DICE": q_state_values(models["DICE"], data),
        **{name: models[name].predict(data).float() for name in BASELINES if name in models},
    }


def rollout_truth(cfg: DictConfig, env: ExplorationEnv, test, episodes, test_seed: int, target: TargetPolicy) -> dict:
    """Rollout values of the target policy at every ``stride``-th step of the test missions (simulated under
    ``test_seed``; ``ground_truth=rollouts``)."""
    r = cfg.rollouts
    values, steps = [], []
    for index, episode in enumerate(episodes):
        picks = set(range(0, episode.shape[0], r.stride))
        states = replay_states(env, episode_seed(test_seed, index), episode.get(keys.ACTION), picks)
        truth = ground_truth_values(env, [states[t] for t in sorted(states)], target, r.n, cfg.data.gamma,
                                    processes=r.processes, seed=stage_seed("gt", test_seed, index), progress=cfg.progress)
        offset = int(torch.nonzero(test.get(keys.EPISODE)[:] == episode.get(keys.EPISODE)[0])[0])
        steps += [offset + t for t in sorted(states)]
        values += truth.mean.tolist()
    return {"steps": steps, "values": values}


def regret(scorers: dict, points, predictions: dict) -> dict:
    """Each method's picks at the decision points, with the expert's and the logged planner's."""
    picks = {"Frontier": [p["logged"] for p in points], "Ours": predictions["Ours picks"]}
    for method in ("Nearest-frontier", "IS", "FQE", "DICE", *BASELINES):
        if method in scorers:
            picks[method] = regret_picks(points, scorers[method])
    return {"expert": [p["expert"] for p in points], "margin": [p["margin"] for p in points],
            "where": [[p["episode"], p["step"]] for p in points], "picks": picks}


def planner_margins(cfg: DictConfig, models: dict, train) -> dict[str, float]:
    """Each learned planner's hysteresis in its own units: ``closed_loop.hysteresis`` × the std of its
    state values over the training states (IS's and DICE's values are far off the returns' scale, and a
    margin in the returns' units held one planner to nothing and another to everything)."""
    values = {
        "Ours": ensemble_predictions(models["Ours"], train)["value"],
        "IS": ensemble_predictions(models["IS"], train)["value"],
        "FQE": q_state_values(models["FQE"], train),
        "DICE": q_state_values(models["DICE"], train),
    }
    return {method: cfg.closed_loop.hysteresis * float(v.double().std()) for method, v in values.items()}


def closed_loop(cfg: DictConfig, models: dict, scorers: dict, env: ExplorationEnv, online: dict, margins: dict[str, float],
                stride_m: float, seeds: list[int], label: str) -> dict:
    """Coverage over one mission per planner and start seed of ``seeds`` in ``env`` (world ``label``; Ours adapting
    online, from the offline weights at each mission's start), the learned planners with hysteresis ``margins``
    and reconsidering a goal every ``closed_loop.replan_every`` cycles (Frontier and Nearest-frontier keep
    their goal themselves and plan every cycle). Returns ``missions``, one ``{planner: mission}`` per seed."""
    missions = []
    with torch_threads(1):
        for index, start_seed in enumerate(seeds):
            out = {}
            for method in PLANNERS:
                online_adapter = adapter(cfg, models["Ours"], online) if method == "Ours" else None
                scorer = value_scorer(online_adapter.module, stride_m) if online_adapter is not None else scorers[method]
                learned = method in margins
                out[method] = closed_loop_mission(env, scorer, seed=start_seed, adapter=online_adapter,
                                                  hysteresis=margins.get(method),
                                                  replan_every=cfg.closed_loop.replan_every if learned else 1,
                                                  desc=f"closed loop ({label} {index}): {method}", progress=cfg.progress)
            missions.append(out)
    return {"missions": missions, "hysteresis": margins}


def run(cfg: DictConfig, env_name: str, seed: int, logger: CSVLogger) -> dict:
    """One (environment, seed) run, every stage saved under ``runs/<env>/seed_<seed>`` and reused when present;
    returns its raw results (``{}`` on ranks > 0 under torchrun, which only help train).

    ``cfg.protocol`` lays out the missions (:func:`opere_mc_td_utils.run_layout`): at a site (the paper's),
    behaviour missions there train, target-policy missions there validate and test, and the closed loop
    flies the same site; under ``transfer``, training, validation and test worlds are disjoint, plus one
    real KTH floor plan. Validation chooses the epoch (early stopping) and the online setting; every
    reported number comes from the test missions (and the KTH plan), never seen before.
    """
    started = time.perf_counter()
    folder = RunFolder(Path(cfg.output_dir) / "runs" / env_name / f"seed_{seed}", env_name, seed)
    layout, target = run_layout(cfg, env_name, seed), TargetPolicy()
    probe = layout.env(layout.evaluation_world)
    stride_m = probe.speed_mps * probe.step_dt_s  # metres a cycle: the baselines' travel time to a candidate
    sets = folder.timed("data", lambda: datasets(cfg, folder, layout, target))
    models = folder.timed("training", lambda: train_models(cfg, folder, layout, sets["train"], sets["validation"],
                                                           resolve_device(cfg.device), logger))
    if rank() > 0:
        return {}

    def stage(name: str, compute, timer: str):
        return folder.timed(timer, lambda: folder.stage(name, compute))

    tuned = stage("tuning.json", lambda: tuning(cfg, models, sets["validation"], folder.validation_curves()), "tuning")
    online, episodes, scorers = tuned["online"], episodes_of(sets["test"]), make_scorers(models, target, stride_m)
    margins = functools.cache(lambda: planner_margins(cfg, models, sets["train"]))
    evaluation = functools.partial(layout.env, layout.evaluation_world)
    points = stage("decisions.pt", lambda: decision_points(evaluation(), episodes, layout.test_seed, cfg.regret, target, cfg.progress), "decisions")
    test = stage("predictions.pt", lambda: predictions(cfg, models, sets["test"], episodes, points, online, stride_m), "predictions")
    results = {
        "protocol": layout.protocol,
        "worlds": layout.record,
        "tuning": tuned,
        "predictions": test,
        "regret": stage("regret.json", lambda: regret(scorers, points, test), "regret"),
        "closed_loop": stage("closed_loop.json", lambda: closed_loop(
            cfg, models, scorers, evaluation(max_steps=layout.closed_loop_steps), online, margins(), stride_m,
            layout.closed_loop_seeds, str(layout.evaluation_world)), "closed loop"),
    }
    if "kth" in sets:
        results["kth_plan"] = layout.record["kth"]
        results["kth_predictions"] = stage("kth_predictions.pt", lambda: predictions(
            cfg, models, sets["kth"], episodes_of(sets["kth"]), [], online, stride_m), "predictions")
        results["kth_closed_loop"] = stage("kth_closed_loop.json", lambda: closed_loop(
            cfg, models, scorers, layout.env("kth", max_steps=cfg.closed_loop.steps), online, margins(), stride_m,
            layout.closed_loop_seeds, "kth"), "closed loop")
    if cfg.ground_truth == "rollouts":
        results["rollout_truth"] = stage("rollout_truth.json", lambda: rollout_truth(
            cfg, evaluation(), sets["test"], episodes, layout.test_seed, target), "rollouts")
    results["seconds"] = {name: round(seconds, 1) for name, seconds in folder.timings.items()}  # per stage (and model trained)
    print(f"[{env_name} seed {seed}] " + ", ".join(f"{k} {v:.0f} s" for k, v in folder.timings.items())
          + f"; {time.perf_counter() - started:.0f} s", flush=True)
    return results


def check_config(cfg: DictConfig) -> None:
    check_env_names(cfg.envs)
    if cfg.protocol not in ("site", "transfer"):
        raise OpereError(f"protocol must be 'site' or 'transfer', got {cfg.protocol!r}", "protocol")
    if cfg.protocol == "site":
        site = cfg.site
        missions = (site.behaviour_missions, site.validation_missions, site.test_missions, site.closed_loop_missions)
        if not all(is_integer(n) and n >= 1 for n in missions):
            raise OpereError("site.behaviour_missions, validation_missions, test_missions and closed_loop_missions must be integers >= 1", "site")
        if site.starts not in ("fixed", "random"):
            raise OpereError(f"site.starts must be 'fixed' or 'random', got {site.starts!r}", "site.starts")
        if site.budget is not None and (not is_integer(site.budget) or site.budget < 2):
            raise OpereError(f"site.budget must be null (each site's own) or an integer >= 2, got {site.budget!r}", "site.budget")
    if cfg.ground_truth not in ("episode", "rollouts"):
        raise OpereError(f"ground_truth must be 'episode' or 'rollouts', got {cfg.ground_truth!r}", "ground_truth")
    counts = (cfg.num_seeds, cfg.workers, cfg.threads, cfg.data.train_episodes, cfg.data.validation_episodes, cfg.data.test_episodes,
              cfg.worlds.train, cfg.worlds.validation, cfg.worlds.test)
    if not all(is_integer(n) and n >= 1 for n in counts):
        raise OpereError("num_seeds, workers, threads, data.*_episodes and worlds.* must be integers >= 1", "config")
    resolve_device(cfg.device)
    lrs = list(cfg.online.lr) if OmegaConf.is_list(cfg.online.lr) else None
    if not lrs or any(not is_number(lr) or lr < 0 for lr in lrs):
        raise OpereError(f"online.lr must be a non-empty list of learning rates >= 0 to choose from, got {cfg.online.lr}", "online.lr")
    if not OmegaConf.is_list(cfg.online.trainable) or not set(cfg.online.trainable) <= {"all", "head"} or not cfg.online.trainable:
        raise OpereError(f"online.trainable must be a non-empty list of 'all' and/or 'head', got {cfg.online.trainable}", "online.trainable")
    if not OmegaConf.is_list(cfg.online.anchor) or not cfg.online.anchor or any(not is_number(a) or a < 0 for a in cfg.online.anchor):
        raise OpereError(f"online.anchor must be a non-empty list of weights >= 0, got {cfg.online.anchor}", "online.anchor")
    if not OmegaConf.is_list(cfg.online.lmbda) or not cfg.online.lmbda or any(not is_number(x) or not 0 <= x <= 1 for x in cfg.online.lmbda):
        raise OpereError(f"online.lmbda must be a non-empty list of values in [0, 1], got {cfg.online.lmbda}", "online.lmbda")
    if not is_integer(cfg.online.window) or cfg.online.window < 2:
        raise OpereError(f"online.window must be an integer >= 2 (the TD(λ) window), got {cfg.online.window}", "online.window")
    if not is_integer(cfg.closed_loop.replan_every) or cfg.closed_loop.replan_every < 1:
        raise OpereError(f"closed_loop.replan_every must be an integer >= 1, got {cfg.closed_loop.replan_every}", "closed_loop.replan_every")
    if not is_number(cfg.online.min_gain) or not 0 <= cfg.online.min_gain < 1:
        raise OpereError(f"online.min_gain must be in [0, 1), got {cfg.online.min_gain}", "online.min_gain")
    check_train_config(cfg.train)


@hydra.main(config_path=".", config_name="opere_mc_td", version_base=None)
def main(cfg: DictConfig) -> None:
    try:  # hydra would print a traceback; bad input gets one line and exit 2
        status = run_command(
            "opere_mc_td", lambda: pipeline(cfg),
            interrupted="finished stages are kept: re-run with the same output_dir to resume",
        )
    finally:
        if dist.is_available() and dist.is_initialized():
            dist.destroy_process_group()
    if status:
        sys.exit(status)


def run_one(config: dict, env_name: str, seed: int) -> dict:
    """One (environment, seed) run, in this process or a worker: its raw results."""
    cfg = OmegaConf.create(config)
    torch.set_num_threads(cfg.threads)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    logger = CSVLogger(exp_name="logs", log_dir=str(Path(cfg.output_dir)))
    return run(cfg, env_name, seed, logger)


def run_all(cfg: DictConfig) -> dict[str, list[dict]]:
    """Every (environment, seed) run, over ``cfg.workers`` processes; results in config order."""
    jobs = [(env_name, cfg.seed + i) for env_name in cfg.envs for i in range(cfg.num_seeds)]
    config = OmegaConf.to_container(cfg, resolve=True)
    done: dict[tuple[str, int], dict] = {}
    if cfg.workers == 1:
        for env_name, seed in jobs:
            if rank() == 0:
                print(f"[{env_name} seed {seed}]", flush=True)
            done[env_name, seed] = run_one(config, env_name, seed)
    else:  # workers are quiet but for their one-line summaries; one bar over the runs here
        config["progress"] = False
        with ProcessPoolExecutor(cfg.workers, mp_context=multiprocessing.get_context("spawn")) as pool:
            futures = {pool.submit(run_one, config, env_name, seed): (env_name, seed) for env_name, seed in jobs}
            for future in tqdm(as_completed(futures), total=len(jobs), desc="runs", unit="run", disable=not cfg.progress):
                done[futures[future]] = future.result()
    return {env_name: [done[env_name, cfg.seed + i] for i in range(cfg.num_seeds)] for env_name in cfg.envs}


def pipeline(cfg: DictConfig) -> None:
    started = time.perf_counter()
    check_config(cfg)
    start_distributed(cfg)
    out = Path(cfg.output_dir)
    raw = run_all(cfg)
    if rank() > 0:
        return
    results = aggregate(raw, cfg)
    results["config"] = OmegaConf.to_container(cfg, resolve=True)
    # each run's seconds per stage and per model trained (only what this invocation computed: a resumed run loads the rest)
    results["stages"] = {env: [{"seconds": run.get("seconds", {})} for run in runs] for env, runs in raw.items()}
    figures(raw, cfg, out / "figures")
    results["seconds"] = round(time.perf_counter() - started, 1)
    markdown = write_report(results, raw, out)
    print(markdown)
    print(f"results in {out}")


if __name__ == "__main__":
    main()
