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

import opere_mc_td_utils as U
from opere_mc_td_report import METHODS, aggregate, figures, write_report
from opere_rl import keys
from opere_rl.data import load_dataset
from opere_rl.envs import BehaviourPolicy, ExplorationEnv, TargetPolicy, ground_truth_values
from opere_rl.envs.simulate import simulate_dataset
from opere_rl.errors import OpereError, run_command
from opere_rl.online import OnlineTDAdapter
from opere_rl.training import torch_threads

TEST_SEED_OFFSET = 500_000  # test episodes are simulated under seed + this (never the training seeds)
RANK = 0  # this process's rank under torchrun (set in start_distributed)


def start_distributed(cfg: DictConfig) -> None:
    """Under ``torchrun`` (``WORLD_SIZE`` > 1): join a gloo process group (the recipe trains on CPU) and
    take rank 0's output folder; the offline training then runs data-parallel (DDP) over the ranks
    while rank 0 alone simulates, predicts, evaluates and writes."""
    global RANK
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return
    dist.init_process_group("gloo")
    RANK = dist.get_rank()
    shared = [cfg.output_dir]
    dist.broadcast_object_list(shared, src=0)
    cfg.output_dir, cfg.workers = shared[0], 1
    if RANK > 0:
        cfg.progress = False


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


