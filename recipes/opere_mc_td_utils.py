"""Pieces of the OPERE recipe (``opere_mc_td.py``), in TorchRL's ``sota-implementations`` shape: a run's
folder of stage outputs (:class:`RunFolder`), the run's mission layout from the config (:func:`run_layout`; the
layouts and the closed-loop missions themselves are the library's :mod:`opere_rl.evaluation`), the ``make_*``
factories (models, online adapters, candidate scorers), each split's simulated datasets (:func:`datasets`),
training each estimator, predicting on the test episodes, and the regret's decision points.

Every function takes plain arguments (the config's sections) and the opere_rl
library does the work; this file only wires it the way the paper's
evaluation needs.
"""

from __future__ import annotations

import dataclasses
import io
import json
import time
import zlib
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from tensordict import TensorDict, TensorDictBase
from torchrl.record.loggers.csv import CSVLogger
from tqdm.auto import tqdm

from opere_rl import keys
from opere_rl.argtypes import is_integer, is_number
from opere_rl.atomic import write_atomic
from opere_rl.data import gather_rows, load_dataset, with_time_left
from opere_rl.envs import BehaviourPolicy, ExplorationEnv, TargetPolicy, expert_choice
from opere_rl.envs.lookahead import env_candidate_states
from opere_rl.envs.policies import CandidatePolicy, NearestFrontierPolicy
from opere_rl.envs.value_planning import (
    Scorer, best_valid, travel_steps, value_scorer, with_mission_time,
)
from opere_rl.envs.rollout import replay_states
from opere_rl.envs.simulate import episode_seed, simulate_dataset
from opere_rl.errors import OpereError
from opere_rl.evaluation import RunLayout, site_layout, transfer_layout
from opere_rl.modules import (
    MinEnsembleValue, candidate_score_module, eval_mode,
    fit_time_baselines, make_value_ensemble, set_output_scale, time_baseline_of,
)
from opere_rl.objectives import BehaviourCloningLoss, DICELoss, DICE_VARIANTS, FQELoss, ISValueLoss, MCValueLoss
from opere_rl.objectives.bc import write_action_log_prob
from opere_rl.objectives.fqe import fqe_state_value
from opere_rl.metrics import nrmse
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
def run_layout(cfg, env_name: str, seed: int) -> RunLayout:
    """The run's layout under ``cfg.protocol`` (:mod:`opere_rl.evaluation.layouts`), from the config's sections:
    at a site, ``cfg.site``'s mission counts, starts and budget; in transfer, ``cfg.worlds``, ``cfg.data``'s
    episode counts, the run's KTH plan (:func:`kth_plan`) and one closed-loop mission of ``cfg.closed_loop.steps``."""
    images = dict(camera_size=cfg.env.camera_size, map_size=cfg.env.map_size)
    if cfg.protocol == "site":
        site = cfg.site
        return site_layout(env_name, seed, behaviour_missions=site.behaviour_missions,
                           validation_missions=site.validation_missions, test_missions=site.test_missions,
                           closed_loop_missions=site.closed_loop_missions, starts=site.starts, budget=site.budget, **images)
    data = cfg.data
    return transfer_layout(env_name, seed, worlds=cfg.worlds,
                           episodes=(data.train_episodes, data.validation_episodes, data.test_episodes),
                           max_steps=cfg.env.max_steps, closed_loop_steps=cfg.closed_loop.steps,
                           closed_loop_seed=stage_seed("closed_loop", seed), kth_plan=kth_plan(cfg.kth, seed),
                           kth_episodes=cfg.kth.episodes, **images)


#: IS's value network (``baselines.is_network``): Ours' (finite-horizon where Ours is), or the paper's image-only one.
IS_NETWORKS = ("finite_horizon", "image_only")

#: Each model's checkpoint name (``checkpoints/<name>.pt``).
CHECKPOINTS = {"Ours": "ours", "single network": "single", "IS": "is", "FQE": "fqe", "DICE": "dice"}


