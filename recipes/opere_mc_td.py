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
    budget, closed_loop_mission, concat_datasets, decision_points, dice_loss, ensemble_predictions,
    exploration_fraction, fqe_loss, frontier_scorer, kth_plan, load, load_checkpoint, nearest_scorer,
    online_predictions, online_settings, pick_online_setting, predictor_scorer, q_scorer, q_state_values,
    regret_picks, save_atomic, set_progress, stage_seed, target_scale,
    train_dice, train_fqe, train_is, train_mc, with_target_probs,
)
from opere_mc_td_report import BASELINES, PLANNERS, aggregate, figures, write_report
from opere_rl import keys
from opere_rl.data import episodes_of, load_dataset, with_time_left
from opere_rl.envs import BehaviourPolicy, ExplorationEnv, TargetPolicy, World, ground_truth_values
from opere_rl.envs.rollout import replay_states
from opere_rl.envs.simulate import episode_seed, simulate_dataset
from opere_rl.envs.splits import check_env_names, world_seeds
from opere_rl.envs.value_planning import value_scorer
from opere_rl.errors import OpereError, run_command
from opere_rl.metrics import nrmse
from opere_rl.modules import make_value_ensemble
from opere_rl.online import OnlineTDAdapter
from opere_rl.predictors import fit_baselines
from opere_rl.training import resolve_device, torch_threads