class Run:
    """One (environment, seed) run: its folder of stage outputs, each written atomically and reused when present."""

    def __init__(self, cfg: DictConfig, env_name: str, seed: int, logger: CSVLogger):
        self.cfg, self.env_name, self.seed, self.logger = cfg, env_name, seed, logger
        self.dir = Path(cfg.output_dir) / "runs" / env_name / f"seed_{seed}"
        self.target = TargetPolicy()
        self.timings: dict[str, float] = {}

    def timed(self, name: str, compute):
        started = time.perf_counter()
        value = compute()
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - started
        return value

    def env(self, max_steps: int | None = None) -> ExplorationEnv:
        e = self.cfg.env
        return ExplorationEnv(
            self.env_name, world_seed=e.world_seed, camera_size=e.camera_size, map_size=e.map_size,
            max_steps=max_steps or e.max_steps,
        )

    def stage(self, name: str, compute):
        """The stage's saved output, or ``compute()`` saved atomically first."""
        path = self.dir / name
        if path.exists():
            return U.load(path)
        torch.manual_seed(U.stage_seed(self.env_name, self.seed, name))
        value = compute()
        U.save_atomic(value, path)
        return value

    def log(self, method: str):
        """The per-epoch CSV logging of one method's training (rank 0 only under torchrun)."""
        if RANK > 0:
            return None

        def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
            for k, v in metrics.items():
                self.logger.log_scalar(f"{self.env_name}_seed{self.seed}_{method}_{k}", v, step=epoch)

        return on_epoch

    # ---- stages ----------------------------------------------------------------------------
    def datasets(self):
        """Training (behaviour policy) and test (target policy) datasets, simulated through MCAP logs."""
        data = self.cfg.data
        for part, policy, episodes, sim_seed in (
            ("train", BehaviourPolicy(self.seed), data.train_episodes, self.seed),
            ("test", self.target, data.test_episodes, self.seed + TEST_SEED_OFFSET),
        ):
            if RANK == 0 and not (self.dir / part).exists():
                simulate_dataset(self.env(), policy, self.dir / part, episodes=episodes, seed=sim_seed, gamma=data.gamma, progress=self.cfg.progress)
        barrier()
        train = U.with_target_probs(load_dataset(self.dir / "train" / "dataset").storage[:], self.target)
        test = U.with_target_probs(load_dataset(self.dir / "test" / "dataset").storage[:], self.target)
        return train, test

    def models(self, train):
        cfg, training = self.cfg, U.budget(self.cfg.train)
        seed = U.stage_seed(self.env_name, self.seed, "models")

        def fitted(name: str, build, fit):
            module = build()
            path = self.dir / "checkpoints" / f"{name}.pt"
            if path.exists():
                module.load_state_dict(torch.load(path, weights_only=True))
                return module.eval()
            torch.manual_seed(seed)
            fit(module)  # under torchrun every rank trains (DDP), rank 0 saves
            if RANK == 0:
                U.save_atomic(module.state_dict(), path)
            return module.eval()

        m, b = cfg.model, cfg.baselines
        scale = U.target_scale(train.get(keys.MC_RETURN)[:])
        return {
            "Ours": fitted("ours", lambda: U.value_ensemble(m, m.members, seed), lambda v: U.train_mc(v, train, training, seed, self.log("Ours"), "Ours (MC)")),
            "single network": fitted("single", lambda: U.value_ensemble(m, 1, seed), lambda v: U.train_mc(v, train, training, seed, self.log("single"), "single network (MC)")),
            "IS": fitted("is", lambda: U.value_ensemble(m, m.members, seed), lambda v: U.train_is(v, train, m, training, b, seed, self.log("IS"))),
            "FQE": fitted("fqe", lambda: U.fqe_loss(m, b, seed, scale), lambda loss: U.train_fqe(loss, train, training, seed, self.log("FQE"))),
            "DICE": fitted("dice", lambda: U.dice_loss(m, b, seed, scale), lambda loss: U.train_dice(loss, train, training, b, seed, self.log("DICE"))),
        }

    def adapter(self, value) -> OnlineTDAdapter:
        o = self.cfg.online
        return OnlineTDAdapter(value, lr=o.lr, gamma=self.cfg.data.gamma, updates_per_step=o.updates_per_step)

    def decisions(self, episodes):
        """The branching decision points of the test episodes, with the expert's choice (rollouts)."""
        return U.decision_points(self.env(), episodes, self.seed + TEST_SEED_OFFSET, self.cfg.regret, self.target)

    def predictions(self, models, test, episodes, points):
        """V(s_t) of every method on every test step, with the truth and the exploration %, and
        Ours' picks at the decision points (made online, by θ' adapted up to that step)."""
        with torch_threads(1):
            ours = U.online_predictions(self.adapter(models["Ours"]), episodes, "Ours: online TD(0)", points)
            single = U.online_predictions(self.adapter(models["single network"]), episodes, "single network: online TD(0)")
        offline = U.ensemble_predictions(models["Ours"], test)
        return {
            "truth": test.get(keys.MC_RETURN)[:, 0].clone(),
            "x": torch.cat([U.exploration_fraction(e) for e in episodes]),
            "episode": test.get(keys.EPISODE)[:].clone(),
            "Ours": ours["value"], "Ours members": ours["members"], "Ours picks": ours["picks"],
            "w/o TD": offline["value"], "w/o TD members": offline["members"],
            "single network": single["value"],
            "IS": U.ensemble_predictions(models["IS"], test)["value"],
            "FQE": U.q_state_values(models["FQE"], test),
            "DICE": U.q_state_values(models["DICE"], test),
        }

    def rollout_truth(self, test, episodes):
        """Rollout values of the target policy at every ``stride``-th test step (``ground_truth=rollouts``)."""
        r = self.cfg.rollouts
        env, values, steps = self.env(), [], []
        for index, episode in enumerate(episodes):
            picks = set(range(0, episode.shape[0], r.stride))
            states = U.replay_states(env, U.episode_seed(self.seed + TEST_SEED_OFFSET, index), episode.get(keys.ACTION), picks)
            truth = ground_truth_values(env, [states[t] for t in sorted(states)], self.target, r.n, self.cfg.data.gamma,
                                        processes=r.processes, seed=U.stage_seed("gt", self.seed, index), progress=self.cfg.progress)
            offset = int(torch.nonzero(test.get(keys.EPISODE)[:] == episode.get(keys.EPISODE)[0])[0])
            steps += [offset + t for t in sorted(states)]
            values += truth.mean.tolist()
        return {"steps": steps, "values": values}

    def regret(self, models, points, predictions):
        """Each method's picks at the decision points, with the expert's and the logged planner's."""
        scorers = self.scorers(models)
        picks = {"Frontier": [p["logged"] for p in points], "Ours": predictions["Ours picks"]}
        for method in ("IS", "FQE", "DICE"):
            picks[method] = U.regret_picks(points, scorers[method])
        return {"expert": [p["expert"] for p in points], "margin": [p["margin"] for p in points],
                "where": [[p["episode"], p["step"]] for p in points], "picks": picks}

    def scorers(self, models):
        return {
            "IS": U.value_scorer(models["IS"]),
            "FQE": U.q_scorer(models["FQE"]),
            "DICE": U.q_scorer(models["DICE"]),
        }

    def closed_loop(self, models):
        """Coverage over one mission per method from the same start (Ours adapting online)."""
        env, scorers = self.env(self.cfg.closed_loop.steps), self.scorers(models)
        scorers["Frontier"] = U.frontier_scorer(self.target)
        seed = U.stage_seed("closed_loop", self.seed)
        out = {}
        with torch_threads(1):
            for method in ("Frontier", *METHODS):
                adapter = self.adapter(models["Ours"]) if method == "Ours" else None
                scorer = U.value_scorer(adapter.module) if adapter is not None else scorers[method]
                out[method] = U.closed_loop(env, scorer, seed=seed, adapter=adapter, desc=f"closed loop: {method}")
        return out

    def run(self) -> dict:
        """All stages; returns this run's raw results."""
        started = time.perf_counter()
        train, test = self.timed("data", self.datasets)
        models = self.timed("training", lambda: self.models(train))
        if RANK > 0:  # under torchrun the other ranks only help train
            return {}
        episodes = U.split_by_episode(test)
        points = self.timed("decisions", lambda: self.stage("decisions.pt", lambda: self.decisions(episodes)))
        predictions = self.timed("predictions", lambda: self.stage("predictions.pt", lambda: self.predictions(models, test, episodes, points)))
        results = {
            "predictions": predictions,
            "regret": self.timed("regret", lambda: self.stage("regret.json", lambda: self.regret(models, points, predictions))),
            "closed_loop": self.timed("closed loop", lambda: self.stage("closed_loop.json", lambda: self.closed_loop(models))),
        }
        if self.cfg.ground_truth == "rollouts":
            results["rollout_truth"] = self.timed("rollouts", lambda: self.stage("rollout_truth.json", lambda: self.rollout_truth(test, episodes)))
        print(f"[{self.env_name} seed {self.seed}] " + ", ".join(f"{k} {v:.0f} s" for k, v in self.timings.items())
              + f"; {time.perf_counter() - started:.0f} s", flush=True)
        return results


