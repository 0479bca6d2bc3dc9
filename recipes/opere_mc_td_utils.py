"""Pieces of the OPERE recipe (``opere_mc_td.py``), in TorchRL's ``sota-implementations`` shape: a run's
folder of stage outputs (:class:`RunFolder`), the ``make_*`` factories (environments, models, online
adapters, candidate scorers), training each estimator, predicting on the test episodes, decision
points and closed-loop missions.

Every function takes plain arguments (the config's sections) and the opere_rl
library does the work; this file only wires it the way the paper's
evaluation needs.
"""

from __future__ import annotations

import io
import json
import time
import zlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tensordict import TensorDict, TensorDictBase
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.atomic import write_atomic
from opere_rl.data import gather_rows
from opere_rl.envs import ExplorationEnv, World, expert_choice
from opere_rl.envs.lookahead import env_candidate_states
from opere_rl.envs.policies import CandidatePolicy, NearestFrontierPolicy
from opere_rl.envs.value_planning import (
    Scorer, ValueGuidedPlanner, best_valid, travel_steps, value_scorer, with_mission_time,
)
from opere_rl.envs.rollout import replay_states
from opere_rl.envs.simulate import episode_seed
from opere_rl.envs.sites import SITE_SPECS, mission_reset_seeds, mission_seeds, site_env, site_seed
from opere_rl.envs.splits import world_seeds
from opere_rl.errors import OpereError
from opere_rl.modules import (
    MinEnsembleValue, candidate_score_module, eval_mode,
    fit_time_baselines, make_value_ensemble, set_output_scale,
)
from opere_rl.objectives import BehaviourCloningLoss, DICELoss, DICE_VARIANTS, FQELoss, ISValueLoss, MCValueLoss
from opere_rl.objectives.bc import write_action_log_prob
from opere_rl.objectives.fqe import fqe_state_value
from opere_rl.metrics import nrmse, path_reversals, path_revisits
from opere_rl.online import OnlineTDAdapter
from opere_rl.messages import Pose2D
from opere_rl.predictors import COVERAGE_ONLY, POSE, TIME_ONLY, CoverageOnlyPredictor, TimeOnlyPredictor
from opere_rl.seeding import seeded
from opere_rl.training import OfflineTraining, module_device, train_choosing_epoch, train_offline
from shared_data import floor_plan_folder

IMAGE_KEYS = (keys.PIXELS, keys.MAP_IMAGE)


# ---- bookkeeping ---------------------------------------------------------------------------
def progress_bar(progress: bool, **kwargs) -> tqdm:
    """A transient tqdm bar, shown where ``progress`` is on (the recipe's ``progress`` setting)."""
    return tqdm(disable=not progress, leave=False, **kwargs)


def stage_seed(*parts: Any) -> int:
    """A seed for one stage of one run, a function of its name parts only (so a resumed run reseeds identically)."""
    return zlib.crc32("/".join(map(str, parts)).encode()) & 0x7FFFFFFF


#: The key that marks a numpy array (or scalar) in a saved stage output (see :func:`save_atomic`).
NUMPY_TAG = "__opere_numpy__"


def save_atomic(obj: Any, path: Path) -> None:
    """Write a stage output to a temporary file beside ``path``, flushed to disk, then moved into place.

    A ``.json`` path gets JSON. Any other path gets ``torch.save`` of a tree that
    :func:`load` reads back with ``torch.load(weights_only=True)`` (no code runs):
    ``None``, ``bool``, ``int``, ``float``, ``str``, ``torch.Tensor`` (dense,
    any dtype), numpy arrays and scalars of bool, int, uint8 or float dtypes
    (stored as tensors, tagged, and read back as numpy), and ``dict`` or
    ``OrderedDict`` (keys ``str``/``int``; a ``state_dict()`` is one),
    ``list`` and ``tuple`` of these. Anything else (a
    TensorDict, a dataclass, a module) is a ``TypeError`` naming its place in
    the tree: save its tensors or its ``state_dict()`` instead.

    Raises:
        OpereError: the file cannot be written (disk full, file size limit,
            permissions); nothing is left at ``path`` or beside it.
    """
    if path.suffix == ".json":
        data = json.dumps(obj, indent=1).encode()
    else:  # serialised in memory: torch's file writer turns a failed write into an opaque RuntimeError
        buffer = io.BytesIO()
        torch.save(_encode(obj, "output"), buffer)
        data = buffer.getvalue()
    try:
        write_atomic(path, data, sync=True)
    except OSError as error:
        raise OpereError(f"cannot write the stage output: {error.strerror or error}", path) from error


def load(path: Path) -> Any:
    """A stage output written by :func:`save_atomic`, read without running code from the file.

    Raises:
        OpereError: the file is not a stage output (tampered with, truncated, or
            holding anything but the types :func:`save_atomic` writes), naming it.
    """
    try:
        if path.suffix == ".json":
            return json.loads(path.read_bytes())
        return _decode(torch.load(path, map_location="cpu", weights_only=True))
    except Exception as error:  # whatever a damaged or foreign file makes the reader raise, it is bad input
        detail = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        raise OpereError(f"not a readable stage output ({type(error).__name__}: {detail[:200]}); delete it to recompute the stage", path) from error