TEST_SEED_OFFSET = 500_000  # test episodes are simulated under seed + this (never the training seeds)
def rank() -> int:
    """This process's rank under torchrun (0 without a process group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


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


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


class Run:
    """One (environment, seed) run: its folder of stage outputs, each written atomically and reused when present.

    Worlds are split (:func:`opere_rl.envs.splits.world_seeds`): behaviour episodes on the training
    worlds; validation worlds choose the epoch (early stopping) and the online learning rate;
    test worlds, never seen before, and one real KTH floor plan give every reported number.
    """

    def __init__(self, cfg: DictConfig, env_name: str, seed: int, logger: CSVLogger):
        self.cfg, self.env_name, self.seed, self.logger = cfg, env_name, seed, logger
        self.dir = Path(cfg.output_dir) / "runs" / env_name / f"seed_{seed}"
        self.target = TargetPolicy()
        self.timings: dict[str, float] = {}
        self.worlds = world_seeds(seed, cfg.worlds)
        self.kth_plan = kth_plan(cfg.kth, seed)
        self.device = resolve_device(cfg.device)  # training, predictions and the online adapter

    def timed(self, name: str, compute):
        started = time.perf_counter()
        value = compute()
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - started
        return value

    def env(self, world: str | int, max_steps: int | None = None) -> ExplorationEnv:
        """The environment of a procedural world seed (an int) or of the run's KTH plan ("kth")."""
        e = self.cfg.env
        common = dict(camera_size=e.camera_size, map_size=e.map_size, max_steps=max_steps or e.max_steps)
        if world == "kth":
            return ExplorationEnv(World.from_file(self.kth_plan), world_seed=self.seed, **common)
        return ExplorationEnv(self.env_name, world_seed=int(world), **common)

    def stage(self, name: str, compute):
        """The stage's saved output, or ``compute()`` saved atomically first."""
        path = self.dir / name
        if path.exists():
            return load(path)
        torch.manual_seed(stage_seed(self.env_name, self.seed, name))
        value = compute()
        save_atomic(value, path)
        return value

    def log(self, method: str):
        """The per-epoch CSV logging of one method's training (rank 0 only under torchrun)."""
        if rank() > 0:
            return None

        def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
            for k, v in metrics.items():
                self.logger.log_scalar(f"{self.env_name}_seed{self.seed}_{method}_{k}", v, step=epoch)

        return on_epoch

    # ---- stages ----------------------------------------------------------------------------
    def simulated(self, part: str, world: str | int, policy, episodes: int, sim_seed: int):
        """The dataset [N] of ``episodes`` of ``policy`` in one world, simulated through MCAP logs (rank 0), in memory."""
        folder = self.dir / part
        if rank() == 0 and not folder.exists():
            simulate_dataset(self.env(world), policy, folder, episodes=episodes, seed=sim_seed, gamma=self.cfg.data.gamma, progress=self.cfg.progress)
        barrier()
        data = with_time_left(load_dataset(folder / "dataset").storage[:], self.cfg.env.max_steps)
        return with_target_probs(data, self.target)

    def datasets(self) -> dict:
        """Training (behaviour policy, training worlds), validation and test (target policy, their own worlds)
        and KTH (target policy, a real floor plan; absent where the data is) datasets."""
        data, w = self.cfg.data, self.worlds
        train = [self.simulated(f"train_w{world}", world, BehaviourPolicy(self.seed * 100 + i), data.train_episodes, self.seed)
                 for i, world in enumerate(w["train"])]
        sets = {"train": concat_datasets(train)}
        for part, count in (("validation", data.validation_episodes), ("test", data.test_episodes)):
            sets[part] = concat_datasets([self.simulated(f"{part}_w{world}", world, self.target, count, self.seed + TEST_SEED_OFFSET)
                                            for world in w[part]])
        if self.kth_plan is not None:
            sets["kth"] = self.simulated("kth", "kth", self.target, self.cfg.kth.episodes, self.seed + TEST_SEED_OFFSET)
        return sets

    def models(self, train, validation):
        cfg, training = self.cfg, budget(self.cfg.train)
        seed = stage_seed(self.env_name, self.seed, "models")
        curves = self.validation_curves()  # an interrupted run's

        def fitted(name: str, build, fit):
            module = build().to(self.device)
            path = self.dir / "checkpoints" / f"{name}.pt"
            if path.exists():
                return load_checkpoint(module, path).eval()  # a damaged or foreign checkpoint is an OpereError naming it
            torch.manual_seed(seed)
            self.timed(f"training: {name}", lambda: fit(module))  # under torchrun every rank trains (DDP), rank 0 saves
            if rank() == 0:
                save_atomic({k: v.cpu() for k, v in module.state_dict().items()}, path)
            return module.eval()

        def mc(name: str):
            def fit(v):
                curves[name] = train_mc(v, train, training, seed, self.log(name), f"{name} (MC)", validation, cfg.train.patience)
                if rank() == 0:  # before the checkpoint: a resumed run that loads the checkpoint finds the curve
                    save_atomic(curves, self.curves_path)
            return fit

        m, b = cfg.model, cfg.baselines
        horizon = cfg.env.max_steps if m.time_left else None  # None: the paper's image-only network
        scale = target_scale(train.get(keys.MC_RETURN)[:])
        models = {
            "Ours": fitted("ours", lambda: make_value_ensemble(m.members, horizon=horizon, hidden=m.hidden, pretrained=m.pretrained, seed=seed), mc("Ours")),
            "single network": fitted("single", lambda: make_value_ensemble(1, horizon=horizon, hidden=m.hidden, pretrained=m.pretrained, seed=seed), mc("single network")),
            "IS": fitted("is", lambda: make_value_ensemble(m.members, hidden=m.hidden, pretrained=m.pretrained, seed=seed), lambda v: train_is(v, train, m, training, b, seed, self.log("IS"))),
            "FQE": fitted("fqe", lambda: fqe_loss(m, b, seed, scale), lambda loss: train_fqe(loss, train, training, seed, self.log("FQE"))),
            "DICE": fitted("dice", lambda: dice_loss(m, b, seed, scale), lambda loss: train_dice(loss, train, training, b, seed, self.log("DICE"))),
        }
        models.update(fit_baselines(train))
        return models

    @property
    def curves_path(self) -> Path:
        return self.dir / "checkpoints" / "validation_curves.json"

    def validation_curves(self) -> dict[str, list[float]]:
        """The validation NRMSE per epoch of each early-stopped model trained so far ({} before any)."""
        return load(self.curves_path) if self.curves_path.exists() else {}

    def adapter(self, value, setting: dict) -> OnlineTDAdapter:
        """The online adapter of ``value`` under one online ``setting`` ({"lr", "trainable", "anchor", "lmbda"}):
        TD(0), or TD(λ) over the latest ``online.window`` transitions where λ > 0."""
        lmbda = setting.get("lmbda", 0.0)  # folders written before TD(λ) was tried hold TD(0) settings
        return OnlineTDAdapter(value, lr=setting["lr"], gamma=self.cfg.data.gamma, updates_per_step=self.cfg.online.updates_per_step,
                               trainable=setting["trainable"], anchor=setting["anchor"],
                               window=self.cfg.online.window if lmbda > 0 else 1, lmbda=lmbda)

    def tuning(self, models, validation) -> dict:
        """The online setting (learning rate × trainable parameters × anchor × λ, :func:`opere_mc_td_utils.online_settings`)
        with the lowest NRMSE on the validation worlds' episodes (adaptation only where it beats none by
        ``online.min_gain`` overall and is no worse on any episode, :func:`opere_mc_td_utils.pick_online_setting`),
        with each setting's NRMSE (overall and per episode) and mean shift (the
        mean of w/ TD − w/o TD predictions: drift), and the early-stopping epochs."""
        episodes, truth = episodes_of(validation), validation.get(keys.MC_RETURN)[:, 0]
        lengths = [len(e) for e in episodes]
        offline = ensemble_predictions(models["Ours"], validation)["value"]
        scores, per_episode, shifts, settings = {}, {}, {}, online_settings(self.cfg.online)
        with torch_threads(1):
            for name, setting in settings.items():
                value = online_predictions(self.adapter(models["Ours"], setting), episodes, f"validation: online {name}")["value"]
                scores[name], shifts[name] = nrmse(value, truth), float((value - offline).mean())
                per_episode[name] = [nrmse(v, t) for v, t in zip(value.split(lengths), truth.split(lengths))]
        curves = self.validation_curves()
        best = pick_online_setting(scores, self.cfg.online.min_gain, per_episode)
        return {"online": settings[best], "online_lr": settings[best]["lr"], "validation_nrmse_by_online_setting": scores,
                "validation_nrmse_by_online_setting_and_episode": per_episode,
                "validation_mean_shift_by_online_setting": shifts,
                "epochs": {name: int(np.argmin(c)) for name, c in curves.items() if c}}  # 0: the time baseline alone

    def decisions(self, episodes):
        """The branching decision points of the test world's episodes, with the expert's choice (rollouts)."""
        return decision_points(self.env(self.worlds["test"][0]), episodes, self.seed + TEST_SEED_OFFSET, self.cfg.regret, self.target)

    def predictions(self, models, data, episodes, points, online: dict):
        """V(s_t) of every method on every step of ``data`` (a test set), with the truth and the exploration %,
        and Ours' picks at the decision points (made online, by θ' adapted up to that step)."""
        with torch_threads(1):
            ours = online_predictions(self.adapter(models["Ours"], online), episodes, "Ours: online TD(0)", points, self.stride_m)
            single = online_predictions(self.adapter(models["single network"], online), episodes, "single network: online TD(0)")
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
            **{name: models[name].predict(data).float() for name in BASELINES},
        }

    def rollout_truth(self, test, episodes):
        """Rollout values of the target policy at every ``stride``-th test step (``ground_truth=rollouts``)."""
        r = self.cfg.rollouts
        env, values, steps = self.env(self.worlds["test"][0]), [], []
        for index, episode in enumerate(episodes):
            picks = set(range(0, episode.shape[0], r.stride))
            states = replay_states(env, episode_seed(self.seed + TEST_SEED_OFFSET, index), episode.get(keys.ACTION), picks)
            truth = ground_truth_values(env, [states[t] for t in sorted(states)], self.target, r.n, self.cfg.data.gamma,
                                        processes=r.processes, seed=stage_seed("gt", self.seed, index), progress=self.cfg.progress)
            offset = int(torch.nonzero(test.get(keys.EPISODE)[:] == episode.get(keys.EPISODE)[0])[0])
            steps += [offset + t for t in sorted(states)]
            values += truth.mean.tolist()
        return {"steps": steps, "values": values}

    def regret(self, models, points, predictions):
        """Each method's picks at the decision points, with the expert's and the logged planner's."""
        scorers = self.scorers(models)
        picks = {"Frontier": [p["logged"] for p in points], "Ours": predictions["Ours picks"]}
        for method in ("Nearest-frontier", "IS", "FQE", "DICE", *BASELINES):
            picks[method] = regret_picks(points, scorers[method])
        return {"expert": [p["expert"] for p in points], "margin": [p["margin"] for p in points],
                "where": [[p["episode"], p["step"]] for p in points], "picks": picks}

    @functools.cached_property
    def stride_m(self) -> float:
        """Metres the robot drives in one cycle (the baselines' travel time to a candidate)."""
        env = self.env(self.worlds["test"][0])
        return env.speed_mps * env.step_dt_s

    def scorers(self, models):
        stride = self.stride_m
        return {
            "Frontier": frontier_scorer(self.target),
            "Nearest-frontier": nearest_scorer(),
            "IS": value_scorer(models["IS"], stride),
            "FQE": q_scorer(models["FQE"]),
            "DICE": q_scorer(models["DICE"]),
            **{name: predictor_scorer(models[name], stride) for name in BASELINES},
        }

    def planner_margins(self, models, train) -> dict[str, float]:
        """Each learned planner's hysteresis in its own units: ``closed_loop.hysteresis`` × the std of its
        state values over the training states (IS's and DICE's values are far off the returns' scale, and a
        margin in the returns' units held one planner to nothing and another to everything)."""
        values = {
            "Ours": ensemble_predictions(models["Ours"], train)["value"],
            "IS": ensemble_predictions(models["IS"], train)["value"],
            "FQE": q_state_values(models["FQE"], train),
            "DICE": q_state_values(models["DICE"], train),
        }
        return {method: self.cfg.closed_loop.hysteresis * float(v.double().std()) for method, v in values.items()}

    def closed_loop(self, models, world: str | int, online: dict, margins: dict[str, float]):
        """Coverage over one mission per planner from the same start in ``world`` (Ours adapting online), the
        learned planners with hysteresis ``margins`` and reconsidering a goal every ``closed_loop.replan_every``
        cycles (Frontier and Nearest-frontier keep their goal themselves and plan every cycle)."""
        env, scorers = self.env(world, self.cfg.closed_loop.steps), self.scorers(models)
        seed = stage_seed("closed_loop", self.seed)
        out = {}
        with torch_threads(1):
            for method in PLANNERS:
                adapter = self.adapter(models["Ours"], online) if method == "Ours" else None
                scorer = value_scorer(adapter.module, self.stride_m) if adapter is not None else scorers[method]
                learned = method in margins
                out[method] = closed_loop_mission(env, scorer, seed=seed, adapter=adapter, hysteresis=margins.get(method),
                                                  replan_every=self.cfg.closed_loop.replan_every if learned else 1,
                                                  desc=f"closed loop ({world}): {method}")
        return {**out, "hysteresis": margins}

    def run(self) -> dict:
        """All stages; returns this run's raw results."""
        started = time.perf_counter()
        sets = self.timed("data", self.datasets)
        models = self.timed("training", lambda: self.models(sets["train"], sets["validation"]))
        if rank() > 0:  # under torchrun the other ranks only help train
            return {}
        tuned = self.timed("tuning", lambda: self.stage("tuning.json", lambda: self.tuning(models, sets["validation"])))
        online = tuned["online"]
        episodes = episodes_of(sets["test"])
        margins = functools.cache(lambda: self.planner_margins(models, sets["train"]))
        points = self.timed("decisions", lambda: self.stage("decisions.pt", lambda: self.decisions(episodes)))
        predictions = self.timed("predictions", lambda: self.stage("predictions.pt", lambda: self.predictions(models, sets["test"], episodes, points, online)))
        results = {
            "worlds": self.worlds,
            "tuning": tuned,
            "predictions": predictions,
            "regret": self.timed("regret", lambda: self.stage("regret.json", lambda: self.regret(models, points, predictions))),
            "closed_loop": self.timed("closed loop", lambda: self.stage("closed_loop.json", lambda: self.closed_loop(
                models, self.worlds["test"][0], online, margins()))),
        }
        if "kth" in sets:
            kth_episodes = episodes_of(sets["kth"])
            results["kth_plan"] = Path(self.kth_plan).parent.name
            results["kth_predictions"] = self.timed("predictions", lambda: self.stage(
                "kth_predictions.pt", lambda: self.predictions(models, sets["kth"], kth_episodes, [], online)))
            results["kth_closed_loop"] = self.timed("closed loop", lambda: self.stage(
                "kth_closed_loop.json", lambda: self.closed_loop(models, "kth", online, margins())))
        if self.cfg.ground_truth == "rollouts":
            results["rollout_truth"] = self.timed("rollouts", lambda: self.stage("rollout_truth.json", lambda: self.rollout_truth(sets["test"], episodes)))
        results["seconds"] = {name: round(seconds, 1) for name, seconds in self.timings.items()}  # per stage (and model trained)
        print(f"[{self.env_name} seed {self.seed}] " + ", ".join(f"{k} {v:.0f} s" for k, v in self.timings.items())
              + f"; {time.perf_counter() - started:.0f} s", flush=True)
        return results