def check_config(cfg: DictConfig) -> None:
    unknown = set(cfg.envs) - {"corridor", "room", "mine", "cave"}
    if unknown:
        raise OpereError(f"unknown environments {sorted(unknown)}: choose from corridor, room, mine, cave", "envs")
    if cfg.ground_truth not in ("episode", "rollouts"):
        raise OpereError(f"ground_truth must be 'episode' or 'rollouts', got {cfg.ground_truth!r}", "ground_truth")
    if min(cfg.num_seeds, cfg.workers, cfg.threads, cfg.data.train_episodes, cfg.data.test_episodes) < 1:
        raise OpereError("num_seeds, workers, threads, data.train_episodes and data.test_episodes must be >= 1", "config")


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
    U.set_progress(cfg.progress)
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
            if RANK == 0:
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
    U.set_progress(cfg.progress)
    out = Path(cfg.output_dir)
    raw = run_all(cfg)
    if RANK > 0:
        return
    results = aggregate(raw, cfg)
    results["config"] = OmegaConf.to_container(cfg, resolve=True)
    figures(raw, cfg, out / "figures")
    results["seconds"] = round(time.perf_counter() - started, 1)
    markdown = write_report(results, raw, out)
    print(markdown)
    print(f"results in {out}")


if __name__ == "__main__":
    main()
