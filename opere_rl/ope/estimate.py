"""``estimate``: the policy value of a target policy from logged episodes, with errors and bootstrap intervals.

Every method estimates the same quantity, the expected discounted return
from the initial-state distribution E_π[Σ_t γ^t r_t]. The standard error is
analytic (sample std / sqrt(n) over episodes) for the mean-type estimators
(``mc``, ``is``, ``pdis``, ``dr``, and ``fqe`` from a given Q model) and the
bootstrap std for the others; the
interval is the percentile bootstrap over episodes for every method.

The tabular DICE estimators solve the regularised DICE Lagrangian over the
empirical MDP with the settings of :data:`~opere_rl.objectives.DICE_VARIANTS`
(ζ unconstrained: BestDICE's ζ ≥ 0 is not imposed) and report E_D[ζ r];
see :func:`opere_rl.ope.tabular.dice_saddle_point`. At those settings
(α_Q = 0) DualDICE equals tabular FQE; BestDICE equals it where the data visit
every pair the target policy reaches, and differs where they do not (its
normalisation E_D[ζ (1 − γ')] = 1 moves the unvisited pairs' mass onto the
visited ones).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import ReplayBuffer

from opere_rl.errors import OpereError
from opere_rl.objectives import DICE_VARIANTS
from opere_rl.ope import importance, tabular as tab
from opere_rl.ope.bootstrap import bootstrap_estimates, bootstrap_weights, percentile_interval, standard_error
from opere_rl.ope.collected import contiguous_episodes
from opere_rl.data.episodes import discounted_returns, episode_mask, episode_of_step, first_steps, pad_episodes
from opere_rl.ope.keys import OPEKeys
from opere_rl.ope.neural import NeuralTraining, dice_estimator, fit_fqe, training_data

OLD_LOG_PROB = "sample_log_prob"
MEAN_METHODS = ("mc", "is", "pdis", "dr")  # and ``fqe`` from a given Q model
WEIGHTED_METHODS = ("wis", "wpdis", "wdr")
TABULAR_METHODS = ("fqe", "dualdice", "bestdice")
#: The doubly robust methods: importance weights around a Q model of the target policy.
MODEL_METHODS = ("dr", "wdr")
METHODS = MEAN_METHODS + WEIGHTED_METHODS + TABULAR_METHODS

#: A Q model for ``dr``/``wdr``: (observation [M, ...], action int64 [M]) -> Q(observation, action) [M] (or [M, 1]).
QFunction = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
#: An estimator on episode weights: float64 [B, E] -> estimates [B].
Estimator = Callable[[torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class OPEResult:
    """A policy-value estimate: the value, its standard error, a bootstrap interval, the number of episodes.

    ``resamples`` holds the estimate on each bootstrap resample of the
    episodes; the same data and ``seed`` draw the same resamples for every
    policy, so they pair up across policies (what :func:`opere_rl.ope.select` uses).
    """

    value: float
    stderr: float
    ci_low: float
    ci_high: float
    n_episodes: int
    resamples: tuple[float, ...] = field(default=(), repr=False, compare=False)


def estimate(
    data: TensorDictBase | ReplayBuffer,
    target_policy: Callable[[TensorDictBase], TensorDictBase | None],
    *,
    method: str,
    gamma: float,
    seed: int = 0,
    tabular: bool = False,
    n_bootstrap: int = 200,
    confidence: float = 0.95,
    q_function: QFunction | None = None,
    neural: NeuralTraining | None = None,
    keys: OPEKeys = OPEKeys(),
    complete_episodes: bool = False,
) -> OPEResult:
    """Estimate E_π[Σ_t γ^t r_t] of ``target_policy`` from the logged episodes in ``data``.

    Args:
        data: logged steps: flat [N] in the key contract (an episode id per
            step), TorchRL collector output as collected (any batch shape,
            episodes by ``("collector", "traj_ids")``, ended by the done,
            terminated or truncated flag under ``keys.next``), or a replay buffer holding either (read in
            time order; see :func:`opere_rl.ope.collected.contiguous_episodes`).
            Whichever key names the episodes (``keys.episode``, e.g.
            ``("collector", "traj_ids")``, or the collector's), an episode with
            no end flag at its last step is still running and is left out with
            a warning, unless ``complete_episodes``.
            Reads ``keys.reward`` (under ``keys.next``, float [N, 1]) and, by method, ``keys.action``
            (indices [N] or one-hot [N, K]), ``keys.action_log_prob`` (the
            behaviour log-probability [N], ``"sample_log_prob"`` where absent;
            IS-type methods), ``keys.observation`` and ``keys.terminated`` and
            the sub-TensorDict ``keys.next`` (tabular methods: int64 state
            indices, or one-hot rows, in ``observation`` and its next value).
        target_policy: a TensorDict module (or a callable taking a TensorDict)
            giving action probabilities [N, K] (see :func:`target_action_probs`:
            ``keys.action_probs``, a distribution, ``probs`` or ``logits``); called on a shallow
            copy of ``data`` (and of ``data[keys.next]`` for the tabular methods),
            so ``data`` is left unchanged.
        method: ``mc`` (mean discounted return; on-policy data), ``is``, ``wis``,
            ``pdis``, ``wpdis``, ``dr``, ``wdr``, ``fqe`` (exact tabular FQE with
            ``tabular=True``; else the direct method, the mean over episodes of
            Σ_a π(a|s_0) Q(s_0, a) of a given ``q_function``, or of an MLP trained
            with :class:`~opere_rl.objectives.FQELoss` when ``neural`` is given),
            ``dualdice``, ``bestdice`` (with ``tabular=True`` the exact saddle point of their Lagrangian,
            ζ unconstrained, on the empirical MDP; else an MLP
            correction trained with :class:`~opere_rl.objectives.DICELoss`, which
            needs ``neural``).
        gamma: discount factor in [0, 1].
        seed: seed of the bootstrap resampling and of the neural training.
        tabular: the observations are int64 state indices: enables ``fqe``/DICE and
            makes ``dr``/``wdr`` use the tabular FQE Q (fitted on all the data)
            unless ``q_function`` is given.
        n_bootstrap: number of bootstrap resamples of the episodes.
        confidence: coverage of the percentile interval.
        q_function: the Q model of ``dr``/``wdr`` and non-tabular ``fqe``:
            (observation [M, ...], action int64 [M]) -> Q [M]; called once on every
            (step, action) pair it needs. One model serves one target policy.
        neural: the training budget of the neural ``fqe``/DICE estimators and, without
            ``q_function``, of ``dr``/``wdr``'s Q model (an FQE MLP of this target policy,
            trained on ``data``) (:class:`~opere_rl.ope.neural.NeuralTraining`: ``steps``,
            ``batch_size``, ``lr``, ...); they read ``keys.observation`` (int64 indices,
            one-hot encoded, or float features), ``keys.terminated`` and ``keys.next``.
        keys: the keys to read.
        complete_episodes: every episode in ``data`` is complete, whether or not
            an end flag marks its last step (data cut at a time limit without a
            truncated flag, or with no end flags at all): none is left out.

    The Q model of ``dr``/``wdr``/non-tabular ``fqe`` (given or trained), the
    neural DICE correction and the behaviour propensities are held fixed across
    bootstrap resamples (the errors leave out the model's own fitting error); the
    tabular estimators are refitted on each.
    The policy and ``q_function`` run on the data's device; the estimators run
    on the CPU in float64.

    Examples:
        >>> import math
        >>> import torch
        >>> from tensordict import TensorDict
        >>> g = torch.Generator().manual_seed(0)
        >>> n = 2000  # one-step episodes of a 2-armed bandit (means 0 and 1), uniform behaviour
        >>> action = torch.randint(0, 2, (n,), generator=g)
        >>> data = TensorDict({"action": action, "action_log_prob": torch.full((n,), math.log(0.5)),
        ...     "episode": torch.arange(n),
        ...     "next": {"reward": action.float().unsqueeze(-1), "done": torch.ones(n, 1, dtype=torch.bool)}}, [n])
        >>> target = lambda td: td.set(("target", "action_probs"), torch.tensor([[0.2, 0.8]]).expand(td.shape[0], 2))
        >>> result = estimate(data, target, method="wis", gamma=1.0)
        >>> round(result.value, 1), result.ci_low < 0.8 < result.ci_high, result.n_episodes
        (0.8, True, 2000)
    """
    _check_arguments(method, gamma, tabular, n_bootstrap, confidence, neural)
    data, lengths = contiguous_episodes(
        data, episode_key=keys.episode, next_key=keys.next, end_flags=keys.end_flags, complete_episodes=complete_episodes
    )
    estimator, terms = _estimator(method, data, target_policy, lengths, gamma, tabular, q_function, keys, neural, seed)
    n_episodes = len(lengths)
    value = float(estimator(torch.ones(1, n_episodes, dtype=torch.float64))[0])
    weights = bootstrap_weights(n_episodes, n_bootstrap, torch.Generator().manual_seed(seed))
    resampled = bootstrap_estimates(estimator, weights)
    stderr = standard_error(terms) if terms is not None else float(resampled.std())
    ci_low, ci_high = percentile_interval(resampled, confidence)
    return OPEResult(
        value=value, stderr=stderr, ci_low=ci_low, ci_high=ci_high, n_episodes=n_episodes, resamples=tuple(resampled.tolist())
    )


def target_action_probs(
    target_policy: Callable[[TensorDictBase], TensorDictBase | None], data: TensorDictBase, key: NestedKey
) -> torch.Tensor:
    """float64 [N, K]: the target policy's action probabilities on ``data`` [N] (run on a shallow copy).

    Read, in this order, from what the policy writes at ``key``; from its
    distribution (``get_dist``, e.g. a ``ProbabilisticActor`` as it is); or from
    the ``"probs"`` or ``"logits"`` it writes. Only keys the policy wrote count
    for ``probs`` and ``logits`` (the data's own, the behaviour policy's, are not read).
    """
    inputs = data.copy()
    with torch.no_grad():
        if hasattr(target_policy, "get_dist") and not _writes(target_policy, key):
            probs = target_policy.get_dist(inputs).probs
        else:
            output = target_policy(inputs)
            probs = _written_probs(data, inputs if output is None else output, key)
    probs = probs.as_subclass(torch.Tensor).detach().cpu().to(torch.float64)
    if probs.ndim != 2 or probs.shape[0] != data.shape[0]:
        raise OpereError(f"the target policy's action probabilities must be [N, K] = [{data.shape[0]}, K], got {list(probs.shape)}")
    return probs


def _writes(policy: Callable, key: NestedKey) -> bool:
    """Whether a TensorDict module declares ``key`` among its ``out_keys``."""
    return key in getattr(policy, "out_keys", ())


def _written_probs(data: TensorDictBase, output: object, key: NestedKey) -> torch.Tensor:
    """Probabilities [N, K] from a policy's output: ``key``, ``"probs"`` or softmaxed ``"logits"`` it wrote, or a distribution."""
    if isinstance(output, torch.distributions.Distribution):
        return output.probs
    if not isinstance(output, TensorDictBase):
        raise OpereError(f"the target policy returned {type(output).__name__}: it must write action probabilities into the TensorDict")
    before = data.keys(include_nested=True)
    present = output.keys(include_nested=True)
    written = [k for k in (key, "probs", "logits") if k in present and (k == key or k not in before or output.get(k) is not data.get(k))]
    if not written:
        raise OpereError(
            f"the target policy did not write {key!r}, 'probs' or 'logits' and has no get_dist: it must give the action "
            "probabilities [N, K]"
        )
    probs = output.get(written[0])
    return probs.softmax(-1) if written[0] == "logits" else probs


def log_importance_ratios(probs: torch.Tensor, action: torch.Tensor, behaviour_log_prob: torch.Tensor) -> torch.Tensor:
    """float64 [N]: log π(a|s) − log μ(a|s) from target probabilities [N, K], actions [N], behaviour log-probs [N]."""
    return probs.gather(-1, action[:, None]).squeeze(-1).log() - behaviour_log_prob.to(torch.float64)


def _estimator(
    method: str,
    data: TensorDictBase,
    target_policy: Callable,
    lengths: torch.Tensor,
    gamma: float,
    tabular: bool,
    q_function: QFunction | None,
    keys: OPEKeys,
    training: NeuralTraining | None,
    seed: int,
) -> tuple[Estimator, torch.Tensor | None]:
    """The method's estimator on episode weights, and its per-episode terms [E] for a mean-type method (else None)."""
    if method == "mc":
        return _mean(discounted_returns(pad_episodes(_column(data, keys.next_reward, torch.float64), lengths), gamma))
    probs = target_action_probs(target_policy, data, keys.action_probs)
    if training is not None and not tabular and q_function is None and method in (*TABULAR_METHODS, *MODEL_METHODS):
        next_probs = target_action_probs(target_policy, data.get(keys.next), keys.action_probs)
        steps, encoder = training_data(data, probs, next_probs, lengths, keys)
        if method in ("dualdice", "bestdice"):
            return dice_estimator(method, steps, lengths, gamma, training, seed), None
        q_function = fit_fqe(steps, encoder, gamma, training, seed)  # fqe's direct method, dr's and wdr's model of this policy
    if method == "fqe" and not tabular:
        first = first_steps(lengths)
        return _mean(_model_values(data[first], probs[first], None, gamma, q_function, method, keys)[1])
    if method in TABULAR_METHODS:
        return _tabular_estimator(method, _table(data, target_policy, probs, lengths, keys), gamma), None
    model = None
    if method in MODEL_METHODS:
        table = _table(data, target_policy, probs, lengths, keys) if tabular and q_function is None else None
        model = tuple(pad_episodes(x, lengths) for x in _model_values(data, probs, table, gamma, q_function, method, keys))
    reward = pad_episodes(_column(data, keys.next_reward, torch.float64), lengths)
    log_ratio = pad_episodes(_log_ratios(data, probs, keys), lengths)
    return _importance_estimator(method, reward, log_ratio, episode_mask(lengths), model, gamma)


def _importance_estimator(
    method: str,
    reward: torch.Tensor,
    log_ratio: torch.Tensor,
    mask: torch.Tensor,
    model: tuple[torch.Tensor, torch.Tensor] | None,
    gamma: float,
) -> tuple[Estimator, torch.Tensor | None]:
    """An IS-family estimator on padded episodes [E, T]; ``model`` is (Q̂(s_t, a_t), V̂(s_t)) for ``dr``/``wdr``."""
    if method == "is":
        return _mean(importance.is_returns(reward, log_ratio, mask, gamma))
    if method == "pdis":
        return _mean(importance.pdis_returns(reward, log_ratio, mask, gamma))
    if method == "dr":
        return _mean(importance.dr_returns(reward, log_ratio, mask, *model, gamma))
    if method == "wis":
        return (lambda weights: importance.wis(reward, log_ratio, mask, gamma, weights)), None
    if method == "wpdis":
        return (lambda weights: importance.wpdis(reward, log_ratio, mask, gamma, weights)), None
    return (lambda weights: importance.wdr(reward, log_ratio, mask, *model, gamma, weights)), None


def _mean(terms: torch.Tensor) -> tuple[Estimator, torch.Tensor]:
    """The weighted mean of per-episode ``terms`` [E] as an estimator, with the terms."""
    return (lambda weights: importance.weighted_mean(terms, weights)), terms


class _Table(NamedTuple):
    """The logged steps as a table: compact state indices and the target policy per state."""

    state: torch.Tensor  # int64 [N]
    action: torch.Tensor  # int64 [N]
    reward: torch.Tensor  # float64 [N]
    next_state: torch.Tensor  # int64 [N]
    terminated: torch.Tensor  # bool [N]
    first: torch.Tensor  # bool [N]
    episode: torch.Tensor  # int64 [N], episode index 0 .. E-1
    n_episodes: int
    policy: torch.Tensor  # float64 [S, K]


def _table(
    data: TensorDictBase, target_policy: Callable, probs: torch.Tensor, lengths: torch.Tensor, keys: OPEKeys
) -> _Table:
    """The steps of ``data`` as a :class:`_Table`; state indices are renumbered 0 .. S-1 over the states seen."""
    next_data = data.get(keys.next)
    state = _state_index(data, keys.observation)
    next_state = _state_index(next_data, keys.observation)
    seen, compact = torch.unique(torch.cat([state, next_state]), return_inverse=True)
    next_probs = target_action_probs(target_policy, next_data, keys.action_probs)
    policy = probs.new_zeros(len(seen), probs.shape[-1])
    policy[compact] = torch.cat([probs, next_probs])
    policy = policy / policy.sum(-1, keepdim=True).clamp(min=torch.finfo(policy.dtype).tiny)  # float32 rows sum to 1 ± 1e-7
    return _Table(
        state=compact[: len(state)],
        action=_actions(data, probs.shape[-1], keys),
        reward=_column(data, keys.next_reward, torch.float64),
        next_state=compact[len(state) :],
        terminated=_column(data, keys.next_terminated, torch.bool),
        first=first_steps(lengths),
        episode=episode_of_step(lengths),
        n_episodes=len(lengths),
        policy=policy,
    )


def _empirical_mdp(table: _Table, weights: torch.Tensor) -> tab.EmpiricalMDP:
    """The empirical MDP of ``table`` under episode weights [B, E]."""
    return tab.empirical_mdp(
        table.state,
        table.action,
        table.reward,
        table.next_state,
        table.terminated,
        table.first,
        weights[:, table.episode],
        n_states=table.policy.shape[0],
        n_actions=table.policy.shape[1],
    )


def _tabular_fqe_value(table: _Table, gamma: float, weights: torch.Tensor) -> torch.Tensor:
    """[B]: tabular FQE's value from the initial distribution under episode weights [B, E]."""
    mdp = _empirical_mdp(table, weights)
    return tab.initial_value(mdp, tab.tabular_fqe(mdp, table.policy, gamma), table.policy)


def _tabular_q(table: _Table, gamma: float) -> torch.Tensor:
    """float64 [S, K]: tabular FQE's Q on all the data."""
    mdp = _empirical_mdp(table, torch.ones(1, table.n_episodes, dtype=torch.float64))
    return tab.tabular_fqe(mdp, table.policy, gamma)[0]


def _tabular_dice_value(table: _Table, gamma: float, variant: str, weights: torch.Tensor) -> torch.Tensor:
    """[B]: the tabular saddle point of DICE ``variant``'s Lagrangian (ζ unconstrained) under episode weights [B, E]."""
    settings = {k: float(v) for k, v in DICE_VARIANTS[variant].items() if k != "positive_zeta"}
    return tab.dice_saddle_point(_empirical_mdp(table, weights), table.policy, gamma, **settings).value


def _tabular_estimator(method: str, table: _Table, gamma: float) -> Estimator:
    """The tabular method's estimator on episode weights."""
    if method == "fqe":
        return lambda weights: _tabular_fqe_value(table, gamma, weights)
    return lambda weights: _tabular_dice_value(table, gamma, method, weights)


def _model_values(
    data: TensorDictBase,
    probs: torch.Tensor,
    table: _Table | None,
    gamma: float,
    q_function: QFunction | None,
    method: str,
    keys: OPEKeys,
) -> tuple[torch.Tensor, torch.Tensor]:
    """float64 [N] each: Q̂(s_t, a_t) and V̂(s_t) = Σ_a π(a|s_t) Q̂(s_t, a), from ``q_function`` or the tabular FQE Q."""
    n_steps, n_actions = probs.shape
    action = _actions(data, n_actions, keys)
    if table is not None:
        q_all = _tabular_q(table, gamma)[table.state]
    elif q_function is not None:
        observation = data.get(keys.observation).as_subclass(torch.Tensor)
        all_actions = torch.arange(n_actions, device=observation.device).repeat(n_steps)
        with torch.no_grad():
            q_all = q_function(observation.repeat_interleave(n_actions, dim=0), all_actions)
        q_all = q_all.reshape(n_steps, n_actions).cpu().to(torch.float64)
    else:
        raise OpereError(
            f"{method} needs a Q model: pass q_function=(observation, action) -> Q values (e.g. a fitted "
            "FQE network), tabular=True for int64 state-index observations (the tabular FQE Q) or "
            "neural=NeuralTraining(...) to train one"
        )
    return q_all.gather(-1, action[:, None]).squeeze(-1), (probs * q_all).sum(-1)


def _log_ratios(data: TensorDictBase, probs: torch.Tensor, keys: OPEKeys) -> torch.Tensor:
    """float64 [N]: log π(a|s) − log μ(a|s); OpereError if the behaviour propensities are missing or not finite."""
    log_prob_key = keys.action_log_prob
    if log_prob_key not in data.keys(include_nested=True) and OLD_LOG_PROB in data.keys():
        log_prob_key = OLD_LOG_PROB  # TorchRL's name before action_log_prob
    if log_prob_key not in data.keys(include_nested=True):
        raise OpereError(
            f"the data has no logged propensities ({keys.action_log_prob!r}, the behaviour policy's log-probability "
            "of each logged action), which importance-sampling methods need: fit a behaviour policy to the data by "
            "behaviour cloning (e.g. torchrl.objectives.BCLoss) and store its log-probability of each logged action "
            f"as {keys.action_log_prob!r}"
        )
    behaviour = _column(data, log_prob_key, torch.float64)
    if not torch.isfinite(behaviour).all():
        raise OpereError(f"{log_prob_key!r} has non-finite values: a logged action must have positive behaviour probability")
    return log_importance_ratios(probs, _actions(data, probs.shape[-1], keys), behaviour)


def _actions(data: TensorDictBase, n_actions: int, keys: OPEKeys) -> torch.Tensor:
    """int64 [N]: the logged actions (indices, or one-hot [N, K]); OpereError if they are not indices into the K target probabilities."""
    action = data.get(keys.action).as_subclass(torch.Tensor).cpu().reshape(data.shape[0], -1)
    action = _one_hot_to_index(action, n_actions)
    if action.shape[1] != 1 or action.dtype != torch.int64:
        raise OpereError(f"{keys.action!r} must be int64 action indices [N], got {action.dtype} {list(action.shape)}")
    action = action.squeeze(1)
    if len(action) and (action.min() < 0 or action.max() >= n_actions):
        raise OpereError(f"{keys.action!r} has indices outside 0 .. {n_actions - 1} (the target policy gives {n_actions} probabilities)")
    return action


def _one_hot_to_index(values: torch.Tensor, n: int) -> torch.Tensor:
    """[N, n] one-hot rows (any dtype, exactly one 1 each) -> int64 [N, 1]; other tensors unchanged."""
    if values.ndim != 2 or values.shape[1] != n or n == 1:
        return values
    ones, zeros = values == 1, values == 0
    if not ((ones | zeros).all() and (ones.sum(-1) == 1).all()):
        return values
    return ones.to(torch.int64).argmax(-1, keepdim=True)


def _state_index(data: TensorDictBase, key: NestedKey) -> torch.Tensor:
    """int64 [N]: tabular state indices read from ``key``; OpereError unless int64 with one index per step."""
    state = data.get(key).as_subclass(torch.Tensor).cpu()
    if state.ndim == 2 and state.shape[1] > 1:
        state = _one_hot_to_index(state, state.shape[1])
    if state.dtype != torch.int64 or state.numel() != data.shape[0]:
        raise OpereError(f"tabular methods need int64 state indices [N] in {key!r}, got {state.dtype} {list(state.shape)}")
    return state.reshape(-1)


def _column(data: TensorDictBase, key: NestedKey, dtype: torch.dtype) -> torch.Tensor:
    """[N]: a one-value-per-step column of ``data`` (stored [N] or [N, 1]), as ``dtype``."""
    return data.get(key).as_subclass(torch.Tensor).cpu().reshape(data.shape[0]).to(dtype)


def _check_arguments(
    method: str, gamma: float, tabular: bool, n_bootstrap: int, confidence: float, training: NeuralTraining | None
) -> None:
    """ValueError on an unknown method, DICE with neither ``tabular`` nor ``neural``, or a bad gamma / bootstrap setting."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    if method in ("dualdice", "bestdice") and not tabular and training is None:
        raise ValueError(
            f"{method} needs tabular=True (int64 state-index observations) or neural=NeuralTraining(...) (a trained correction)"
        )
    if not 0.0 <= gamma <= 1.0:
        raise ValueError(f"gamma must be in [0, 1], got {gamma}")
    if n_bootstrap < 2:
        raise ValueError(f"n_bootstrap must be at least 2, got {n_bootstrap}")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
