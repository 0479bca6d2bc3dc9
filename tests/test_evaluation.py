"""The evaluation protocols (opere_rl.evaluation): each protocol's mission layout, and closed-loop missions
flown by a scorer with and without online adaptation, on the real default value module."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.envs.policies import NearestFrontierPolicy
from opere_rl.envs.simulate import episode_seed
from opere_rl.envs.sites import SITE_SPECS, mission_seeds, site_world
from opere_rl.envs.splits import world_seeds
from opere_rl.envs.value_planning import Scorer, value_scorer, with_mission_time
from opere_rl.evaluation import (
    TRANSFER_TEST_SEED_OFFSET, closed_loop_mission, online_transition, site_layout, time_to_coverage, transfer_layout,
)
from opere_rl.modules import make_value_ensemble
from opere_rl.online import OnlineTDAdapter

SITE_COUNTS = dict(behaviour_missions=12, validation_missions=2, test_missions=4, closed_loop_missions=4)


def reset_seeds(missions: list[tuple]) -> set[int]:
    """Every env.reset seed a split's missions use (mission i of (world, policy, count, seed): episode_seed(seed, i))."""
    return {episode_seed(seed, i) for _, _, count, seed in missions for i in range(count)}


@pytest.mark.parametrize("run", [0, 1, 7])
def test_a_site_layouts_test_missions_share_no_seed_with_anything_else(run: int) -> None:
    """At a site every split is simulated under its own reset seeds (:func:`mission_seeds`), the test split is the
    regret's, and the closed loop's starts are none of them: no test mission reaches training or any choice."""
    layout = site_layout("mine", run, **SITE_COUNTS)
    seeds = mission_seeds(run)
    assert layout.splits == {
        "train": [("site", "behaviour", 12, seeds["train"])],
        "validation": [("site", "target", 2, seeds["validation"])],
        "test": [("site", "target", 4, seeds["test"])],
    }
    assert layout.test_seed == seeds["test"] and layout.evaluation_world == "site"
    test = reset_seeds(layout.splits["test"])
    others = [reset_seeds(layout.splits["train"]), reset_seeds(layout.splits["validation"]), set(layout.closed_loop_seeds)]
    assert len(test) == 4 and len(layout.closed_loop_seeds) == 4
    for a, b in itertools.combinations([test, *others], 2):
        assert not a & b


def test_a_site_layouts_envs_are_the_site_at_its_budget() -> None:
    layout = site_layout("cave", 2, **SITE_COUNTS, camera_size=16, map_size=16)
    env, short = layout.env("site"), layout.env("site", max_steps=7)
    assert layout.horizon == layout.closed_loop_steps == SITE_SPECS["cave"].budget == env.max_steps
    assert short.max_steps == 7 and not env.random_start
    np.testing.assert_array_equal(env.world.occupied, site_world("cave", 2).occupied)
    assert env.observation_space[keys.PIXELS].shape == (3, 16, 16)
    assert layout.record["budget"] == 100 and layout.record["starts"] == "fixed"
    random = site_layout("cave", 2, **SITE_COUNTS, starts="random", budget=40)
    assert random.env("site").random_start and random.horizon == random.env("site").max_steps == 40
    with pytest.raises(ValueError, match="starts"):
        site_layout("cave", 2, **SITE_COUNTS, starts="anywhere")


def test_a_transfer_layout_lists_disjoint_worlds_and_the_plan_only_where_given(tmp_path) -> None:
    counts = {"train": 3, "validation": 1, "test": 2}
    layout = transfer_layout("room", 4, worlds=counts, episodes=(1, 1, 2), max_steps=50, closed_loop_steps=30,
                             closed_loop_seed=11)
    worlds = world_seeds(4, counts)
    held_out = 4 + TRANSFER_TEST_SEED_OFFSET
    assert layout.splits == {
        "train": [(w, "behaviour", 1, 4) for w in worlds["train"]],
        "validation": [(w, "target", 1, held_out) for w in worlds["validation"]],
        "test": [(w, "target", 2, held_out) for w in worlds["test"]],
    }
    assert layout.evaluation_world == worlds["test"][0] and layout.closed_loop_seeds == [11]
    assert layout.horizon == 50 and layout.closed_loop_steps == 30 and layout.record["kth"] is None
    env = layout.env(worlds["test"][1], max_steps=9)
    assert env.max_steps == 9 and env.world.name == f"room-{worlds['test'][1]}"
    with pytest.raises(ValueError, match="kth_plan"):
        layout.env("kth")
    plan = tmp_path / "50052749" / "occ_map.npy"
    plan.parent.mkdir()
    with_plan = transfer_layout("room", 4, worlds=counts, episodes=(1, 1, 2), max_steps=50, closed_loop_steps=30,
                                closed_loop_seed=11, kth_plan=str(plan), kth_episodes=3)
    assert with_plan.splits["kth"] == [("kth", "target", 3, held_out)] and with_plan.record["kth"] == "50052749"


