"""recipes/ope_exploration.py end to end, small: six exploration policies ranked from behaviour episodes,
against their closed-loop values in the simulator."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from opere_rl.envs import ExplorationEnv, NearestFrontierPolicy
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl import keys

ROOT = Path(__file__).resolve().parents[1]
SMALL = ["worlds=1", "episodes_per_world=2", "truth_rollouts=1", "methods=[is,wis,fqe]", "neural.steps=20", "n_bootstrap=10",
         "progress=false", "processes=1"]


@pytest.fixture(scope="module")
def results(tmp_path_factory) -> dict:
    out = tmp_path_factory.mktemp("ope_exploration") / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, str(ROOT / "recipes" / "ope_exploration.py"), *SMALL, f"output_dir={out}"],
                            capture_output=True, text=True, env=env, cwd=ROOT, timeout=900)
    assert result.returncode == 0, result.stderr[-3000:]
    assert (out / "figures" / "selection.png").stat().st_size > 0 and "| closed loop (truth) |" in (out / "results.md").read_text()
    return json.loads((out / "results.json").read_text())


def test_six_policies_are_ranked_by_every_method(results):
    names = list(results["true_values"])
    assert len(names) == 6 and set(results["estimates"]) == {"is", "wis", "fqe"} == set(results["metrics"])
    for method, ranking in results["ranking"].items():
        assert sorted(ranking) == sorted(names)
        values = [results["estimates"][method][n]["value"] for n in ranking]
        assert values == sorted(values, reverse=True)  # best first
    assert {"spearman", "regret@1", "nmse", "type_i", "type_ii"} == set(results["metrics"]["is"])


def test_importance_sampling_estimates_recomputed_from_the_logged_steps(results):
    """Second path: ordinary and weighted IS by hand (numpy) from each step's behaviour log-probability, each
    policy's probability of the logged action and the rewards."""
    logged, gamma = results["logged"], results["config"]["gamma"]
    episode, reward = np.array(logged["episode"]), np.array(logged["reward"])
    for name, probs in logged["target_prob_of_action"].items():
        ratio = np.array(probs) / np.exp(np.array(logged["action_log_prob"]))
        weights, returns = [], []
        for e in np.unique(episode):
            steps = episode == e
            weights.append(np.prod(ratio[steps]))
            returns.append(np.sum(gamma ** np.arange(steps.sum()) * reward[steps]))
        weights, returns = np.array(weights), np.array(returns)
        assert results["estimates"]["is"][name]["value"] == pytest.approx(np.mean(weights * returns), rel=1e-4, abs=1e-6)
        if weights.sum() > 0:
            assert results["estimates"]["wis"][name]["value"] == pytest.approx(np.sum(weights * returns) / weights.sum(), rel=1e-4)


def test_the_deterministic_planners_true_value_is_its_own_episode_from_each_logged_start(results):
    """Second path through the simulator: the nearest-frontier planner run from each logged (world, reset seed)."""
    config, gamma = results["config"], results["config"]["gamma"]
    returns = []
    for start in results["starts"]:
        env = ExplorationEnv(config["env_name"], world_seed=start["world"], **config["env"])
        episode = run_episode(env, candidate_policy(NearestFrontierPolicy()), seed=start["reset_seed"])
        reward = episode[keys.NEXT, keys.REWARD][:, 0].double().numpy()
        returns.append(np.sum(gamma ** np.arange(len(reward)) * reward))
    assert results["true_values"]["nearest-frontier"] == pytest.approx(np.mean(returns), rel=1e-5)


def test_bad_method_is_one_line_and_exit_2(tmp_path):
    result = subprocess.run([sys.executable, str(ROOT / "recipes" / "ope_exploration.py"), "methods=[is,magic]", f"output_dir={tmp_path / 'x'}"],
                            capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        "ope_exploration: error: methods: methods must be a non-empty list of "
        "['mc', 'is', 'pdis', 'dr', 'wis', 'wpdis', 'wdr', 'fqe', 'dualdice', 'bestdice'], got unknown ['magic']"]
    assert not (tmp_path / "x" / "results.json").exists()


@pytest.mark.parametrize("override", ["worlds=true", "episodes_per_world=1.5", "processes=true", "gamma=true"])
def test_counts_and_gamma_must_be_numbers_not_yaml_booleans(override: str) -> None:
    """YAML's ``true`` is an int to Python: as a count or a discount it is an error naming the key, not 1."""
    from omegaconf import OmegaConf

    from opere_rl.errors import OpereError

    sys.path.insert(0, str(ROOT / "recipes"))
    import ope_exploration

    cfg = OmegaConf.merge(OmegaConf.load(ROOT / "recipes" / "ope_exploration.yaml"), OmegaConf.from_dotlist([override]))
    key = "gamma" if override.startswith("gamma") else "config"
    with pytest.raises(OpereError, match=f"^{key}: "):
        ope_exploration.check_config(cfg)