def load_checkpoint(module: torch.nn.Module, path: Path) -> torch.nn.Module:
    """``module`` with the weights of the checkpoint at ``path`` (:func:`load`).

    Raises:
        OpereError: the file is unreadable, or holds the weights of another model (a folder written by
            another config or version of the recipe), naming it.
    """
    state = load(path)
    expected = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    found = {k: tuple(v.shape) for k, v in state.items()} if isinstance(state, dict) else {}
    if found != expected:  # checked before loading: load_state_dict would copy the matching part first
        missing, unexpected = sorted(expected.keys() - found.keys()), sorted(found.keys() - expected.keys())
        reshaped = sorted(k for k in expected.keys() & found.keys() if expected[k] != found[k])
        detail = "; ".join(f"{what}: {', '.join(names[:2])}{', ...' if len(names) > 2 else ''} ({len(names)})"
                           for what, names in (("missing", missing), ("unexpected", unexpected), ("other shapes", reshaped)) if names)
        raise OpereError(
            f"a checkpoint of another model ({detail or 'not a state dict'}); it was written by another config or "
            "version of the recipe: use a new output_dir or delete it to retrain", path,
        )
    module.load_state_dict(state)
    return module


def _encode(obj: Any, where: str) -> Any:
    """``obj`` with numpy arrays and scalars as tagged tensors; TypeError for any type :func:`save_atomic` does not take."""
    if obj is None or isinstance(obj, (bool, int, float, str)) and type(obj).__module__ == "builtins":
        return obj
    if isinstance(obj, torch.Tensor):
        if type(obj) not in (torch.Tensor, torch.nn.Parameter) or obj.layout != torch.strided:
            raise TypeError(f"{where}: {type(obj).__name__} ({obj.layout}) is not a plain dense tensor")
        return obj.detach()
    if isinstance(obj, (np.ndarray, np.generic)):
        array = np.asarray(obj)
        if array.dtype.kind not in "biuf" or array.dtype.kind == "u" and array.dtype != np.uint8:
            raise TypeError(f"{where}: numpy dtype {array.dtype} cannot be saved (bool, int, uint8 and float only)")
        return {NUMPY_TAG: torch.from_numpy(array.copy(order="C")), "scalar": isinstance(obj, np.generic)}
    if type(obj) in (list, tuple):
        return type(obj)(_encode(v, f"{where}[{i}]") for i, v in enumerate(obj))
    if type(obj) in (dict, OrderedDict):
        if NUMPY_TAG in obj:
            raise TypeError(f"{where}: the key {NUMPY_TAG!r} is reserved")
        out = type(obj)()
        for k, v in obj.items():
            if type(k) not in (str, int):
                raise TypeError(f"{where}: dict key {k!r} is not a str or an int")
            out[k] = _encode(v, f"{where}[{k!r}]")
        if hasattr(obj, "_metadata"):  # a state_dict's module versions (plain str/int dicts)
            out._metadata = obj._metadata
        return out
    raise TypeError(f"{where}: {type(obj).__module__}.{type(obj).__qualname__} cannot be saved as a stage output")


def _decode(obj: Any) -> Any:
    """The inverse of :func:`_encode`: tagged tensors back to numpy."""
    if isinstance(obj, dict):
        if NUMPY_TAG in obj:
            array = obj[NUMPY_TAG].numpy()
            return array[()] if obj["scalar"] else array
        out = type(obj)((k, _decode(v)) for k, v in obj.items())
        if hasattr(obj, "_metadata"):
            out._metadata = obj._metadata
        return out
    if isinstance(obj, (list, tuple)):
        return type(obj)(_decode(v) for v in obj)
    return obj


# ---- a run's folder and the process group ---------------------------------------------------------
def rank() -> int:
    """This process's rank under torchrun (0 without a process group)."""
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def barrier() -> None:
    """Wait for every rank (no-op without a process group)."""
    if dist.is_available() and dist.is_initialized():
        dist.barrier()


@dataclass
class RunFolder:
    """The folder ``path`` of one (environment, seed) run: stage outputs (:meth:`stage`) and checkpoints
    (:meth:`fitted`), each written atomically and reused when present, and the seconds each took."""

    path: Path
    env_name: str
    seed: int
    timings: dict[str, float] = field(default_factory=dict)

    def timed(self, name: str, compute: Callable[[], Any]) -> Any:
        """``compute()``, its seconds added to ``timings[name]``."""
        started = time.perf_counter()
        value = compute()
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - started
        return value

    def stage(self, name: str, compute: Callable[[], Any]) -> Any:
        """The stage's saved output, or ``compute()`` (under the stage's own seed) saved atomically first."""
        path = self.path / name
        if path.exists():
            return load(path)
        torch.manual_seed(stage_seed(self.env_name, self.seed, name))
        value = compute()
        save_atomic(value, path)
        return value

    def fitted(self, name: str, module: torch.nn.Module, fit: Callable[[torch.nn.Module], Any], seed: int) -> torch.nn.Module:
        """``module`` (eval mode) with the weights of its checkpoint ``checkpoints/<name>.pt``, or fitted by
        ``fit(module)`` under ``seed`` first (timed as ``"training: <name>"``; under torchrun every rank
        trains, rank 0 saves). A damaged or foreign checkpoint is an OpereError naming it."""
        path = self.path / "checkpoints" / f"{name}.pt"
        if path.exists():
            return load_checkpoint(module, path).eval()
        torch.manual_seed(seed)
        self.timed(f"training: {name}", lambda: fit(module))
        if rank() == 0:
            save_atomic({k: v.cpu() for k, v in module.state_dict().items()}, path)
        return module.eval()

    @property
    def curves_path(self) -> Path:
        return self.path / "checkpoints" / "validation_curves.json"

    def validation_curves(self) -> dict[str, list[float]]:
        """The validation NRMSE per epoch of each early-stopped model trained so far ({} before any)."""
        return load(self.curves_path) if self.curves_path.exists() else {}


