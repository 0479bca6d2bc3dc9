"""Neural FQE and DICE for :func:`~opere_rl.ope.estimate`: small MLPs trained on the logged steps.

Observations are int64 indices (one-hot encoded over 0 .. max index seen) or
float features (flattened). Training is deterministic by seed: networks are
initialised and minibatches drawn under ``seed`` without touching torch's
global RNG. The fitted model is then held fixed across the bootstrap
resamples (as for a given ``q_function``): the intervals leave out the
training's own variance (a cheaper approximation than refitting per resample;
for FQE the interval reflects only the sampling of the initial states).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn

from opere_rl.keys import (
    ACTION, ACTION_VALUE, CANDIDATE_MASK, DICE_NU, DICE_ZETA, DONE, NEXT, OBSERVATION, REWARD, STEP, TARGET_ACTION_PROBS, TERMINATED,
)
from opere_rl.objectives.dice import DICE_VARIANTS, DICELoss
from opere_rl.objectives.fqe import FQELoss
from opere_rl.data.episodes import episode_of_step, step_in_episode
from opere_rl.ope.keys import OPEKeys
from opere_rl.seeding import seeded


@dataclass(frozen=True)
class NeuralTraining:
    """The training budget and model of the neural estimators.

    Args:
        steps: gradient steps.
        batch_size: steps per minibatch (drawn with replacement).
        lr: Adam's learning rate.
        hidden: width of the MLPs' two hidden layers.
        target_update_period: FQE copies its target network every this many steps.
    """

    steps: int = 4000
    batch_size: int = 256
    lr: float = 1e-3
    hidden: int = 64
    target_update_period: int = 100


class _Encoder:
    """Observations -> float features [M, F]: one-hot for int64 indices, flattened floats otherwise."""

    def __init__(self, *observations: torch.Tensor):
        self.n_classes = int(max(int(o.max()) for o in observations)) + 1 if observations[0].dtype == torch.int64 else None

    def __call__(self, observation: torch.Tensor) -> torch.Tensor:
        if self.n_classes is not None:
            return nn.functional.one_hot(observation.reshape(-1), self.n_classes).float()
        return observation.reshape(observation.shape[0], -1).float()


def _mlp(in_features: int, out_features: int, hidden: int) -> nn.Module:
    return nn.Sequential(nn.Linear(in_features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, out_features))


def training_data(
    data: TensorDictBase, probs: torch.Tensor, next_probs: torch.Tensor, lengths: torch.Tensor, keys: OPEKeys
) -> tuple[TensorDict, _Encoder]:
    """The steps [N] as the losses read them (float ``observation`` features, target probabilities at s and s'), and the encoder."""
    next_data = data.get(keys.next)
    obs = data.get(keys.observation).as_subclass(torch.Tensor).cpu()
    next_obs = next_data.get(keys.observation).as_subclass(torch.Tensor).cpu()
    encoder = _Encoder(obs, next_obs)
    reward = data.get(keys.next_reward).as_subclass(torch.Tensor).cpu().reshape(-1, 1).float()
    terminated = data.get(keys.next_terminated).as_subclass(torch.Tensor).cpu().reshape(-1, 1).bool()
    steps = TensorDict(
        {
            OBSERVATION: encoder(obs),
            ACTION: data.get(keys.action).as_subclass(torch.Tensor).cpu().reshape(-1),
            STEP: step_in_episode(lengths),
            TARGET_ACTION_PROBS: probs.float(),
            NEXT: {
                OBSERVATION: encoder(next_obs),
                TARGET_ACTION_PROBS: next_probs.float(),
                REWARD: reward,
                DONE: terminated,
                TERMINATED: terminated,
            },
        },
        batch_size=[data.shape[0]],
    )
    if CANDIDATE_MASK in data.keys():
        steps.set(CANDIDATE_MASK, data.get(CANDIDATE_MASK).cpu())
        steps.set((NEXT, CANDIDATE_MASK), next_data.get(CANDIDATE_MASK).cpu())
    return steps, encoder


def _train(loss: nn.Module, steps: TensorDict, training: NeuralTraining, generator: torch.Generator, update: Callable[[], None]) -> None:
    """``training.steps`` Adam steps on the sum of the loss's ``loss_*`` entries over random minibatches.

    The learning rate decays to 0 on a cosine schedule, which damps the
    oscillation of DICE's gradient descent–ascent around its saddle point.
    """
    optimiser = torch.optim.Adam(loss.parameters(), lr=training.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimiser, training.steps)
    for _ in range(training.steps):
        batch = steps[torch.randint(steps.shape[0], (training.batch_size,), generator=generator)]
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimiser.zero_grad()
        total.backward()
        optimiser.step()
        schedule.step()
        update()


def fit_fqe(steps: TensorDict, encoder: _Encoder, gamma: float, training: NeuralTraining, seed: int):
    """A Q function (observation [M, ...], action [M]) -> Q [M], trained with :class:`~opere_rl.objectives.FQELoss`."""
    n_actions = steps.get(TARGET_ACTION_PROBS).shape[-1]
    with seeded(seed):
        net = _mlp(steps.get(OBSERVATION).shape[-1], n_actions, training.hidden)
    q_network = TensorDictModule(net, in_keys=[OBSERVATION], out_keys=[ACTION_VALUE])
    loss = FQELoss(q_network, gamma=gamma, hard_update_period=training.target_update_period)
    _train(loss, steps, training, torch.Generator().manual_seed(seed), loss.update_target)

    def q_function(observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            return net(encoder(observation.cpu())).gather(-1, action.cpu()[:, None]).squeeze(-1)

    return q_function


def dice_estimator(
    method: str, steps: TensorDict, lengths: torch.Tensor, gamma: float, training: NeuralTraining, seed: int
) -> Callable[[torch.Tensor], torch.Tensor]:
    """The neural DICE estimate on episode weights [B, E] -> [B], with ζ trained once by :class:`~opere_rl.objectives.DICELoss`.

    BestDICE: Σ_e c_e Σ_t ζ r / Σ_e c_e Σ_t ζ (1 − γ'); DualDICE: Σ_e c_e Σ_t ζ r / Σ_e c_e T_e.
    """
    n_actions = steps.get(TARGET_ACTION_PROBS).shape[-1]
    features = steps.get(OBSERVATION).shape[-1]
    with seeded(seed):
        nu = TensorDictModule(_mlp(features, n_actions, training.hidden), in_keys=[OBSERVATION], out_keys=[DICE_NU])
        zeta = TensorDictModule(_mlp(features, n_actions, training.hidden), in_keys=[OBSERVATION], out_keys=[DICE_ZETA])
    loss = DICELoss(nu, zeta, gamma=gamma, **DICE_VARIANTS[method])
    loss.fit_first_step_share(steps)  # the initial term unbiased for any batch
    _train(loss, steps, training, torch.Generator().manual_seed(seed), lambda: None)
    with torch.no_grad():
        correction = loss.correction(steps).squeeze(-1).double()
    episode = episode_of_step(lengths)
    reward = steps.get((NEXT, "reward")).squeeze(-1).double()
    if method == "bestdice":
        mass = correction * (1.0 - loss.discount(steps.get(NEXT)).squeeze(-1).double())  # n = 1 − γ', as the loss ends steps
    else:
        mass = torch.ones_like(correction)
    numerator = torch.zeros(len(lengths), dtype=torch.float64).index_add_(0, episode, correction * reward)
    denominator = torch.zeros(len(lengths), dtype=torch.float64).index_add_(0, episode, mass)
    return lambda weights: (weights @ numerator) / (weights @ denominator)
