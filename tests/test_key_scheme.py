"""One way to name keys: every loss's ``tensor_keys`` and ``OPEKeys`` name a key the same way, with the same
default, and every default is one of the key contract's (:mod:`opere_rl.keys`)."""

from __future__ import annotations

from dataclasses import fields

import pytest
import torch
from tensordict.nn import TensorDictModule

from opere_rl import keys, objectives
from opere_rl.ope.keys import OPEKeys

CONTRACT = {value for name, value in vars(keys).items() if name.isupper() and isinstance(value, (str, tuple))}
LOSSES = [getattr(objectives, name) for name in objectives.__all__ if name.endswith("Loss")]


def key_defaults(owner: type) -> dict[str, object]:
    """Field name -> default key of a loss's ``_AcceptedKeys`` (or of OPEKeys)."""
    accepted = owner if owner is OPEKeys else owner._AcceptedKeys
    return {f.name: f.default for f in fields(accepted)}


def naming_conflicts(owners: dict[str, dict[str, object]]) -> list[str]:
    """'name: owner=default, ...' for every key name two owners give different defaults, and every default
    outside the contract."""
    problems, seen = [], {}
    for owner, defaults in owners.items():
        for name, default in defaults.items():
            seen.setdefault(name, {})[owner] = default
            if default not in CONTRACT:
                problems.append(f"{owner}.{name} = {default!r} is not in opere_rl.keys")
    problems += [f"{name}: {by}" for name, by in seen.items() if len(set(map(repr, by.values()))) > 1]
    return problems


def test_losses_and_ope_keys_name_every_key_one_way():
    owners = {loss.__name__: key_defaults(loss) for loss in LOSSES} | {"OPEKeys": key_defaults(OPEKeys)}
    assert len(owners) == 8  # the seven losses and OPEKeys
    assert naming_conflicts(owners) == []
    shared = {name for defaults in owners.values() for name in defaults}
    assert {"action", "action_probs", "reward", "done", "terminated", "value"} <= shared


def test_the_check_finds_a_renamed_or_a_literal_default():
    owners = {"A": {"reward": keys.REWARD}, "B": {"reward": "gain"}, "C": {"value": keys.STATE_VALUE}}
    assert naming_conflicts(owners) == ["B.reward = 'gain' is not in opere_rl.keys", "reward: {'A': 'reward', 'B': 'gain'}"]


@pytest.mark.parametrize("loss_name", ["TD0ValueLoss", "FQELoss"])
def test_set_keys_renames_the_reward_by_the_shared_name(loss_name):
    """``set_keys(reward=...)`` means the same in a loss as in OPEKeys: the loss then reads the renamed key."""
    assert OPEKeys().set_keys(reward="gain").next_reward == ("next", "gain")
    if loss_name == "TD0ValueLoss":
        net = TensorDictModule(torch.nn.Linear(2, 1), in_keys=["observation"], out_keys=[keys.STATE_VALUE])
        loss = objectives.TD0ValueLoss(net, gamma=0.9)
    else:
        net = TensorDictModule(torch.nn.Linear(2, 3), in_keys=["observation"], out_keys=[keys.ACTION_VALUE])
        loss = objectives.FQELoss(net, gamma=0.9)
    loss.set_keys(reward="gain")
    assert ("next", "gain") in loss.in_keys and ("next", keys.REWARD) not in loss.in_keys
