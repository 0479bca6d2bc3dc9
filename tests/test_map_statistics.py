"""What the map image shows without a learned encoder (opere_rl.mapping.map_classes,
opere_rl.predictors.map_statistics and MapStatisticsPredictor), against pixel-by-pixel loops and fits
whose answer is known; and simulate_in_worlds against run_episode on each world's own env."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from opere_rl import keys
from opere_rl.envs import BehaviourPolicy, ExplorationEnv, TargetPolicy
from opere_rl.envs.rollout import candidate_policy, run_episode
from opere_rl.envs.simulate import WorldEpisode, simulate_in_worlds
from opere_rl.mapping import MAP_COLOURS, map_classes
from opere_rl.predictors import MAP_STATISTICS_NAMES, CoverageOnlyPredictor, MapStatisticsPredictor, map_statistics
from tests.test_predictors import trajectories

PALETTE = np.array(list(MAP_COLOURS.values()), dtype=np.uint8)  # [classes, 3]


def painted(classes: np.ndarray) -> np.ndarray:
    """uint8 [..., 3, M, M]: the map image of class indices [..., M, M] in MAP_COLOURS' palette."""
    return np.moveaxis(PALETTE[classes], -1, -3).copy()


def test_map_classes_inverts_the_palette_and_takes_the_nearest_colour() -> None:
    classes = np.random.default_rng(0).integers(0, len(MAP_COLOURS), size=(3, 8, 8))
    image = painted(classes)
    assert (map_classes(image) == classes).all() and (map_classes(image[0]) == classes[0]).all()
    noisy = np.clip(image.astype(np.int16) + np.random.default_rng(1).integers(-6, 7, image.shape), 0, 255).astype(np.uint8)
    assert (map_classes(noisy) == classes).all()
    with pytest.raises(ValueError, match=r"\[\.\.\., 3, M, M\]"):
        map_classes(image[:, :2])


def test_map_statistics_against_a_pixel_loop() -> None:
    rng = np.random.default_rng(2)
    classes = rng.integers(0, len(MAP_COLOURS), size=(5, 9, 9))
    stats = map_statistics(torch.from_numpy(painted(classes)), chunk=2).numpy()  # chunks of 2 images: 3 chunks
    assert stats.shape == (5, len(MAP_STATISTICS_NAMES)) == (5, 11)
    names = list(MAP_COLOURS)
    for image, row in zip(classes, stats):
        rings = {0: [], 1: [], 2: []}
        for r in range(9):
            for c in range(9):
                distance = np.hypot(r - 4.0, c - 4.0) / 4.5  # from the centre pixel, over the half-width
                rings[0 if distance < 1 / 3 else 1 if distance < 2 / 3 else 2].append(image[r, c])
        expected = [np.mean(image == k) for k in range(len(names))]
        for name in ("frontier", "unknown"):
            expected += [np.mean(np.array(rings[i]) == names.index(name)) for i in range(3)]
        np.testing.assert_allclose(row, expected, rtol=0, atol=1e-12)
    assert map_statistics(torch.zeros(0, 3, 9, 9, dtype=torch.uint8)).shape == (0, 11)


def with_maps(data, frontier_share: np.ndarray) -> None:
    """Give each row a 12 × 12 map image whose outer ring holds ``frontier_share`` of frontier pixels (the rest unknown)."""
    size, n = 12, len(frontier_share)
    radius = np.hypot(*(np.mgrid[:size, :size] - 5.5)) / 6
    outer = np.flatnonzero(radius.ravel() >= 2 / 3)
    classes = np.zeros((n, size * size), dtype=np.int64)
    for i, share in enumerate(frontier_share):
        classes[i, outer[: int(round(share * len(outer)))]] = list(MAP_COLOURS).index("frontier")
    data[keys.MAP_IMAGE] = torch.from_numpy(painted(classes.reshape(n, size, size)))