def check_config(cfg: DictConfig) -> None:
    check_env_names(cfg.envs)
    if cfg.ground_truth not in ("episode", "rollouts"):
        raise OpereError(f"ground_truth must be 'episode' or 'rollouts', got {cfg.ground_truth!r}", "ground_truth")
    counts = (cfg.num_seeds, cfg.workers, cfg.threads, cfg.data.train_episodes, cfg.data.validation_episodes, cfg.data.test_episodes,
              cfg.worlds.train, cfg.worlds.validation, cfg.worlds.test)
    if min(counts) < 1:
        raise OpereError("num_seeds, workers, threads, data.*_episodes and worlds.* must be >= 1", "config")
    resolve_device(cfg.device)
    lrs = list(cfg.online.lr) if OmegaConf.is_list(cfg.online.lr) else None
    if not lrs or any(not isinstance(lr, (int, float)) or lr < 0 for lr in lrs):
        raise OpereError(f"online.lr must be a non-empty list of learning rates >= 0 to choose from, got {cfg.online.lr}", "online.lr")
    if not OmegaConf.is_list(cfg.online.trainable) or not set(cfg.online.trainable) <= {"all", "head"} or not cfg.online.trainable:
        raise OpereError(f"online.trainable must be a non-empty list of 'all' and/or 'head', got {cfg.online.trainable}", "online.trainable")
    if not OmegaConf.is_list(cfg.online.anchor) or not cfg.online.anchor or any(not isinstance(a, (int, float)) or a < 0 for a in cfg.online.anchor):
        raise OpereError(f"online.anchor must be a non-empty list of weights >= 0, got {cfg.online.anchor}", "online.anchor")
    if not OmegaConf.is_list(cfg.online.lmbda) or not cfg.online.lmbda or any(not isinstance(x, (int, float)) or not 0 <= x <= 1 for x in cfg.online.lmbda):
        raise OpereError(f"online.lmbda must be a non-empty list of values in [0, 1], got {cfg.online.lmbda}", "online.lmbda")
    if not isinstance(cfg.online.window, int) or cfg.online.window < 2:
        raise OpereError(f"online.window must be an integer >= 2 (the TD(λ) window), got {cfg.online.window}", "online.window")
    if not isinstance(cfg.closed_loop.replan_every, int) or cfg.closed_loop.replan_every < 1:
        raise OpereError(f"closed_loop.replan_every must be an integer >= 1, got {cfg.closed_loop.replan_every}", "closed_loop.replan_every")
    if not 0 <= cfg.online.min_gain < 1:
        raise OpereError(f"online.min_gain must be in [0, 1), got {cfg.online.min_gain}", "online.min_gain")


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
    set_progress(cfg.progress)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    logger = CSVLogger(exp_name="logs", log_dir=str(Path(cfg.output_dir)))
    return Run(cfg, env_name, seed, logger).run()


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
    set_progress(cfg.progress)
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