def test_time_to_coverage_counts_steps_to_the_first_crossing() -> None:
    assert time_to_coverage([0.7, 0.8], 0.7, step_s=0.5) == 0.0
    assert time_to_coverage([0.1, 0.69, 0.7, 0.6], 0.7, step_s=2.0) == 4.0
    assert time_to_coverage([0.1, 0.2, 0.3, 0.4, 0.5], 0.7, step_s=0.5) == 2.0  # censored at 4 steps of 0.5 s


def nearest_scorer() -> Scorer:
    return Scorer(lambda observation, lookahead: np.asarray(NearestFrontierPolicy().probs(observation)), needs_lookahead=False)


def test_a_closed_loop_mission_records_the_coverage_the_env_reports() -> None:
    """The nearest-frontier planner over a corridor site's first 12 steps: the series are the env's own coverage
    after each step of a second, hand-driven run of the same planner and seed (the planner is deterministic),
    and the areas and the time to 70 % follow from them."""
    layout = site_layout("corridor", 0, **SITE_COUNTS)
    env = layout.env("site", max_steps=12)
    out = closed_loop_mission(env, nearest_scorer(), seed=layout.closed_loop_seeds[0])
    replay = layout.env("site", max_steps=12)
    observation, info = replay.reset(seed=layout.closed_loop_seeds[0])
    lidar, camera = [info["lidar_coverage"]], [info["camera_coverage"]]
    policy = NearestFrontierPolicy()
    for _ in range(12):
        observation, _, terminated, truncated, info = replay.step(int(np.argmax(policy.probs(observation))))
        lidar.append(info["lidar_coverage"])
        camera.append(info["camera_coverage"])
        if terminated or truncated:
            break
    assert len(lidar) == 13 and out["lidar"] == pytest.approx(lidar) and out["camera"] == pytest.approx(camera)
    assert 0 < out["lidar"][0] < out["lidar"][-1] <= 1
    by_hand = sum((a + b) / 2 * env.step_dt_s for a, b in zip(lidar, lidar[1:]))
    assert out["lidar_auc"] == pytest.approx(by_hand)
    assert out["lidar_time_to_70"] == time_to_coverage(lidar, 0.7, env.step_dt_s)
    assert out["stalls"] == 0 and out["reversals"] >= 0


def test_a_closed_loop_mission_adapts_the_default_value_on_each_transition() -> None:
    """The default finite-horizon min-ensemble (MobileNetV3-Small encoders, 32 px) flies 5 steps of a mine site by
    its own value while adapting online: a TD update on every real transition (none skipped), its weights
    moved; at lr 0 they stay the offline ones. :func:`online_transition` carries the images and the
    mission's time left at s and s'."""
    layout = site_layout("mine", 0, **SITE_COUNTS, budget=5)
    value = make_value_ensemble(2, horizon=5, hidden=32, seed=0)
    value.eval()
    start = {k: v.clone() for k, v in value.state_dict().items()}
    adapter = OnlineTDAdapter(value, lr=1e-3, gamma=1.0)
    out = closed_loop_mission(layout.env("site"), value_scorer(adapter.module, stride_m=0.5), seed=layout.closed_loop_seeds[0],
                              adapter=adapter)
    assert len(out["lidar"]) == 6 and adapter.skipped == 0 and adapter.rollbacks == 0
    moved = [k for k, v in adapter.module.state_dict().items() if v.is_floating_point() and not torch.equal(v, start[k])]
    assert moved
    frozen = OnlineTDAdapter(make_value_ensemble(2, horizon=5, hidden=32, seed=0).eval(), lr=0.0, gamma=1.0)
    closed_loop_mission(layout.env("site"), value_scorer(frozen.module, stride_m=0.5), seed=layout.closed_loop_seeds[0],
                        adapter=frozen)
    for k, v in frozen.module.state_dict().items():
        if v.is_floating_point():
            torch.testing.assert_close(v, start[k], rtol=0, atol=0)
    env = layout.env("site")
    observation, _ = env.reset(seed=0)
    s = with_mission_time(observation, 5)
    s_next = with_mission_time(env.step(0)[0], 4)
    td = online_transition(s, s_next, 0.25, False, False)
    assert td.batch_size == torch.Size([1]) and set(td.keys()) == {keys.PIXELS, keys.MAP_IMAGE, keys.TIME_LEFT, keys.NEXT}
    assert td[keys.NEXT, keys.TIME_LEFT].item() == 4 and td[keys.NEXT, keys.REWARD].item() == 0.25
    assert not td[keys.NEXT, keys.DONE].item()
