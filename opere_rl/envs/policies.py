"""Exploration policies over candidate viewpoints, as plain callables and as
TensorDict modules.

A policy reads an observation's ``candidates`` float [..., K, F] (features in
:data:`opere_rl.keys.CANDIDATE_FEATURES` order) and ``candidate_mask`` bool
[..., K], and gives a distribution over the K candidates in which masked
candidates have probability exactly 0. Observations are mappings (dicts or
TensorDicts) holding those two keys as numpy arrays or torch tensors.

- :class:`FrontierPolicy`: the hand-crafted viewpoint score of a SubT-style
  frontier planner, softmaxed over the valid candidates.
- :class:`BehaviourPolicy`: a FrontierPolicy whose weights are redrawn every
  episode (the logged behaviour "kept changing").
- :class:`TargetPolicy`: a FrontierPolicy with a fixed, different weighting.
- :class:`NearestFrontierPolicy`: the greedy nearest-candidate planner.

:func:`as_tensordict_module` wraps any of them for off-policy estimators and
TorchRL collectors.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import InteractionType, TensorDictModuleBase, interaction_type
from tensordict.utils import NestedKey

from opere_rl.keys import (
    ACTION_LOG_PROB,
    CANDIDATE_FEATURES,
    CANDIDATE_MASK,
    CANDIDATES,
    NUM_CANDIDATE_FEATURES,
    TARGET_ACTION_PROBS,
)

_DISTANCE = CANDIDATE_FEATURES.index("distance")
_BEARING = CANDIDATE_FEATURES.index("bearing")
_FRONTIER = CANDIDATE_FEATURES.index("frontier_cells")
_UNSEEN = CANDIDATE_FEATURES.index("unseen_cells")
_CURRENT_GOAL = CANDIDATE_FEATURES.index("current_goal")

ArrayLike = np.ndarray | torch.Tensor


def _as_tensors(candidates: ArrayLike, mask: ArrayLike) -> tuple[torch.Tensor, torch.Tensor]:
    """float64 [..., K, F] candidates and bool [..., K] mask, checked; a ValueError naming what is wrong."""
    candidates = torch.as_tensor(candidates).to(torch.float64)
    mask = torch.as_tensor(mask, device=candidates.device).to(torch.bool)
    if candidates.ndim < 2 or candidates.shape[-1] != NUM_CANDIDATE_FEATURES:
        raise ValueError(f"{CANDIDATES!r} must be [..., K, {NUM_CANDIDATE_FEATURES}], got {list(candidates.shape)}")
    if mask.shape != candidates.shape[:-1]:
        raise ValueError(f"{CANDIDATE_MASK!r} must be {list(candidates.shape[:-1])} to match {CANDIDATES!r}, got {list(mask.shape)}")
    if not mask.any(dim=-1).all():
        raise ValueError(f"an observation has no valid candidate ({CANDIDATE_MASK!r} is all False): there is no action to take")
    return candidates, mask


class CandidatePolicy(ABC):
    """A distribution over an observation's valid candidates.

    Subclasses implement :meth:`_probs`; this class checks the inputs and
    gives probabilities, samples and log-probabilities.
    """

    @abstractmethod
    def _probs(self, candidates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """float64 [..., K] from checked candidates float64 [..., K, F] and mask bool [..., K]; 0 where masked."""

    def probs_of(self, candidates: ArrayLike, mask: ArrayLike) -> torch.Tensor:
        """float64 [..., K]: the action probabilities for candidates [..., K, F] and mask [..., K]."""
        return self._probs(*_as_tensors(candidates, mask))

    def probs(self, obs: Mapping) -> ArrayLike:
        """float64 [..., K]: the action probabilities; numpy for numpy inputs, else a tensor."""
        candidates = obs[CANDIDATES]
        probs = self.probs_of(candidates, obs[CANDIDATE_MASK])
        return probs.cpu().numpy() if isinstance(candidates, np.ndarray) else probs

    def __call__(self, obs: Mapping, rng: np.random.Generator | None = None) -> int:
        """The chosen candidate of one observation ([K, F]): sampled with ``rng``, or the most probable without.

        Ties in the most probable go to the lowest index.
        """
        probs = self.probs_of(obs[CANDIDATES], obs[CANDIDATE_MASK])
        if probs.ndim != 1:
            raise ValueError(f"a policy call takes one observation ([K, F] candidates), got a batch of shape {list(probs.shape[:-1])}")
        if rng is None:
            return int(torch.argmax(probs))
        return int(rng.choice(len(probs), p=probs.cpu().numpy()))

    def log_prob(self, obs: Mapping, action: int | ArrayLike) -> float | ArrayLike:
        """log π(action | obs): a float for one observation and an int action, else an array/tensor [...].

        A masked or out-of-range action is a ValueError.
        """
        candidates, mask = _as_tensors(obs[CANDIDATES], obs[CANDIDATE_MASK])
        actions = torch.as_tensor(action, device=mask.device).to(torch.int64)
        num_candidates = mask.shape[-1]
        if ((actions < 0) | (actions >= num_candidates)).any():
            raise ValueError(f"action {action} is out of range for {num_candidates} candidates")
        actions = torch.broadcast_to(actions, mask.shape[:-1])
        if not mask.gather(-1, actions[..., None]).all():
            raise ValueError(f"action {action} is a masked (invalid) candidate")
        log_prob = self._probs(candidates, mask).gather(-1, actions[..., None]).squeeze(-1).log()
        if log_prob.ndim == 0:
            return float(log_prob)
        return log_prob.cpu().numpy() if isinstance(obs[CANDIDATES], np.ndarray) else log_prob


@dataclass(frozen=True)
class FrontierWeights:
    """The weights of the viewpoint score (see :class:`FrontierPolicy`); all in score units per feature unit."""

    frontier: float = 1.0  # per log1p(frontier cells)
    unseen: float = 0.5  # per log1p(camera-unseen cells)
    distance: float = 0.25  # per metre to the viewpoint
    heading: float = 0.5  # per radian of heading change
    persistence: float = 2.0  # for the candidate that continues the current goal (``current_goal`` = 1)


#: The target policy's weighting: camera coverage first, travel cost hardly counts.
TARGET_WEIGHTS = FrontierWeights(frontier=0.5, unseen=1.0, distance=0.1, heading=0.1, persistence=2.0)


class FrontierPolicy(CandidatePolicy):
    """Softmax over the valid candidates of a SubT-style viewpoint score.

    score_k = w_frontier·log1p(frontier_cells_k) + w_unseen·log1p(unseen_cells_k)
              − w_distance·distance_k − w_heading·|bearing_k|
              + w_persistence·current_goal_k

    π(k) = exp(score_k / T) / Σ_{valid j} exp(score_j / T), and 0 for masked k.

    Args:
        weights: a :class:`FrontierWeights`, a dict of some of its fields, or
            None for the defaults.
        temperature: T > 0; small T approaches the greedy argmax.
    """

    def __init__(self, weights: FrontierWeights | Mapping[str, float] | None = None, temperature: float = 1.0):
        if temperature <= 0:
            raise ValueError(f"temperature must be positive, got {temperature}")
        self.weights = _frontier_weights(weights)
        self.temperature = float(temperature)

    def scores(self, candidates: torch.Tensor) -> torch.Tensor:
        """float64 [..., K]: the viewpoint scores of candidates float64 [..., K, F]."""
        w = self.weights
        return (
            w.frontier * torch.log1p(candidates[..., _FRONTIER])
            + w.unseen * torch.log1p(candidates[..., _UNSEEN])
            - w.distance * candidates[..., _DISTANCE]
            - w.heading * candidates[..., _BEARING].abs()
            + w.persistence * candidates[..., _CURRENT_GOAL]
        )

    def _probs(self, candidates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        logits = (self.scores(candidates) / self.temperature).masked_fill(~mask, -torch.inf)
        return torch.softmax(logits, dim=-1)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(weights={self.weights}, temperature={self.temperature})"


def _frontier_weights(weights: FrontierWeights | Mapping[str, float] | None) -> FrontierWeights:
    """``weights`` as a FrontierWeights; a ValueError naming unknown fields."""
    if weights is None:
        return FrontierWeights()
    if isinstance(weights, FrontierWeights):
        return weights
    unknown = set(weights) - {f.name for f in fields(FrontierWeights)}
    if unknown:
        raise ValueError(f"unknown frontier weights {sorted(unknown)}; known: {[f.name for f in fields(FrontierWeights)]}")
    return FrontierWeights(**{name: float(value) for name, value in weights.items()})


class BehaviourPolicy(FrontierPolicy):
    """A FrontierPolicy whose weights change from episode to episode.

    :meth:`reset` draws each weight as base · exp(spread · z), z ~ N(0, 1)
    independently (a log-normal around the base weighting, so signs never
    flip), from a generator seeded by (seed, episode_seed): the same pair
    always gives the same weights. The constructor draws episode 0's.

    Args:
        seed: the policy's seed.
        base: the median weights.
        spread: the standard deviation of the log of each weight.
        temperature: the softmax temperature.
    """

    def __init__(self, seed: int, *, base: FrontierWeights = FrontierWeights(), spread: float = 0.5, temperature: float = 1.0):
        if spread < 0:
            raise ValueError(f"spread must be >= 0, got {spread}")
        super().__init__(base, temperature)
        self.seed, self.base, self.spread = int(seed), base, float(spread)
        self.reset(0)

    def reset(self, episode_seed: int) -> FrontierWeights:
        """Draw (and return) the weights of the episode ``episode_seed``."""
        rng = np.random.default_rng([self.seed, int(episode_seed)])
        base = asdict(self.base)
        factors = np.exp(self.spread * rng.standard_normal(len(base)))
        self.weights = FrontierWeights(**{name: value * float(f) for (name, value), f in zip(base.items(), factors)})
        return self.weights


class TargetPolicy(FrontierPolicy):
    """The policy to evaluate: a FrontierPolicy with the fixed :data:`TARGET_WEIGHTS`."""

    def __init__(self, temperature: float = 0.5):
        super().__init__(TARGET_WEIGHTS, temperature)


class NearestFrontierPolicy(CandidatePolicy):
    """The greedy planner: the valid candidate that continues the current goal where one does
    (``current_goal`` = 1), else the nearest (ties: the lowest index), with probability 1."""

    def _probs(self, candidates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        distance = candidates[..., _DISTANCE].masked_fill(~mask, torch.inf)
        distance = distance.masked_fill(mask & (candidates[..., _CURRENT_GOAL] > 0.5), -torch.inf)
        nearest = torch.argmin(distance, dim=-1, keepdim=True)
        return torch.zeros_like(distance).scatter_(-1, nearest, 1.0)


class PolicyModule(TensorDictModuleBase):
    """A :class:`CandidatePolicy` as a TensorDict module (see :func:`as_tensordict_module`)."""

    def __init__(
        self,
        policy: CandidatePolicy,
        *,
        in_keys: Sequence[NestedKey],
        out_key: NestedKey,
        action_key: NestedKey | None,
        log_prob_key: NestedKey,
        generator: torch.Generator | None,
    ):
        super().__init__()
        if len(in_keys) != 2:
            raise ValueError(f"in_keys must name the candidates and their mask, got {in_keys}")
        self.policy = policy
        self.in_keys = list(in_keys)
        self.out_keys = [out_key] if action_key is None else [out_key, action_key, log_prob_key]
        self.generator = generator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        candidates_key, mask_key = self.in_keys
        candidates = tensordict.get(candidates_key)
        probs = self.policy.probs_of(candidates, tensordict.get(mask_key))
        tensordict.set(self.out_keys[0], probs.to(torch.float32))
        if len(self.out_keys) == 3:
            action = self._choose(probs)
            log_prob = probs.gather(-1, action[..., None]).squeeze(-1).log()
            tensordict.set(self.out_keys[1], action)
            tensordict.set(self.out_keys[2], log_prob.to(torch.float32))
        return tensordict

    def _choose(self, probs: torch.Tensor) -> torch.Tensor:
        """int64 [...]: a sample per row of probs [..., K], or the argmax under a non-random interaction type."""
        if interaction_type() not in (None, InteractionType.RANDOM):
            return torch.argmax(probs, dim=-1)
        flat = probs.reshape(-1, probs.shape[-1])
        return torch.multinomial(flat, 1, generator=self.generator).reshape(probs.shape[:-1])


def as_tensordict_module(
    policy: CandidatePolicy,
    *,
    in_keys: Sequence[NestedKey] = (CANDIDATES, CANDIDATE_MASK),
    out_key: NestedKey = TARGET_ACTION_PROBS,
    action_key: NestedKey | None = None,
    log_prob_key: NestedKey = ACTION_LOG_PROB,
    generator: torch.Generator | None = None,
) -> PolicyModule:
    """Wrap ``policy`` as a TensorDict module.

    It reads candidates float [..., K, F] and their mask bool [..., K] from
    ``in_keys`` and writes the action probabilities float32 [..., K] to
    ``out_key``. With ``action_key`` (e.g. ``"action"``, for a TorchRL
    collector) it also writes an action int64 [...] there and its
    log-probability float32 [...] to ``log_prob_key``: sampled (with
    ``generator``) by default and under ``InteractionType.RANDOM``, the most
    probable under any other interaction/exploration type (e.g.
    ``DETERMINISTIC``). A row without a valid candidate is a ValueError.
    """
    return PolicyModule(policy, in_keys=in_keys, out_key=out_key, action_key=action_key, log_prob_key=log_prob_key, generator=generator)
