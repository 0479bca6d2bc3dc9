"""The choice of online setting on validation data (opere_rl.online.pick_online_setting, used by
recipes/opere_mc_td.py and recipes/real_logs.py)."""

from __future__ import annotations

import pytest

from opere_rl.online import pick_online_setting

SCORES = {"none": 0.200, "lr 1e-4, head": 0.185, "lr 1e-3, all": 0.150}  # overall validation NRMSE


def test_the_lowest_setting_that_beats_none_by_the_margin():
    assert pick_online_setting(SCORES, 0.05) == "lr 1e-3, all"
    assert pick_online_setting(SCORES, 0.30) == "none"  # 0.150 > 0.200 × 0.70: no setting gains 30 %
    assert pick_online_setting(SCORES, 0.0) == "lr 1e-3, all"


def test_a_setting_worse_than_none_on_one_validation_episode_is_not_kept():
    """lr 1e-3 wins overall on a large gain in one episode but blows up in the other: the safe runner-up is
    kept where it also beats none by the margin (0.185 ≤ 0.19), none where it does not."""
    per_episode = {"none": [0.30, 0.10], "lr 1e-4, head": [0.28, 0.09], "lr 1e-3, all": [0.12, 0.18]}
    assert pick_online_setting(SCORES, 0.05, per_episode) == "lr 1e-4, head"
    assert pick_online_setting(SCORES, 0.10, per_episode) == "none"  # 0.185 > 0.18: the runner-up gains too little
    assert pick_online_setting(SCORES, 0.05, {**per_episode, "lr 1e-3, all": [0.12, 0.10]}) == "lr 1e-3, all"  # a tie is no worse


def test_bad_margins_and_missing_episodes_are_errors():
    with pytest.raises(ValueError, match=r"min_gain must be in \[0, 1\)"):
        pick_online_setting(SCORES, 1.0)
    with pytest.raises(ValueError):  # one setting scored on fewer episodes than none
        pick_online_setting(SCORES, 0.05, {"none": [0.3, 0.1], "lr 1e-4, head": [0.2], "lr 1e-3, all": [0.1, 0.1]})
    assert pick_online_setting({"lr 1e-4, head": 0.3, "lr 1e-3, all": 0.2}, 0.05) == "lr 1e-3, all"  # no "none" to beat
