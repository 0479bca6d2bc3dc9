"""recipes/ope_gym.py end to end, small: a 4-env collector on FrozenLake, exact DP values, every estimator, selection."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "recipes"))

import ope_gym_utils as U  # noqa: E402


def test_exact_value_by_dp_matches_monte_carlo_on_the_env():
    """The DP value from the env's table against returns of the policy run in gymnasium itself (a second path)."""
    import gymnasium as gym
    from omegaconf import OmegaConf

    env_cfg = OmegaConf.create({"name": "FrozenLake-v1", "kwargs": {"map_name": "4x4", "is_slippery": True}, "max_steps": None})
    P, initial, horizon = U.table(env_cfg)
    policy = np.tile([0.15, 0.15, 0.55, 0.15], (16, 1))  # lean right
    exact = U.exact_value(P, initial, policy, 0.95, horizon)
    env = gym.make("FrozenLake-v1", map_name="4x4", is_slippery=True)
    rng = np.random.default_rng(0)
    returns = []
    for episode in range(4000):
        s, _ = env.reset(seed=episode)
        total, discount, done = 0.0, 1.0, False
        while not done:
            s, r, terminated, truncated, _ = env.step(int(rng.choice(4, p=policy[s])))
            total += discount * r
            discount *= 0.95
            done = terminated or truncated
        returns.append(total)
    returns = np.array(returns)
    assert abs(returns.mean() - exact) < 4 * returns.std() / np.sqrt(len(returns))


def test_recipe_runs_small(tmp_path):
    out = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    result = subprocess.run(
        [sys.executable, str(ROOT / "recipes" / "ope_gym.py"), "frames=8000", "frames_per_batch=2000", "n_bootstrap=50",
         f"output_dir={out}"],
        capture_output=True, text=True, env=env, cwd=ROOT, timeout=600,
    )
    assert result.returncode == 0, result.stderr[-3000:]
    results = json.loads((out / "results.json").read_text())
    methods = results["config"]["methods"]
    assert set(results["estimates"]) == set(methods) == set(results["metrics"])
    truth = results["exact_values"]
    assert list(truth.values()) == sorted(truth.values())  # more greedy, more value
    # consistent estimators on one small sample (errors correlated across methods): near the truth, mostly covering it
    inside = []
    for method in ("fqe", "dualdice", "bestdice", "wis", "wpdis", "dr", "wdr"):
        for name, r in results["estimates"][method].items():
            assert abs(r["value"] - truth[name]) <= 2 * (r["ci_high"] - r["ci_low"]) + 1e-3, (method, name, r, truth[name])
            inside.append(r["ci_low"] <= truth[name] <= r["ci_high"])
    assert sum(inside) >= len(inside) / 2
    assert results["metrics"]["fqe"]["spearman"]["value"] > 0.8
    assert "| exact (DP) |" in (out / "results.md").read_text()
    assert (out / "figures" / "selection.png").stat().st_size > 1000
    assert "truth in CI" in result.stdout