def epoch_logger(logger: CSVLogger, env_name: str, seed: int, method: str) -> Callable[[int, dict[str, float]], None] | None:
    """The per-epoch CSV logging of one method's training (None on ranks > 0 under torchrun)."""
    if rank() > 0:
        return None

    def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
        for k, v in metrics.items():
            logger.log_scalar(f"{env_name}_seed{seed}_{method}_{k}", v, step=epoch)

    return on_epoch


# ---- shared data ------------------------------------------------------------------------------
def kth_plan(cfg, seed: int) -> str | None:
    """The run's real floor plan (``cfg.plans`` in turn by seed) under ``cfg.folder`` (None: the KTH
    plans of the shared data), or None where there are no plans or the plan's file is absent."""
    if not cfg.plans:
        return None
    path = floor_plan_folder(cfg.folder) / str(cfg.plans[seed % len(cfg.plans)]) / "occ_map.npy"
    return str(path) if path.is_file() else None


# ---- models --------------------------------------------------------------------------------
def fit_output_units(value: torch.nn.Module, data: TensorDictBase, target_key: str = keys.MC_RETURN) -> None:
    """Put ``value``'s outputs in the units of its regression targets ``data[target_key]``: a finite-horizon
    network's time baseline b(τ) and residual scale (:func:`~opere_rl.modules.fit_time_baselines`), else the
    targets' mean and std (:func:`target_scale`)."""
    targets = data.get(target_key)[:]
    if keys.TIME_LEFT in value.in_keys and fit_time_baselines(value, data.get(keys.TIME_LEFT)[:], targets):
        return
    set_output_scale(value, *target_scale(targets))


def candidate_network(model_cfg, out_key: str, seed: int, *, images: bool = True, scale: tuple[float, float] | None = None,
                      horizon: int | None = None):
    """Per-candidate scores [..., K] (FQE's Q, DICE's ν and ζ, a cloned policy's logits), outputs in ``scale`` units;
    finite-horizon over ``horizon`` steps where given (reads ``time_left``; fit its units with :func:`fit_output_units`)."""
    with seeded(seed):
        module = candidate_score_module(
            out_key, inputs=IMAGE_KEYS if images else (), hidden=model_cfg.hidden, pretrained=model_cfg.pretrained,
            horizon=horizon,
        )
    if scale is not None:
        set_output_scale(module, *scale)
    return module


def target_scale(targets: torch.Tensor) -> tuple[float, float]:
    """(mean, std) of regression targets, the output units every value and Q network is given
    (:class:`~opere_rl.modules.OutputScale`); std floored at 1e-3."""
    targets = targets.double()
    return float(targets.mean()), max(float(targets.std()), 1e-3) if targets.numel() > 1 else 1.0


def online_settings(online_cfg) -> dict[str, dict]:
    """The online adaptation settings to choose from on the validation worlds, by name: every learning rate
    of ``online_cfg.lr`` × ``trainable`` × ``anchor`` × ``lmbda`` (λ > 0: TD(λ) over the latest
    ``online_cfg.window`` transitions), lr 0 (no adaptation) once."""
    settings = {}
    for lr in online_cfg.lr:
        for trainable in online_cfg.trainable if lr > 0 else ["all"]:
            for anchor in online_cfg.anchor if lr > 0 else [0.0]:
                for lmbda in online_cfg.lmbda if lr > 0 else [0.0]:
                    name = "none" if lr == 0 else (f"lr {lr:g}, {trainable}" + (f", anchor {anchor:g}" if anchor else "")
                                                   + (f", λ {lmbda:g}" if lmbda else ""))
                    settings[name] = {"lr": float(lr), "trainable": str(trainable), "anchor": float(anchor), "lmbda": float(lmbda)}
    return settings


# ---- factories -------------------------------------------------------------------------------
def make_env(env_cfg, env_name: str, world: str | int, *, seed: int, kth_plan: str | None = None,
             max_steps: int | None = None) -> ExplorationEnv:
    """The environment of a procedural world seed ``world`` (an int) of kind ``env_name``, or, for
    ``world="kth"``, of the floor plan file ``kth_plan`` under world seed ``seed``; ``env_cfg``'s image
    sizes and episode length (``max_steps`` overrides it)."""
    common = dict(camera_size=env_cfg.camera_size, map_size=env_cfg.map_size, max_steps=max_steps or env_cfg.max_steps)
    if world == "kth":
        return ExplorationEnv(World.from_file(kth_plan), world_seed=seed, **common)
    return ExplorationEnv(env_name, world_seed=int(world), **common)


#: Test missions of the transfer protocol are simulated under seed + this (never a training seed).
TEST_SEED_OFFSET = 500_000