def make_models(model_cfg, baselines_cfg, max_steps: int, seed: int, scale: tuple[float, float],
                device: torch.device) -> dict[str, torch.nn.Module]:
    """The untrained models by name (:data:`CHECKPOINTS`), initialised under ``seed``, on ``device``: the
    min-ensemble ("Ours"; finite-horizon over ``max_steps`` where ``model_cfg.time_left``), a single network
    like it, IS's ensemble (like Ours, or the paper's image-only network where ``baselines_cfg.is_network`` is
    ``"image_only"``), and the FQE and DICE losses (their Q, ν and ζ finite-horizon like Ours; else outputs in ``scale``)."""
    m = model_cfg
    horizon = max_steps if m.time_left else None  # None: the paper's image-only network
    if baselines_cfg.is_network not in IS_NETWORKS:
        raise OpereError(f"baselines.is_network must be one of {', '.join(IS_NETWORKS)}, got {baselines_cfg.is_network!r}",
                         "baselines.is_network")
    common = dict(hidden=m.hidden, pretrained=m.pretrained, seed=seed)
    models = {
        "Ours": make_value_ensemble(m.members, horizon=horizon, **common),
        "single network": make_value_ensemble(1, horizon=horizon, **common),
        "IS": make_value_ensemble(m.members, horizon=horizon if baselines_cfg.is_network == "finite_horizon" else None, **common),
        "FQE": fqe_loss(m, baselines_cfg, seed, scale, horizon),
        "DICE": dice_loss(m, baselines_cfg, seed, scale, horizon),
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


def check_train_config(train_cfg) -> None:
    """The ``train`` settings :func:`budget` and the epoch choice read, or an OpereError naming the bad one."""
    patience = train_cfg.patience
    if patience is not None and (not is_integer(patience) or patience < 1):
        raise OpereError(f"train.patience must be null (no early stop) or an integer >= 1, got {patience}", "train.patience")
    decay = train_cfg.weight_decay
    if not is_number(decay) or decay < 0:
        raise OpereError(f"train.weight_decay must be a number >= 0, got {train_cfg.weight_decay}", "train.weight_decay")
    if not is_integer(train_cfg.image_shift) or train_cfg.image_shift < 0:
        raise OpereError(f"train.image_shift must be an integer >= 0 (pixels; 0: no shift), got {train_cfg.image_shift}",
                         "train.image_shift")


def budget(train_cfg) -> OfflineTraining:
    return OfflineTraining(epochs=train_cfg.epochs, batch_size=train_cfg.batch_size, lr=train_cfg.lr,
                           weight_decay=train_cfg.weight_decay, image_shift=train_cfg.image_shift)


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


# ---- data --------------------------------------------------------------------------------------
def simulated(cfg, folder: RunFolder, env: ExplorationEnv, part: str, policy, episodes: int,
              sim_seed: int, target: TargetPolicy, horizon: int) -> TensorDictBase:
    """The dataset [N] of ``episodes`` of ``policy`` in ``env``, simulated through MCAP logs into the run's
    folder ``part`` (rank 0; reused where present), in memory, with the time left of a ``horizon``-step
    budget and the target's π."""
    path = folder.path / part
    if rank() == 0 and not path.exists():
        simulate_dataset(env, policy, path, episodes=episodes, seed=sim_seed, gamma=cfg.data.gamma, progress=cfg.progress)
    barrier()
    data = with_time_left(load_dataset(path / "dataset").storage[:], horizon)
    return with_target_probs(data, target)


def datasets(cfg, folder: RunFolder, layout: RunLayout, target: TargetPolicy) -> dict:
    """Each split of ``layout`` (training: behaviour policy; validation, test and KTH: target policy) as one
    dataset, its worlds' missions concatenated."""
    sets = {}
    for split, missions in layout.splits.items():
        parts = []
        for i, (world, policy, count, sim_seed) in enumerate(missions):
            part = "kth" if world == "kth" else f"{split}_{'site' if world == 'site' else f'w{world}'}"
            actor = BehaviourPolicy(folder.seed * 100 + i) if policy == "behaviour" else target
            parts.append(simulated(cfg, folder, layout.env(world), part, actor, count, sim_seed, target, layout.horizon))
        sets[split] = parts[0] if split == "kth" else concat_datasets(parts)
    return sets


# ---- training --------------------------------------------------------------------------------
def fit_epochs(
    loss: torch.nn.Module, data: TensorDictBase, training: OfflineTraining, *, module: torch.nn.Module,
    score: Callable[[], float] | None, patience: int | None, seed: int, log, progress: bool, desc: str,
    calibrate_each_epoch: bool = False,
) -> list[float]:
    """``training``'s epochs of ``loss`` on ``data``; with a validation ``score`` (lower is better), the epoch
    chosen on it (:func:`~opere_rl.training.train_choosing_epoch`: taken before training, epoch 0, and after each
    epoch with precise BN; ``module`` gets the best epoch's state back; ``patience`` stops early), else every
    epoch run (precise BN after each with ``calibrate_each_epoch``, else after the last). Returns the scores per
    epoch run, from 0 ([] without ``score``)."""
    if score is None:
        train_offline(loss, data, training, seed=seed, on_epoch=log, desc=desc, progress=progress,
                      calibrate_each_epoch=calibrate_each_epoch)
        return []
    _, scores = train_choosing_epoch(loss, data, training, module=module, score=score, seed=seed, patience=patience,
                                     on_epoch=log, progress=progress, desc=desc)
    return scores


def train_mc(
    value: MinEnsembleValue, data: TensorDictBase, training: OfflineTraining, seed: int, log, name: str,
    validation: TensorDictBase | None = None, patience: int | None = None, progress: bool = False,
) -> list[float]:
    """Offline MC pre-training (every member on ``mc_return``), outputs in the returns' units.

    With ``validation`` data, early stopping on it (:func:`fit_epochs`): the ensemble's NRMSE against the
    validation episodes' MC returns is measured before training (epoch 0: for a finite-horizon value, its time
    baseline alone) and after each epoch, and the weights of the best epoch are kept. Returns the NRMSE per
    epoch run, from 0 ([] without validation).
    """
    fit_output_units(value, data)
    score = None if validation is None else (lambda: validation_nrmse(value, validation))
    scores = fit_epochs(MCValueLoss(value), data, training, module=value, score=score, patience=patience, seed=seed,
                        log=log, progress=progress, desc=name)
    value.eval()
    return scores


def validation_nrmse(value: MinEnsembleValue, data: TensorDictBase) -> float:
    """NRMSE of the fixed ensemble's V(s) against ``mc_return`` on ``data`` (eval mode, then back as it was)."""
    return nrmse(ensemble_predictions(value, data)["value"], data.get(keys.MC_RETURN)[:, 0])


def train_is(value: MinEnsembleValue, data: TensorDictBase, model_cfg, training: OfflineTraining, cfg, seed: int, log,
             progress: bool = False, validation: TensorDictBase | None = None, patience: int | None = None) -> list[float]:
    """The IS baseline: clone π_B from the logged actions, then regress ``value`` on the per-decision
    importance-weighted returns G_t (``ISValueLoss``'s targets over the whole of ``data``, weights as
    :func:`is_value_loss` tames them) with ``training``, Ours' budget, and with ``validation`` the epoch chosen
    on it as Ours' is (:func:`fit_epochs`: NRMSE against the validation missions' MC returns, epoch 0
    included); a finite-horizon value (Ours' network) first gets its
    b(τ) and residual units from those targets (:func:`fit_output_units`: b alone is the per-decision IS
    estimate at each τ), the paper's image-only one their mean and std. Returns the validation NRMSE per epoch
    run, from 0 ([] without validation)."""
    behaviour = candidate_network(model_cfg, keys.LOGITS, seed, images=False)
    bc_training = OfflineTraining(epochs=cfg.bc_epochs, batch_size=training.batch_size, lr=cfg.bc_lr)
    train_offline(
        BehaviourCloningLoss(behaviour), data.select(keys.CANDIDATES, keys.CANDIDATE_MASK, keys.ACTION), bc_training,
        seed=seed, desc="IS: clone π_B", progress=progress,
    )
    cloned = data.copy()
    write_action_log_prob(behaviour, cloned)
    targets = is_value_loss(value, cfg).targets(cloned)
    cloned.set("is_return", targets)
    fit_output_units(value, cloned, "is_return")
    loss = MCValueLoss(value)
    loss.set_keys(mc_return="is_return")
    score = None if validation is None else (lambda: validation_nrmse(value, validation))
    scores = fit_epochs(loss, cloned, training, module=value, score=score, patience=patience, seed=seed, log=log,
                        progress=progress, desc="IS")
    value.eval()
    return scores


#: ``baselines.is_weights``: how the per-decision IS weights are tamed.
IS_WEIGHTS = ("self_normalised", "clipped")


def is_value_loss(value: MinEnsembleValue, cfg) -> ISValueLoss:
    """The IS targets' loss for ``cfg.is_weights``: ``self_normalised`` (WPDIS: each cumulative weight over its
    mean across the missions, no clipping) or ``clipped`` (each ρ at ``cfg.is_clip``, each Π ρ at
    ``cfg.is_weight_clip``)."""
    if cfg.is_weights not in IS_WEIGHTS:
        raise OpereError(f"baselines.is_weights must be one of {', '.join(IS_WEIGHTS)}, got {cfg.is_weights!r}",
                         "baselines.is_weights")
    if cfg.is_weights == "self_normalised":
        return ISValueLoss(value, gamma=cfg.gamma, weighted=True)
    return ISValueLoss(value, gamma=cfg.gamma, clip=cfg.is_clip, weight_clip=cfg.is_weight_clip)


def fqe_loss(model_cfg, cfg, seed: int, scale: tuple[float, float], horizon: int | None = None) -> FQELoss:
    """FQE with a per-candidate Q network (same encoders as the value ensemble); with a mission budget of
    ``horizon`` steps a finite-horizon Q(s, a, τ) = b(τ) + residual, 0 with no time left (b fitted by
    :func:`train_fqe`), else outputs in ``scale`` units (the MC returns'). Its state dict is the checkpoint."""
    network = candidate_network(model_cfg, keys.ACTION_VALUE, seed, scale=None if horizon else scale, horizon=horizon)
    return FQELoss(network, gamma=cfg.gamma)


def fqe_sweeps(loss: FQELoss, data: TensorDictBase, sweeps: int | None) -> int:
    """``sweeps``, or by default one per step of the horizon: the finite-horizon Q's budget, else the longest episode."""
    if sweeps is not None:
        if sweeps < 1:
            raise OpereError(f"need at least one FQE sweep, got {sweeps}", "baselines.fqe_sweeps")
        return int(sweeps)
    baseline = time_baseline_of(loss.q_network)
    return baseline.horizon if baseline is not None else int(data.get(keys.STEP)[:].max()) + 1


def train_fqe(loss: FQELoss, data: TensorDictBase, training: OfflineTraining, seed: int, log, progress: bool = False, *,
              epochs: int | None = None, sweeps: int | None = None, validation: TensorDictBase | None = None,
              patience: int | None = None) -> list[float]:
    """FQE of the target policy on ``data``: ``epochs`` epochs (default ``training.epochs``, Ours' budget) of
    regression of Q(s, a) on r + γ' Σ_a' π(a'|s') Q_target(s', a') (π the target policy's,
    ``("next", "target", "action_probs")``), with a hard copy of Q into the target network before the first
    epoch and after every epoch (each epoch one fitted Bellman backup).

    A finite-horizon Q = b(τ) + residual needs one backup per step of the horizon to evaluate the target
    policy, far more than the budget's epochs (100 steps against 6; one epoch of the default Q on 1200 steps of
    32x32 images costs 12-19 s on one thread of a shared 2-core CPU: ``benchmarks/bench_estimators.py``). So its b(τ) is computed by backward induction over τ instead
    of by gradients, at every copy: with the residual fixed, ``sweeps`` sweeps (default :func:`fqe_sweeps`: one
    per step of the horizon, which makes it exact) of b(τ) ← mean over the steps with τ left of
    r + γ' Σ_a' π (b(τ') + residual(s', a')) − residual(s, a), on the residual's outputs over ``data``
    computed once per copy (one forward pass: a next state that is the next row's state is read from it). b
    then makes the Bellman residual average 0 at every τ, the least-squares b for the fixed residual, and
    carries the target policy's mean backup over the whole horizon; the residual (its output layer zero at
    first, its units the std of the MC returns around their mean per τ: units only) learns the states'
    differences from it over the epochs. Nothing is fitted to behaviour returns. Without a time baseline
    (the paper's image-only Q) the epochs' copies are all there is. BatchNorm statistics are re-estimated
    (precise BN) before every copy. ``log(epoch, metrics)`` per epoch. With ``validation``, the epoch (its copy
    included) is chosen on it as Ours' is (:func:`fit_epochs`: NRMSE of Σ_a π Q against the validation
    missions' MC returns; epoch 0: the first copy, b alone). Returns the validation NRMSE per epoch run, from 0
    ([] without validation)."""
    baseline = time_baseline_of(loss.q_network)
    if baseline is not None:
        fit_output_units(loss.q_network, data)
        baseline.values.zero_()  # units only: b comes from the backups
    n_sweeps = fqe_sweeps(loss, data, sweeps)
    budget = training if epochs is None else dataclasses.replace(training, epochs=int(epochs))

    def copy() -> None:
        if baseline is not None:
            fqe_baseline_induction(loss, data, n_sweeps)
        loss.target_q_network_params.data.update_(loss.q_network_params.data)

    def on_epoch(epoch: int, metrics: dict[str, float]) -> None:
        copy()
        if log is not None:
            log(epoch, metrics)

    copy()
    scores = fit_epochs(loss, data, budget, module=loss, score=validation_score(loss, validation), patience=patience,
                        seed=seed, log=on_epoch, progress=progress, desc="FQE", calibrate_each_epoch=True)
    loss.eval()
    return scores


def validation_score(loss: FQELoss | DICELoss, validation: TensorDictBase | None) -> Callable[[], float] | None:
    """The NRMSE of ``loss``'s per-state values (:func:`q_state_values`) against ``validation``'s MC returns, as a
    score for :func:`fit_epochs` (None without validation)."""
    if validation is None:
        return None
    return lambda: nrmse(q_state_values(loss, validation), validation.get(keys.MC_RETURN)[:, 0])


def next_state_rows(data: TensorDictBase, in_keys) -> torch.Tensor:
    """Per step of ``data`` [N], the row holding its next state (every key of ``in_keys`` under ``"next"`` equal
    to that row's), or −1: the next row where it does, as the key contract lays episodes out."""
    n = data.shape[0]
    same = torch.ones(max(n - 1, 0), dtype=torch.bool)
    for key in in_keys:
        now, nxt = data.get(key)[:], data.get((keys.NEXT, key))[:]
        same &= (now[1:] == nxt[:-1]).reshape(n - 1, -1).all(-1)
    rows = torch.full((n,), -1, dtype=torch.long)
    rows[:-1] = torch.where(same, torch.arange(1, n), -1)
    return rows


@torch.no_grad()
def baseline_induction(network, params, out_key: str, data: TensorDictBase, discount: torch.Tensor, sweeps: int) -> None:
    """Backward induction over τ of a finite-horizon Q's b(τ) (``network`` with ``params``, writing ``out_key``
    [N, K]) on ``data`` with its residual fixed: ``sweeps`` sweeps of b(τ) ← mean over the steps with τ left of
    r + γ' Σ_a' π(a'|s') (b(τ') + residual(s', a')) − residual(s, a), γ' = ``discount`` [N, 1] (:func:`train_fqe`)."""
    baseline = time_baseline_of(network)
    next_td = data.get(keys.NEXT)
    tau, tau_next = data.get(keys.TIME_LEFT)[:], next_td.get(keys.TIME_LEFT)[:]
    with params.to_module(network):
        q = batched_eval(network, data.select(*network.in_keys), (out_key,)).get(out_key)
        rows = next_state_rows(data, network.in_keys)
        q_next = torch.zeros_like(q)
        q_next[rows >= 0] = q[rows[rows >= 0]]
        left = torch.nonzero((rows < 0) & (tau_next.reshape(-1) > 0)).squeeze(-1)
        if left.numel():
            q_next[left] = batched_eval(network, gather_rows(next_td.select(*network.in_keys), left), (out_key,)).get(out_key)
    residual = q.gather(-1, data.get(keys.ACTION)[:].unsqueeze(-1)) - baseline(tau)  # [N, 1]
    residual_next = q_next - baseline(tau_next)  # [N, K]
    probs, mask = next_td.get(keys.TARGET_ACTION_PROBS)[:], next_td.get(keys.CANDIDATE_MASK, default=None)
    mask = None if mask is None else mask[:]
    reward = next_td.get(keys.REWARD)[:]
    for _ in range(sweeps):
        q_next = torch.where(tau_next > 0, baseline(tau_next) + residual_next, torch.zeros_like(residual_next))
        baseline.fit(tau, reward + discount * fqe_state_value(q_next, probs, mask) - residual)


def fqe_baseline_induction(loss: FQELoss, data: TensorDictBase, sweeps: int) -> None:
    """:func:`baseline_induction` of a finite-horizon FQE Q's b(τ), γ' = γ (1 − terminated) as FQE's targets."""
    next_td = data.get(keys.NEXT)
    flags = next_td.get(keys.TERMINATED, default=next_td.get(keys.DONE))[:]
    discount = float(loss.value_estimator.gamma) * (~flags).float()
    baseline_induction(loss.q_network, loss.q_network_params, keys.ACTION_VALUE, data, discount, sweeps)


def dice_loss(model_cfg, cfg, seed: int, scale: tuple[float, float], horizon: int | None = None) -> DICELoss:
    """DICE (``cfg.dice``: the primal-regularised variant by default, whose ν is Q^π) with per-candidate ν and
    ζ networks; with a mission budget of ``horizon`` steps both finite-horizon (they read ``time_left``; units
    set by :func:`train_dice`), else ν's outputs in ``scale`` units and ζ unscaled."""
    if cfg.dice not in DICE_VARIANTS:
        raise OpereError(f"baselines.dice must be one of {', '.join(DICE_VARIANTS)}, got {cfg.dice!r}", "baselines.dice")
    nu = candidate_network(model_cfg, keys.DICE_NU, seed, scale=None if horizon else scale, horizon=horizon)
    zeta = candidate_network(model_cfg, keys.DICE_ZETA, seed + 1, horizon=horizon)
    return DICELoss(nu, zeta, gamma=cfg.gamma, **DICE_VARIANTS[cfg.dice])


def train_dice(loss: DICELoss, data: TensorDictBase, training: OfflineTraining, cfg, seed: int, log, progress: bool = False,
               validation: TensorDictBase | None = None, patience: int | None = None) -> list[float]:
    """DICE's gradient descent–ascent on ``data`` with ``training``. First: the initial term's weight (the
    dataset's share of first steps, :class:`~opere_rl.objectives.DICELoss`); for finite-horizon ν and ζ, ν's
    b(τ) and units from the MC returns (:func:`fit_output_units`; a start only: the saddle point is the same)
    and ζ a constant 1 / (share of steps that end), where E_D[ζ n] = 1, in units of itself (its square root
    with ``positive_zeta``). With ``validation``, the epoch is chosen on it as Ours' is (:func:`fit_epochs`: NRMSE
    of Σ_a π ν against the validation missions' MC returns, epoch 0 included). Returns the validation NRMSE per
    epoch run, from 0 ([] without validation).

    Raises:
        OpereError: γ = 1 and no step of ``data`` ends (no termination and no ``("next", "time_left")`` that
            reaches 0): the Lagrangian then has no saddle point.
    """
    ends = 1.0 - dice_discount(loss, data) / max(loss.gamma, 1e-12)
    if loss.gamma >= 1.0 and not bool((ends > 0).any()):
        raise OpereError(
            "DICE with gamma = 1 needs steps that end, and none does (nothing terminated, no time_left reaching 0): "
            "add the time left (opere_rl.data.with_time_left) or terminate the episodes, or use gamma < 1", "data",
        )
    loss.fit_first_step_share(data)
    if keys.TIME_LEFT in loss.nu_network.in_keys:
        fit_output_units(loss.nu_network, data)
        level = 1.0 / float(ends.double().mean()) if loss.gamma >= 1.0 else 1.0 / (1.0 - loss.gamma)
        level = level ** 0.5 if loss.positive_zeta else level
        time_left = data.get(keys.TIME_LEFT)[:]
        fit_time_baselines(loss.zeta_network, time_left, torch.full((time_left.shape[0],), level))
        set_output_scale(loss.zeta_network, 0.0, level)
    scores = fit_epochs(loss, data, training, module=loss, score=validation_score(loss, validation), patience=patience,
                        seed=seed, log=log, progress=progress, desc=f"DICE ({cfg.dice})")
    loss.eval()
    return scores


def dice_discount(loss: DICELoss, data: TensorDictBase) -> torch.Tensor:
    """γ' [N] of every step of ``data`` as the DICE loss sees it (:meth:`~opere_rl.objectives.DICELoss.discount`)."""
    return loss.discount(data.get(keys.NEXT).select(*(k for k in (keys.TERMINATED, keys.DONE, keys.TIME_LEFT)
                                                     if k in data.get(keys.NEXT).keys()))).reshape(-1)


def dice_estimate(loss: DICELoss, data: TensorDictBase, batch_size: int = 256) -> dict[str, float]:
    """The policy value of a trained DICE over all of ``data``: ``value`` = E_D[ζ r] / E_D[ζ n] (BestDICE's
    self-normalised estimate; E_D[ζ r] without λ) and ``normaliser`` = E_D[ζ n], 1 at the saddle point
    (n = 1 − γ', ζ at the logged actions, eval mode)."""
    zeta = []
    with torch.no_grad(), eval_mode(loss.zeta_network):
        for start in range(0, data.shape[0], batch_size):
            rows = torch.arange(start, min(start + batch_size, data.shape[0]))
            batch = gather_rows(data, rows).to(module_device(loss))
            zeta.append(loss.correction(batch).reshape(-1).double().cpu())
    zeta = torch.cat(zeta)
    mass = zeta * (1.0 - dice_discount(loss, data).double())
    weighted = zeta * data.get((keys.NEXT, keys.REWARD))[:].reshape(-1).double()
    normaliser = float(mass.mean())
    value = float(weighted.mean()) / normaliser if loss.alpha_lambda > 0 else float(weighted.mean())
    return {"value": value, "normaliser": normaliser}


# ---- value predictions on test episodes ------------------------------------------------------
def ensemble_predictions(value: MinEnsembleValue, data: TensorDictBase) -> dict[str, torch.Tensor]:
    """``value`` [N] (the min) and ``members`` [N, E] of a fixed ensemble."""
    out = batched_eval(value, data.select(*value.in_keys), (keys.STATE_VALUE, keys.STATE_VALUE_MEMBERS))
    return {"value": out[keys.STATE_VALUE][:, 0], "members": out[keys.STATE_VALUE_MEMBERS][..., 0]}


def q_state_values(loss: FQELoss | DICELoss, data: TensorDictBase) -> torch.Tensor:
    """V(s) = Σ_a π(a|s) Q(s, a) [N] of FQE's Q network or DICE's ν (Q^π with the ``primal`` variant; with
    BestDICE a Q of a shifted reward, not a value)."""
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


def exploration_fraction(episode: TensorDictBase) -> torch.Tensor:
    """[T]: the LiDAR coverage of each step as a percentage of the episode's final coverage (the x-axis of Fig. 4)."""
    lidar = episode.get(keys.COVERAGE)[:, 1].double()
    final = episode.get((keys.NEXT, keys.COVERAGE))[-1, 1].double()
    return 100.0 * lidar / final.clamp(min=1.0)
