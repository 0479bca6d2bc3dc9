"""The keys ``estimate`` and the estimators under it read: :class:`OPEKeys`, renamed the way TorchRL's ``set_keys`` does."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

from tensordict.utils import NestedKey

from opere_rl.keys import ACTION, ACTION_LOG_PROB, DONE, EPISODE, NEXT, OBSERVATION, REWARD, TARGET_ACTION_PROBS, TERMINATED, TRUNCATED


@dataclass(frozen=True)
class OPEKeys:
    """The keys ``estimate`` reads, named as the losses' ``_AcceptedKeys`` name them (defaults: :mod:`opere_rl.keys`).

    ``reward``, ``done``, ``terminated`` and ``truncated`` are read under
    ``next`` (which also holds the next observation), as TorchRL's losses read
    them; :meth:`set_keys` renames keys the way ``LossModule.set_keys`` does.

    >>> OPEKeys().set_keys(reward="gain", action_log_prob="sample_log_prob").next_reward
    ('next', 'gain')
    """

    observation: NestedKey = OBSERVATION
    action: NestedKey = ACTION
    action_log_prob: NestedKey = ACTION_LOG_PROB
    action_probs: NestedKey = TARGET_ACTION_PROBS
    episode: NestedKey = EPISODE
    reward: NestedKey = REWARD
    done: NestedKey = DONE
    terminated: NestedKey = TERMINATED
    truncated: NestedKey = TRUNCATED
    next: NestedKey = NEXT

    def set_keys(self, **kwargs: NestedKey) -> OPEKeys:
        """A copy with the named keys changed; ValueError on a name that is not a key."""
        unknown = sorted(set(kwargs) - {f.name for f in fields(self)})
        if unknown:
            raise ValueError(f"{unknown} are not keys of OPEKeys; known: {[f.name for f in fields(self)]}")
        return replace(self, **kwargs)

    @property
    def next_reward(self) -> NestedKey:
        return _under(self.next, self.reward)

    @property
    def next_terminated(self) -> NestedKey:
        return _under(self.next, self.terminated)

    @property
    def end_flags(self) -> tuple[NestedKey, ...]:
        """The flags under ``next`` that end an episode."""
        return (self.done, self.terminated, self.truncated)


def _under(prefix: NestedKey, key: NestedKey) -> NestedKey:
    prefix = (prefix,) if isinstance(prefix, str) else tuple(prefix)
    return (*prefix, key) if isinstance(key, str) else (*prefix, *key)