@dataclass(frozen=True)
class RunLayout:
    """Where one (environment, seed) run's missions happen, under either protocol.

    ``env(world, max_steps)`` makes the env of a world (``world``: a procedural world seed, ``"kth"``, or
    ``"site"``); ``splits`` holds each dataset's missions as ``(world, policy, count, simulation seed)``
    (``policy``: ``"behaviour"`` or ``"target"``; the training split may list several worlds);
    ``evaluation_world`` hosts the regret's decision points (replaying the test missions, simulated under
    ``test_seed``) and the closed loop, whose missions start from ``closed_loop_seeds`` and last
    ``closed_loop_steps``; ``horizon`` is the missions' budget (what ``time_left`` counts down from);
    ``record`` is what results.json keeps of the worlds.
    """

    protocol: str
    env: Callable[..., ExplorationEnv]
    horizon: int
    splits: dict[str, list[tuple[Any, str, int, int]]]
    evaluation_world: Any
    test_seed: int
    closed_loop_seeds: list[int]
    closed_loop_steps: int
    record: dict[str, Any]


def transfer_layout(cfg, env_name: str, seed: int) -> RunLayout:
    """Disjoint training, validation and test worlds (:func:`~opere_rl.envs.splits.world_seeds`), one behaviour
    episode set per training world, and a KTH plan where present: a building never seen. The first test world
    hosts regret and one closed-loop mission of ``closed_loop.steps``."""
    worlds, plan = world_seeds(seed, cfg.worlds), kth_plan(cfg.kth, seed)
    data = cfg.data
    splits = {
        "train": [(w, "behaviour", data.train_episodes, seed) for w in worlds["train"]],
        "validation": [(w, "target", data.validation_episodes, seed + TEST_SEED_OFFSET) for w in worlds["validation"]],
        "test": [(w, "target", data.test_episodes, seed + TEST_SEED_OFFSET) for w in worlds["test"]],
    }
    if plan is not None:
        splits["kth"] = [("kth", "target", cfg.kth.episodes, seed + TEST_SEED_OFFSET)]
    env = partial(make_env, cfg.env, env_name, seed=seed, kth_plan=plan)
    record = {**worlds, "kth": Path(plan).parent.name if plan else None}
    return RunLayout("transfer", env, cfg.env.max_steps, splits, worlds["test"][0], seed + TEST_SEED_OFFSET,
                     [stage_seed("closed_loop", seed)], cfg.closed_loop.steps, record)


def site_layout(cfg, env_name: str, seed: int) -> RunLayout:
    """The paper's protocol at run ``seed``'s site (:mod:`opere_rl.envs.sites`): behaviour missions from the site's
    start train, target-policy missions under seeds of their own validate and test, and the closed loop flies
    ``site.closed_loop_missions`` further missions there; every mission has the site's budget."""
    spec = SITE_SPECS[env_name]
    budget = int(cfg.site.budget or spec.budget)
    seeds, site = mission_seeds(seed), cfg.site
    splits = {
        "train": [("site", "behaviour", site.behaviour_missions, seeds["train"])],
        "validation": [("site", "target", site.validation_missions, seeds["validation"])],
        "test": [("site", "target", site.test_missions, seeds["test"])],
    }
    closed_loop = mission_reset_seeds(seed, {"closed_loop": site.closed_loop_missions})["closed_loop"]

    def env(world: Any, max_steps: int | None = None) -> ExplorationEnv:
        return site_env(env_name, seed, budget=max_steps or budget, random_start=site.starts == "random",
                        camera_size=cfg.env.camera_size, map_size=cfg.env.map_size)

    record = {"site": site_seed(seed), "size": dict(spec.world), "budget": budget, "missions": seeds, "starts": site.starts}
    return RunLayout("site", env, budget, splits, "site", seeds["test"], closed_loop, budget, record)


def run_layout(cfg, env_name: str, seed: int) -> RunLayout:
    """The run's layout under ``cfg.protocol``."""
    return (site_layout if cfg.protocol == "site" else transfer_layout)(cfg, env_name, seed)


#: Each model's checkpoint name (``checkpoints/<name>.pt``).
CHECKPOINTS = {"Ours": "ours", "single network": "single", "IS": "is", "FQE": "fqe", "DICE": "dice"}


def make_models(model_cfg, baselines_cfg, max_steps: int, seed: int, scale: tuple[float, float],
                device: torch.device) -> dict[str, torch.nn.Module]:
    """The untrained models by name (:data:`CHECKPOINTS`), initialised under ``seed``, on ``device``: the
    min-ensemble ("Ours"; finite-horizon over ``max_steps`` where ``model_cfg.time_left``), a single network
    like it, IS's ensemble (image-only), and the FQE and DICE losses (their networks' outputs in ``scale``;
    FQE's Q finite-horizon like Ours)."""
    m = model_cfg
    horizon = max_steps if m.time_left else None  # None: the paper's image-only network
    common = dict(hidden=m.hidden, pretrained=m.pretrained, seed=seed)
    models = {
        "Ours": make_value_ensemble(m.members, horizon=horizon, **common),
        "single network": make_value_ensemble(1, horizon=horizon, **common),
        "IS": make_value_ensemble(m.members, **common),
        "FQE": fqe_loss(m, baselines_cfg, seed, scale, horizon),
        "DICE": dice_loss(m, baselines_cfg, seed, scale),
    }
    return {name: module.to(device) for name, module in models.items()}


def make_adapter(value: MinEnsembleValue, setting: dict, online_cfg, gamma: float) -> OnlineTDAdapter:
    """The online adapter of ``value`` under one online ``setting`` ({"lr", "trainable", "anchor", "lmbda"}:
    :func:`online_settings`): TD(0), or TD(λ) over the latest ``online_cfg.window`` transitions where λ > 0."""
    lmbda = setting.get("lmbda", 0.0)  # folders written before TD(λ) was tried hold TD(0) settings
    return OnlineTDAdapter(value, lr=setting["lr"], gamma=gamma, updates_per_step=online_cfg.updates_per_step,
                           trainable=setting["trainable"], anchor=setting["anchor"],
                           window=online_cfg.window if lmbda > 0 else 1, lmbda=lmbda)