def test_map_statistics_predictor_finds_a_return_the_map_image_decides() -> None:
    """Returns that are 30 × the outer ring's frontier share: Map-statistics fits them (on held-out
    episodes too); Coverage-only, which does not see the map image, cannot."""
    lengths = [20] * 12
    share = np.random.default_rng(3).integers(0, 10, sum(lengths)) / 10
    rows = torch.cumsum(torch.tensor([0] + lengths), 0)
    data = trajectories(lengths, torch.from_numpy(30.0 * share))
    with_maps(data, share)
    train, test = data[: int(rows[9])], data[int(rows[9]):]
    truth = test.get(keys.MC_RETURN)[:, 0].double()
    ours, blind = MapStatisticsPredictor(folds=3).fit(train), CoverageOnlyPredictor(folds=3).fit(train)
    assert ours.feature_names[-11:] == list(MAP_STATISTICS_NAMES)
    assert float(((ours.predict(test) - truth) ** 2).mean()) < 0.05 * float(truth.var())
    assert float(((blind.predict(test) - truth) ** 2).mean()) > 0.5 * float(truth.var())


def test_as_many_folds_as_episodes_is_leave_one_episode_out() -> None:
    data = trajectories([6, 4, 7, 5], seed=4)
    loo, folded = CoverageOnlyPredictor().fit(data), CoverageOnlyPredictor(folds=4).fit(data)
    assert loo.cv_errors == pytest.approx(folded.cv_errors, rel=1e-12) and loo.alpha == folded.alpha
    assert CoverageOnlyPredictor(folds=2).fit(data).cv_errors != pytest.approx(loo.cv_errors)
    with pytest.raises(ValueError, match="folds"):
        CoverageOnlyPredictor(folds=1)


def test_map_statistics_predictor_names_a_missing_map_image() -> None:
    from opere_rl.errors import OpereError

    with pytest.raises(OpereError, match="map_image"):
        MapStatisticsPredictor().fit(trajectories([4, 4]))


def test_simulate_in_worlds_is_run_episode_in_each_world_whatever_the_processes() -> None:
    behaviour = BehaviourPolicy(7)
    behaviour.reset(0)
    tasks = [WorldEpisode(11, behaviour, 3), WorldEpisode(12, TargetPolicy(), 4), WorldEpisode(11, TargetPolicy(), 5)]
    common = dict(env_kwargs=dict(camera_size=16, map_size=16, max_steps=12), gamma=0.9, progress=False)
    one = simulate_in_worlds("mine", tasks, processes=1, **common)
    two = simulate_in_worlds("mine", tasks, processes=2, keep=(keys.EPISODE, keys.MAP_IMAGE, keys.MC_RETURN), **common)
    for index, (task, a, b) in enumerate(zip(tasks, one, two)):
        env = ExplorationEnv("mine", world_seed=task.world_seed, camera_size=16, map_size=16, max_steps=12)
        direct = run_episode(env, candidate_policy(task.policy), seed=task.seed)
        assert torch.equal(a[keys.ACTION], direct[keys.ACTION]) and torch.equal(a[keys.MAP_IMAGE], direct[keys.MAP_IMAGE])
        assert set(b.keys()) == {keys.EPISODE, keys.MAP_IMAGE, keys.MC_RETURN}
        assert (a[keys.EPISODE] == index).all() and torch.equal(a[keys.MC_RETURN], b[keys.MC_RETURN])
        reward = direct[keys.NEXT, keys.REWARD][:, 0].double().numpy()
        by_hand = [sum(0.9 ** k * r for k, r in enumerate(reward[t:])) for t in range(len(reward))]
        np.testing.assert_allclose(a[keys.MC_RETURN][:, 0].numpy(), by_hand, rtol=1e-5, atol=1e-5)
    assert not torch.equal(one[0][keys.MAP_IMAGE][-1], one[1][keys.MAP_IMAGE][-1])  # two worlds, two maps