def make_scorers(models: dict, target: CandidatePolicy, stride_m: float) -> dict[str, Scorer]:
    """Candidate scorers by method: the frontier planners', the learned baselines' (IS's value at the state a
    candidate leads to; FQE's and DICE's Q) and the image-free predictors' (``stride_m``: metres a cycle)."""
    return {
        "Frontier": frontier_scorer(target),
        "Nearest-frontier": nearest_scorer(),
        "IS": value_scorer(models["IS"], stride_m),
        "FQE": q_scorer(models["FQE"]),
        "DICE": q_scorer(models["DICE"]),
        **{name: predictor_scorer(models[name], stride_m) for name in (TIME_ONLY, COVERAGE_ONLY, POSE) if name in models},
    }


def budget(train_cfg) -> OfflineTraining:
    return OfflineTraining(epochs=train_cfg.epochs, batch_size=train_cfg.batch_size, lr=train_cfg.lr)


# ---- data ----------------------------------------------------------------------------------
def policy_probs(policy: CandidatePolicy, candidates: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """π(·|s) float32 [N, K] of a candidate policy; rows without a valid candidate (episode ends) are 0."""
    valid = mask.any(-1)
    probs = torch.zeros(mask.shape, dtype=torch.float32)
    if valid.any():
        probs[valid] = policy.probs_of(candidates[valid], mask[valid]).float()
    return probs


def with_target_probs(data: TensorDictBase, policy: CandidatePolicy) -> TensorDictBase:
    """A shallow copy of ``data`` [N] with ``("target", "action_probs")`` at s and s' (what FQE, IS and DICE read)."""
    out = data.copy()
    out.set(keys.NEXT, data.get(keys.NEXT).copy())
    for root in (out, out.get(keys.NEXT)):
        root.set(keys.TARGET_ACTION_PROBS, policy_probs(policy, root.get(keys.CANDIDATES)[:], root.get(keys.CANDIDATE_MASK)[:]))
    return out


def batched_eval(module: torch.nn.Module, data: TensorDictBase, out_keys: tuple, batch_size: int = 64) -> TensorDict:
    """``module`` in eval mode under inference mode over ``data`` [N] in chunks (memmap rows read from
    their files: :func:`~opere_rl.data.gather_rows`) on the module's device; its ``out_keys`` [N, ...] on the CPU."""
    parts = []
    with torch.inference_mode(), eval_mode(module):
        device = module_device(module)
        for start in range(0, data.shape[0], batch_size):
            rows = torch.arange(start, min(start + batch_size, data.shape[0]))
            parts.append(module(gather_rows(data, rows).to(device)).select(*out_keys).cpu())
    return torch.cat(parts)


# ---- training --------------------------------------------------------------------------------
def train_mc(
    value: MinEnsembleValue, data: TensorDictBase, training: OfflineTraining, seed: int, log, name: str,
    validation: TensorDictBase | None = None, patience: int | None = None, progress: bool = False,
) -> list[float]:
    """Offline MC pre-training (every member on ``mc_return``), outputs in the returns' units.

    With ``validation`` data, early stopping on it (:func:`~opere_rl.training.train_choosing_epoch`): the
    ensemble's NRMSE against the validation episodes' MC returns is measured before training (epoch 0:
    for a finite-horizon value, its time baseline alone) and after each epoch, with BatchNorm statistics
    re-estimated over the training data first (precise BN, as eval mode will use them), and the weights
    of the best epoch are kept; with ``patience``, training stops once that many epochs in a row did not
    beat the best. Returns the NRMSE per epoch run, from 0 ([] without validation).
    """
    fit_output_units(value, data)
    loss = MCValueLoss(value)
    if validation is None:
        train_offline(loss, data, training, seed=seed, on_epoch=log, desc=name, progress=progress)
        scores: list[float] = []
    else:
        _, scores = train_choosing_epoch(loss, data, training, module=value, score=lambda: validation_nrmse(value, validation),
                                         seed=seed, patience=patience, on_epoch=log, progress=progress, desc=name)
    value.eval()
    return scores


def validation_nrmse(value: MinEnsembleValue, data: TensorDictBase) -> float:
    """NRMSE of the fixed ensemble's V(s) against ``mc_return`` on ``data`` (eval mode, then back as it was)."""
    return nrmse(ensemble_predictions(value, data)["value"], data.get(keys.MC_RETURN)[:, 0])


def train_is(value: MinEnsembleValue, data: TensorDictBase, model_cfg, training: OfflineTraining, cfg, seed: int, log,
             progress: bool = False) -> MinEnsembleValue:
    """The IS baseline as OPERE ran it: clone π_B from the logged actions, then regress V on the
    per-decision importance-weighted returns G_t (``ISValueLoss``'s targets over whole episodes)."""
    behaviour = candidate_network(model_cfg, keys.LOGITS, seed, images=False)
    bc_training = OfflineTraining(epochs=cfg.bc_epochs, batch_size=training.batch_size, lr=cfg.bc_lr)
    train_offline(
        BehaviourCloningLoss(behaviour), data.select(keys.CANDIDATES, keys.CANDIDATE_MASK, keys.ACTION), bc_training,
        seed=seed, desc="IS: clone π_B", progress=progress,
    )
    cloned = data.copy()
    write_action_log_prob(behaviour, cloned)
    targets = ISValueLoss(value, gamma=cfg.gamma, clip=cfg.is_clip, weight_clip=cfg.is_weight_clip).targets(cloned)
    cloned.set("is_return", targets)
    set_output_scale(value, *target_scale(targets))
    loss = MCValueLoss(value)
    loss.set_keys(mc_return="is_return")
    train_offline(loss, cloned, training, seed=seed, on_epoch=log, desc="IS", progress=progress)
    return value.eval()


def fqe_loss(model_cfg, cfg, seed: int, scale: tuple[float, float], horizon: int | None = None) -> FQELoss:
    """FQE with a per-candidate Q network (same encoders as the value ensemble); with a mission budget of
    ``horizon`` steps a finite-horizon Q(s, a, τ) = b(τ) + residual, 0 with no time left (its units fitted by
    :func:`train_fqe`), else outputs in ``scale`` units (the MC returns'). Its state dict is the checkpoint."""
    network = candidate_network(model_cfg, keys.ACTION_VALUE, seed, scale=None if horizon else scale, horizon=horizon)
    return FQELoss(network, gamma=cfg.gamma, tau=cfg.fqe_tau)


def train_fqe(loss: FQELoss, data: TensorDictBase, training: OfflineTraining, seed: int, log, progress: bool = False) -> FQELoss:
    """FQE's regression on ``data``; a finite-horizon Q first gets its b(τ) and residual units from ``data``'s
    MC returns (:func:`fit_output_units`), in the target network too, so that it starts as Time-only."""
    if keys.TIME_LEFT in loss.q_network.in_keys:
        fit_output_units(loss.q_network, data)
        loss.target_q_network_params.data.update_(loss.q_network_params.data)
    train_offline(loss, data, training, seed=seed, after_step=loss.update_target, on_epoch=log, desc="FQE", progress=progress)
    return loss.eval()


def dice_loss(model_cfg, cfg, seed: int, scale: tuple[float, float]) -> DICELoss:
    """DICE (``cfg.dice``: BestDICE by default) with per-candidate ν (a Q function: outputs in ``scale``
    units) and ζ (a density ratio around 1: unscaled) networks."""
    nu = candidate_network(model_cfg, keys.DICE_NU, seed, scale=scale)
    zeta = candidate_network(model_cfg, keys.DICE_ZETA, seed + 1)
    return DICELoss(nu, zeta, gamma=cfg.gamma, **DICE_VARIANTS[cfg.dice])


def train_dice(loss: DICELoss, data: TensorDictBase, training: OfflineTraining, cfg, seed: int, log, progress: bool = False) -> DICELoss:
    train_offline(loss, data, training, seed=seed, on_epoch=log, desc=f"DICE ({cfg.dice})", progress=progress)
    return loss.eval()


# ---- value predictions on test episodes ------------------------------------------------------
def ensemble_predictions(value: MinEnsembleValue, data: TensorDictBase) -> dict[str, torch.Tensor]:
    """``value`` [N] (the min) and ``members`` [N, E] of a fixed ensemble."""
    out = batched_eval(value, data.select(*value.in_keys), (keys.STATE_VALUE, keys.STATE_VALUE_MEMBERS))
    return {"value": out[keys.STATE_VALUE][:, 0], "members": out[keys.STATE_VALUE_MEMBERS][..., 0]}


def q_state_values(loss: FQELoss | DICELoss, data: TensorDictBase) -> torch.Tensor:
    """V(s) = Σ_a π(a|s) Q(s, a) [N] of FQE's Q network or DICE's ν (its Q^π)."""
    network = loss.q_network if isinstance(loss, FQELoss) else loss.nu_network
    params = loss.q_network_params if isinstance(loss, FQELoss) else loss.nu_network_params
    out_key = keys.ACTION_VALUE if isinstance(loss, FQELoss) else keys.DICE_NU
    with params.to_module(network):
        q = batched_eval(network, data.select(*network.in_keys), (out_key,)).get(out_key)
    return fqe_state_value(q, data.get(keys.TARGET_ACTION_PROBS), data.get(keys.CANDIDATE_MASK)[:])[:, 0]


def online_predictions(adapter: OnlineTDAdapter, episodes: list[TensorDictBase], desc: str, points: list[dict] = (),
                       stride_m: float = 1.0, progress: bool = False) -> dict[str, Any]:
    """Algorithm 2 on each test episode: predict V(s_t), then a TD(0) update on (s_t, r_t, s_{t+1});
    the adapter resets to the offline weights at each episode's start.

    Returns ``value`` [N], ``members`` [N, E] and ``picks``: at each decision point
    (:func:`decision_points`), the candidate θ' picks then (adapted on the episode's
    transitions before that step, never after; :func:`~opere_rl.envs.value_planning.value_scorer` with ``stride_m``).
    """
    wanted = {(p["episode"], p["step"]): i for i, p in enumerate(points)}
    values, members, picks = [], [], [None] * len(points)
    with progress_bar(progress, total=sum(e.shape[0] for e in episodes), desc=desc, unit="step") as bar:
        for index, episode in enumerate(episodes):
            def before_step(t: int) -> None:
                if (index, t) in wanted:
                    i = wanted[index, t]
                    picks[i] = regret_picks([points[i]], value_scorer(adapter.module, stride_m))[0]
                bar.update()

            episode_values, episode_members = adapter.predict_episode(episode, before_step)
            values.append(episode_values)
            members.append(episode_members)
    return {"value": torch.cat(values), "members": torch.cat(members), "picks": picks}


def concat_datasets(parts: list[TensorDictBase]) -> TensorDict:
    """The flat datasets ``parts`` (each [N_i], its own episode ids) as one in memory [ΣN_i], episode ids
    renumbered 0, 1, … in order so that episodes from different parts never share an id."""
    renumbered, next_id = [], 0
    for part in parts:
        part = part.clone()
        ids = part.get(keys.EPISODE)
        _, inverse = torch.unique_consecutive(ids, return_inverse=True)
        part.set(keys.EPISODE, inverse + next_id)
        next_id += int(inverse.max()) + 1
        renumbered.append(part)
    return torch.cat(renumbered)


# ---- decisions: candidate scores ---------------------------------------------------------------
def q_scorer(loss: FQELoss | DICELoss) -> Scorer:
    """Scores = Q(s, a_k) (FQE's Q network, DICE's ν): the value of going to candidate k from s (a finite-horizon
    Q with the observation's ``time_left``: :func:`~opere_rl.envs.value_planning.with_mission_time`)."""
    network = loss.q_network if isinstance(loss, FQELoss) else loss.nu_network
    params = loss.q_network_params if isinstance(loss, FQELoss) else loss.nu_network_params
    out_key = keys.ACTION_VALUE if isinstance(loss, FQELoss) else keys.DICE_NU

    def score(observation: dict, lookahead: dict) -> np.ndarray:
        batch = TensorDict({k: torch.as_tensor(observation[k])[None] for k in network.in_keys}, batch_size=[1])
        with torch.inference_mode(), params.to_module(network), eval_mode(network):
            return network(batch.to(module_device(network))).get(out_key)[0].cpu().numpy()

    return Scorer(score, needs_lookahead=False)


def frontier_scorer(policy: CandidatePolicy) -> Scorer:
    """The frontier planner's own scores (its probabilities): its greedy pick."""
    return Scorer(lambda observation, lookahead: np.asarray(policy.probs(observation), dtype=np.float64), needs_lookahead=False)


def nearest_scorer() -> Scorer:
    """The nearest-frontier planner (it keeps its current goal): its one-hot choice."""
    return frontier_scorer(NearestFrontierPolicy())


def predictor_scorer(predictor: TimeOnlyPredictor | CoverageOnlyPredictor, stride_m: float) -> Scorer:
    """Scores of a predictor that sees no images: its value at the state each candidate leads to, taken
    as the current one (coverage, frontiers) at the step of arrival, ``ceil(distance / stride_m)`` steps
    later, at the candidate's position (the Pose baseline reads it). The observation must carry its ``step``."""

    def score(observation: dict, lookahead: dict | None) -> np.ndarray:
        candidates = torch.from_numpy(observation[keys.CANDIDATES])
        k = candidates.shape[0]
        travel = travel_steps(observation[keys.CANDIDATES], stride_m).to(torch.int64)
        pose = observation[keys.POSE]
        here = Pose2D(0.0, float(pose[0]), float(pose[1]), float(pose[2]))
        arrival = torch.from_numpy(np.concatenate([here.to_world(observation[keys.CANDIDATES][:, :2]),
                                                   np.full((k, 1), pose[2])], axis=1)).float()
        data = TensorDict({
            keys.STEP: int(observation[keys.STEP]) + travel,
            keys.COVERAGE: torch.from_numpy(observation[keys.COVERAGE]).expand(k, -1),
            keys.CANDIDATES: candidates.expand(k, -1, -1),
            keys.CANDIDATE_MASK: torch.from_numpy(observation[keys.CANDIDATE_MASK]).expand(k, -1),
            keys.POSE: arrival,
        }, batch_size=[k])
        return predictor.predict(data).numpy()

    return Scorer(score, needs_lookahead=False)


# ---- decision points and regret ------------------------------------------------------------------
def decision_points(env: ExplorationEnv, episodes: list[TensorDictBase], seed: int, cfg, target: CandidatePolicy,
                    progress: bool = False) -> list[dict]:
    """Branching decisions of the test episodes: evenly spaced inner steps with ≥ 2 valid candidates, kept
    where the expert's margin (best minus runner-up value, by rollouts of the target policy) is at
    least ``cfg.min_margin`` of the best value. Each keeps its snapshot's observation, the states its
    candidates lead to (known map only), the logged action and the expert's choice."""
    points = []
    bar = progress_bar(progress, total=len(episodes) * cfg.per_episode, desc="decision points", unit="point")
    for index, episode in enumerate(episodes):
        mask = episode.get(keys.CANDIDATE_MASK)
        branching = torch.nonzero(mask.sum(-1) >= 2).squeeze(-1).tolist()
        if not branching:
            continue
        # evenly spaced inside the episode (not its first and last steps: every episode starts alike)
        picks = sorted({branching[int(i)] for i in np.linspace(0, len(branching) - 1, cfg.per_episode + 2)[1:-1].round()})
        snapshots = replay_states(env, episode_seed(seed, index), episode.get(keys.ACTION), set(picks))
        for t in picks:
            expert = expert_choice(
                env, snapshots[t], target, cfg.rollouts, cfg.gamma, max_steps=cfg.horizon,
                seed=stage_seed("expert", seed, index, t), processes=cfg.processes, progress=False,
            )
            bar.update()
            if not expert.margin >= cfg.min_margin * abs(float(expert.values[expert.action])):
                continue
            observation = with_mission_time(env.set_state(snapshots[t]), env.max_steps - t)
            observation[keys.STEP] = np.array(t)
            points.append({
                "episode": index, "step": t, "expert": expert.action, "margin": expert.margin,
                "logged": int(episode.get(keys.ACTION)[t]), "observation": observation,
                "lookahead": env_candidate_states(env, observation),
            })
    bar.close()
    return points


def regret_picks(points: list[dict], scorer: Scorer) -> list[int]:
    return [best_valid(scorer.score(p["observation"], p["lookahead"]), p["observation"][keys.CANDIDATE_MASK]) for p in points]


# ---- closed loop ---------------------------------------------------------------------------------
def transition(observation: dict, next_observation: dict, reward: float, terminated: bool, truncated: bool) -> TensorDict:
    """One real transition [1] with the value inputs at s and s' (images, and ``time_left`` where the
    observations carry it), for the online TD(0) update."""
    inputs = [k for k in (*IMAGE_KEYS, keys.TIME_LEFT) if k in observation]
    td = TensorDict({k: torch.as_tensor(observation[k])[None] for k in inputs}, batch_size=[1])
    td[keys.NEXT] = TensorDict({
        **{k: torch.as_tensor(next_observation[k])[None] for k in inputs},
        keys.REWARD: torch.tensor([[reward]], dtype=torch.float32),
        keys.DONE: torch.tensor([[terminated or truncated]]),
        keys.TERMINATED: torch.tensor([[terminated]]),
        keys.TRUNCATED: torch.tensor([[truncated]]),
    }, batch_size=[1])
    return td


def closed_loop_mission(env: ExplorationEnv, scorer: Scorer, *, seed: int, adapter: OnlineTDAdapter | None = None,
                        hysteresis: float | None = None, replan_every: int = 1, desc: str = "", progress: bool = False) -> dict[str, Any]:
    """One mission of ``env.max_steps`` steps where the planner goes to the best-scored candidate
    (with ``hysteresis``, it keeps its current goal unless another scores that much higher; it reconsiders
    a goal it pursues every ``replan_every`` cycles:
    :class:`~opere_rl.envs.value_planning.ValueGuidedPlanner`). Observations carry the mission's ``time_left``.

    With ``adapter``, its module adapts online on every real transition (TD(0)) and
    is the one that scores. Returns the camera and LiDAR coverage fractions after each step
    (held at their last values once exploration ends early), the areas under those curves
    (``camera_auc``, ``lidar_auc``: fraction × seconds, trapezoids over the mission), the seconds to 70 %
    LiDAR coverage (``lidar_time_to_70``, censored at the mission's duration: :func:`time_to_coverage`) and the
    env's goal-guard counts at the end (``stalls``, ``goal_switches``), and the path's ``reversals``
    and ``revisits`` (:func:`~opere_rl.metrics.path_reversals`, :func:`~opere_rl.metrics.path_revisits`).
    """
    observation, info = env.reset(seed=seed)
    observation = with_mission_time(observation, env.max_steps)
    coverage = {"camera": [info["camera_coverage"]], "lidar": [info["lidar_coverage"]]}
    path = [observation[keys.POSE][:2].copy()]
    if adapter is not None:
        adapter.reset()
    planner = ValueGuidedPlanner(scorer, hysteresis, replan_every)
    for t in progress_bar(progress, iterable=range(env.max_steps), desc=desc, unit="step"):
        action = planner(env, observation)
        next_observation, reward, terminated, truncated, info = env.step(action)
        next_observation = with_mission_time(next_observation, env.max_steps - t - 1)
        coverage["camera"].append(info["camera_coverage"])
        coverage["lidar"].append(info["lidar_coverage"])
        path.append(next_observation[keys.POSE][:2].copy())
        if adapter is not None:
            adapter.step(transition(observation, next_observation, reward, terminated, truncated))
        if terminated or truncated:
            break
        observation = next_observation
    for series in coverage.values():
        series.extend([series[-1]] * (env.max_steps + 1 - len(series)))
    return {
        **coverage,
        **{f"{sensor}_auc": float(np.trapezoid(coverage[sensor], dx=env.step_dt_s)) for sensor in ("camera", "lidar")},
        "lidar_time_to_70": time_to_coverage(coverage["lidar"], 0.7, env.step_dt_s),
        "stalls": int(info["stalls"]), "goal_switches": int(info["goal_switches"]),
        "reversals": path_reversals(path), "revisits": path_revisits(path),
    }


def time_to_coverage(series: list[float], level: float, step_s: float) -> float:
    """Seconds until a coverage curve ``series`` [T+1] (one value a step of ``step_s``) first reaches ``level``;
    the mission's whole duration T · ``step_s`` where it never does (censored at the budget)."""
    reached = np.flatnonzero(np.asarray(series) >= level)
    return float((reached[0] if reached.size else len(series) - 1) * step_s)


def exploration_fraction(episode: TensorDictBase) -> torch.Tensor:
    """[T]: the LiDAR coverage of each step as a percentage of the episode's final coverage (the x-axis of Fig. 4)."""
    lidar = episode.get(keys.COVERAGE)[:, 1].double()
    final = episode.get((keys.NEXT, keys.COVERAGE))[-1, 1].double()
    return 100.0 * lidar / final.clamp(min=1.0)
