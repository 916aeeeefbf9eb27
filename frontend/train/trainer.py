"""Three-stage training with exact resume (model, optimiser, scheduler, data position, RNG).

Stage 0 (optional warm-up, see :mod:`.flow_pretrain`): encoders, GRU and flow head refine their own targets
without the solver, supervised by ground-truth correspondences.
Stage 1: encoders, GRU, flow and w^r heads (feature-metric factor off).
Stage 2: stage 1 frozen; appearance U-Net and w^f (first without L_metric, then with it: ``metric_after``).
Stage 3: w^u only, on visual-inertial clips (first pose fixed to ground truth, velocities initialised from
the ground-truth first velocity, IMU factor weighted by the learned w^u).
"""

from __future__ import annotations

import copy
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from dvi_common.synth.generator import CLIP_MEAN_FLOW_GRID_PX, WORLD_VARIETIES, brightness_range_problem

from ..clip_solver import in_precision, resolve_net_dtype, run_clip, use_fast_layout
from ..device import resolve_device
from ..evaluate_clips import ClipEvalSettings
from ..net.config import NetConfig, load_yaml, net_config_from
from ..net.layers import normalise_images
from ..net.model import DVINet
from ..net.update import load_weights, upgrade_state_dict
from ..shipped_weights import require_checkpoint
from .data import TRAIN_SEED_START, synthetic_clip
from .distributed import ClipForward, all_finite, init_from_env
from .feature_loss import feature_gn_loss
from .flow_pretrain import FlowPretrainSettings, flow_refine_loss
from .losses import LossWeights, clip_loss
from .state_noise import StateKicks
from .step_log import append_row, truncate_rows
from .validation import Validator
from .weight_average import EMA_KEY, EMA_UPDATES_KEY, WeightAverage, checkpoint_weights

log = logging.getLogger(__name__)

STAGE_TRAINABLE = {
    0: ("fnet", "cnet", "update.corr_enc", "update.flow_enc", "update.gru", "update.delta"),
    1: ("fnet", "cnet", "update.corr_enc", "update.flow_enc", "update.gru", "update.delta", "update.w_r"),
    2: ("unet", "update.w_f"),
    3: ("update.w_u",),
}


@dataclass
class TrainConfig:
    """Training settings (YAML ``train:`` section, then CLI overrides)."""

    stage: int = 1
    steps: int = 20000
    lr: float = 2.5e-4
    weight_decay: float = 1e-5
    clip_grad: float = 1.0
    width: int = 160
    height: int = 96
    frames: int = 7
    iters: int = 15
    edge_radius: int = 2
    flow_range: tuple[float, float] = CLIP_MEAN_FLOW_GRID_PX  # clips' mean consecutive flow, grid px (drawn per clip)
    world_variety: str = "standard"  # synthetic training worlds: standard | wide (dvi_common.synth.generator.WORLD_VARIETIES)
    brightness_range: tuple[float, float] | None = None  # synthetic clips' mean brightness (grey / 255), drawn per clip; None: as rendered (about 0.25)
    train_all: bool = False  # stage 3: every module trains (the "nothing fixed"), the rest at lr * rest_lr_scale
    rest_lr_scale: float = 0.01  # train_all: the learning rate of the modules other than the stage's own, relative to lr
    imu_fault: float = 0.0  # stage 3, synthetic clips: probability of a faulty IMU pair per clip (frontend.train.data.with_imu_fault)
    vision_fault: float = 0.0  # synthetic clips: probability of a degraded free frame per clip (frontend.train.vision_fault)
    n_fixed: int = 2
    base_seed: int = TRAIN_SEED_START
    checkpoint_every: int = 50
    threads: int = 0  # 0: torch default
    metric_after: int = 0  # stage 2: steps before L_metric switches on
    fm_base: float = 1.0
    solver_grad: bool = False  # gradients through the solver state across iterations (run_clip's solver_grad)
    appearance_only: bool = False  # stage 2: train the U-Net on the feature Gauss-Newton loss alone (no solver)
    reinit: str = ""  # comma-separated module prefixes (e.g. ``unet``) given fresh weights after --init-from
    init_from: str = ""  # checkpoint of the previous stage
    trainable_from: str = ""  # optional: this stage's trainable modules start from this checkpoint instead
    device: str = "auto"  # auto | cpu | cuda[:k]
    autocast: str = "off"  # off | bf16 | auto: the network's layers in bfloat16 (frontend.clip_solver.NET_DTYPES)
    state_noise: float = 0.0  # stages 1-2: probability of a state kick per iteration (see .state_noise)
    ema_decay: float = 0.0  # > 0: keep an exponential moving average of the weights (see .weight_average)
    validate_every: int = 0  # > 0: validate every this many steps, keeping best.pt (see .validation)
    validate_clips: int = 48
    validate_data: str = "synthetic"  # validation clips: synthetic validation seeds or a dataset folder
    data: str = "synthetic"  # or a dataset folder with poses and depth (TartanAir, TUM RGB-D, ...), or a folder of them
    losses: LossWeights = field(default_factory=LossWeights)

    def __post_init__(self):
        self.flow_range = _flow_range(self.flow_range)
        if self.world_variety not in WORLD_VARIETIES:
            raise ValueError(f"world_variety must be one of {WORLD_VARIETIES}, got {self.world_variety!r}")
        if self.brightness_range is not None:
            problem = brightness_range_problem(self.brightness_range)
            if problem:
                raise ValueError(problem)
            self.brightness_range = tuple(float(v) for v in self.brightness_range)
        for name in ("imu_fault", "vision_fault"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"{name} is a probability in [0, 1], got {getattr(self, name)}")


WARMUP_FRACTION = 0.01
KICK_SEED_OFFSET = 1 << 40  # state-kick generator seed = clip seed + this (clip seeds stay far below)
FEATURE_GN_SEED_OFFSET = 1 << 41  # the feature loss's shifts: their own stream, like the kicks


def any_rank(flag: bool, device, distributed: bool) -> bool:
    """Whether ``flag`` holds on any rank of the process group (every rank gets the same answer); the flag
    itself without one. The reduction runs on ``device`` (NCCL needs CUDA tensors) and its result is read."""
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    if distributed:
        torch.distributed.all_reduce(t, op=torch.distributed.ReduceOp.MAX)
    return bool(t.item() > 0.5)


def lr_factor(step: int, total: int) -> float:
    """Learning-rate multiplier: linear warm-up over the first 1 %, then linear decay to 0 at ``total``."""
    warm = max(1, int(WARMUP_FRACTION * total))
    if step < warm:
        return (step + 1) / warm
    return max(0.0, (total - step) / max(total - warm, 1))


def train_config_from(section: dict | None = None, /, **overrides) -> TrainConfig:
    """TrainConfig from a YAML ``train:`` section, then non-None overrides (the CLI)."""
    data = dict(section or {})
    data.update({k: v for k, v in overrides.items() if v is not None})
    if "losses" in data and isinstance(data["losses"], dict):
        known_losses = {f.name for f in fields(LossWeights)}
        if set(data["losses"]) - known_losses:
            raise ValueError(f"unknown loss term(s) {sorted(set(data['losses']) - known_losses)}; known: "
                             f"{sorted(known_losses)}")
        data["losses"] = LossWeights(**data["losses"])
    known = {f.name for f in fields(TrainConfig)}
    for f in fields(TrainConfig):  # YAML 1.1 turned ``autocast: off`` into False: give the word back
        if f.type == "str" and isinstance(data.get(f.name), bool):
            data[f.name] = "on" if data[f.name] else "off"
    unknown = set(data) - known
    if unknown:
        raise ValueError(f"unknown training option(s) {sorted(unknown)}; known: {sorted(known)}")
    cfg = TrainConfig(**data)
    resolve_net_dtype(cfg.autocast, torch.device("cpu"))  # validates the name
    return cfg


def _flow_range(value) -> tuple[float, float]:
    """``flow_range`` as (low, high) grid pixels, 0 < low <= high (YAML gives a list)."""
    if not isinstance(value, (list, tuple)):
        raise ValueError(f"flow_range wants [low, high] in grid pixels, got {value!r}")
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"flow_range wants [low, high] in grid pixels, got {value!r}") from None
    if not (np.isfinite(lo) and np.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"flow_range wants 0 < low <= high, got {value!r}")
    return lo, hi


def set_trainable(model: DVINet, stage: int, train_all: bool = False) -> list[torch.nn.Parameter]:
    """Freeze everything but the modules trained in ``stage``; return the trainable parameters. With
    ``train_all`` nothing is frozen and the stage's own modules come first (:func:`split_stage_params`)."""
    prefixes = STAGE_TRAINABLE[stage]
    params = []
    for name, p in model.named_parameters():
        on = train_all or name.startswith(prefixes)
        p.requires_grad_(on)
        if on:
            params.append(p)
    return params


def split_stage_params(model: DVINet, stage: int) -> tuple[list[torch.nn.Parameter], list[torch.nn.Parameter]]:
    """(the parameters of ``stage``'s own modules, every other trainable parameter)."""
    prefixes = STAGE_TRAINABLE[stage]
    own, rest = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (own if name.startswith(prefixes) else rest).append(p)
    return own, rest


def overwrite_trainable(model: DVINet, stage: int, path: str | Path) -> list[str]:
    """Replace the tensors of ``stage``'s trainable modules with those of checkpoint ``path``.

    For a warm start across runs: e.g. a stage-2 U-Net trained on another stage-1 network, or at another
    resolution (the network is fully convolutional). The frozen modules keep ``init_from``'s values.
    Returns the names replaced; raises if the checkpoint lacks one or holds it with another shape.
    """
    src = upgrade_state_dict(checkpoint_weights(torch.load(path, map_location="cpu", weights_only=False)))
    prefixes = STAGE_TRAINABLE[stage]
    own = model.state_dict()
    names = [k for k in own if k.startswith(prefixes)]
    missing = [k for k in names if k not in src]
    wrong = [k for k in names if k in src and src[k].shape != own[k].shape]
    if missing or wrong:
        raise ValueError(f"{path}: cannot start stage {stage}'s modules from it (missing {missing[:3]}, "
                         f"other shapes {wrong[:3]})")
    model.load_state_dict({**own, **{k: src[k] for k in names}})
    return names


def reinitialise(model: torch.nn.Module, prefixes: list[str]) -> list[str]:
    """Fresh (default-initialised) weights for the submodules named by ``prefixes`` (e.g. ``unet``), in place;
    returns the names reset. For a module whose trained weights went bad (the collapsed U-Net)."""
    done = []
    for name, module in model.named_modules():
        hit = any(name == p or name.startswith(p + ".") for p in prefixes)
        if hit and hasattr(module, "reset_parameters"):
            module.reset_parameters()
            done.append(name)
    if not done:
        raise ValueError(f"reinit: no module with parameters under {prefixes}")
    return done


def save_checkpoint(path: Path, model, opt, sched, step: int, net_cfg: NetConfig, train_cfg: TrainConfig,
                    extra: dict | None = None) -> None:
    """Atomically write a resumable checkpoint (``extra``: more entries, e.g. the weight average)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    torch.save({"model": model.state_dict(), "optimizer": opt.state_dict() if opt else None,
                "scheduler": sched.state_dict() if sched else None, "step": step,
                "net_config": asdict(net_cfg), "train_config": asdict(train_cfg),
                "torch_rng": torch.get_rng_state(), **(extra or {})}, tmp)
    os.replace(tmp, path)


def pad_optimizer_state(opt: torch.optim.Optimizer) -> None:
    """After :func:`upgrade_state_dict` widened a weight's input channels: zero-pad its optimiser moments the
    same way (dim 1), so an older run resumes with the new inputs starting from no history."""
    for group in opt.param_groups:
        for p in group["params"]:
            for name, v in opt.state.get(p, {}).items():
                if torch.is_tensor(v) and v.dim() == p.dim() and v.shape != p.shape:
                    if v.shape[0] != p.shape[0] or v.shape[2:] != p.shape[2:] or v.shape[1] > p.shape[1]:
                        raise ValueError(f"optimiser state {name} {tuple(v.shape)} does not fit {tuple(p.shape)}")
                    pad = v.new_zeros(v.shape[0], p.shape[1] - v.shape[1], *v.shape[2:])
                    opt.state[p][name] = torch.cat([v, pad], 1)


def load_model(path: str | Path, map_location="cpu", averaged: bool = True) -> tuple[DVINet, dict]:
    """Model (eval mode) and the raw checkpoint dict. The model holds the checkpoint's weight average when
    it has one and ``averaged``, else its raw weights. A missing file is a DataError naming it."""
    require_checkpoint(path)
    ck = torch.load(path, map_location=map_location, weights_only=False)
    model = DVINet(net_config_from(ck["net_config"]))
    model.load_state_dict(upgrade_state_dict(checkpoint_weights(ck, averaged)))
    model.eval()
    return model, ck


class Trainer:
    """Runs one stage. Writes ``out/last.pt``, ``out/log.csv`` and ``out/loss.png``."""

    LOG_FIELDS = ("step", "loss", "pose", "flow_epe", "repro", "metric", "trans_err", "rot_err", "target_epe",
                  "start_epe", "seconds", "feature_gn", "feature_start_px", "feature_landing_px")

    def __init__(self, out: str | Path, train_cfg: TrainConfig, net_cfg: NetConfig):
        self.out = Path(out)
        self.cfg = train_cfg
        self._stop_requested = False
        if train_cfg.threads:
            torch.set_num_threads(train_cfg.threads)
        ck_path = self.out / "last.pt"
        if ck_path.is_file():
            ck = torch.load(ck_path, map_location="cpu", weights_only=False)
            net_cfg = net_config_from(ck["net_config"])
            saved = ck.get("train_config", {})
            # runs from before the flow_range option drew their clips from the default range
            saved = {**saved, "flow_range": tuple(saved.get("flow_range", CLIP_MEAN_FLOW_GRID_PX)),
                     "world_variety": saved.get("world_variety", "standard"),  # so did those before world_variety
                     "brightness_range": (None if saved.get("brightness_range") is None  # ... and brightness_range
                                          else tuple(saved["brightness_range"])),
                     "imu_fault": saved.get("imu_fault", TrainConfig.imu_fault),  # ... and imu_fault, train_all
                     "vision_fault": saved.get("vision_fault", TrainConfig.vision_fault),
                     "train_all": saved.get("train_all", TrainConfig.train_all),
                     "rest_lr_scale": saved.get("rest_lr_scale", TrainConfig.rest_lr_scale)}
            if saved.get("stage", train_cfg.stage) != train_cfg.stage:
                raise ValueError(f"{ck_path} is a stage-{saved['stage']} run; use another --out for stage "
                                 f"{train_cfg.stage}")
            for key in ("width", "height", "frames", "iters", "edge_radius", "n_fixed", "base_seed", "data",
                        "appearance_only", "flow_range", "world_variety", "brightness_range", "imu_fault",
                        "vision_fault", "train_all", "rest_lr_scale"):  # what the run trains on: a resume keeps it
                if key in saved and saved[key] != getattr(train_cfg, key):
                    log.warning("resume: keeping the run's %s=%s (asked for %s)", key, saved[key],
                                getattr(train_cfg, key))
                    setattr(train_cfg, key, saved[key])
            if "losses" in saved and {**asdict(LossWeights()), **saved["losses"]} != asdict(train_cfg.losses):
                # the loss weights are part of what the run optimises: a resume keeps them
                log.warning("resume: keeping the run's loss weights %s (asked for %s)", saved["losses"],
                            asdict(train_cfg.losses))
                train_cfg.losses = LossWeights(**saved["losses"])
        elif train_cfg.stage > 1 and not train_cfg.init_from:
            raise ValueError(f"stage {train_cfg.stage} trains on top of the previous stage: give --init-from")
        if train_cfg.solver_grad and train_cfg.stage == 3:
            raise ValueError("solver_grad is for the visual stages: stage 3's IMU step is not differentiable "
                             "in its state")
        if train_cfg.appearance_only and train_cfg.stage != 2:
            raise ValueError("appearance_only trains stage 2's U-Net: use it with --stage 2")
        if train_cfg.world_variety != "standard" and train_cfg.data != "synthetic":
            raise ValueError("world_variety shapes synthetic worlds; training on --data draws recorded clips")
        if train_cfg.train_all and train_cfg.stage != 3:
            raise ValueError("train_all is for stage 3 (the visual stages freeze what the stage before trained)")
        if not train_cfg.rest_lr_scale > 0:
            raise ValueError(f"rest_lr_scale must be > 0, got {train_cfg.rest_lr_scale}")
        if train_cfg.imu_fault > 0 and (train_cfg.stage != 3 or train_cfg.data != "synthetic"):
            raise ValueError("imu_fault corrupts the IMU of synthetic visual-inertial clips: stage 3 on synthetic data only")
        if train_cfg.vision_fault > 0 and train_cfg.data != "synthetic":
            raise ValueError("vision_fault degrades frames of synthetic clips; training on --data draws recorded clips")
        if train_cfg.brightness_range is not None and train_cfg.data != "synthetic":
            raise ValueError("brightness_range sets synthetic clips' exposure; training on --data draws recorded clips")
        if train_cfg.trainable_from and not train_cfg.init_from:
            raise ValueError("--trainable-from replaces part of the --init-from network: give --init-from too")
        self.net_cfg = net_cfg
        self.device = resolve_device(train_cfg.device)
        self.net_dtype = resolve_net_dtype(train_cfg.autocast, self.device)
        self.sampler = None
        if train_cfg.data != "synthetic":
            from .dataset_source import DatasetClipSampler

            self.sampler = DatasetClipSampler(train_cfg.data, train_cfg.width, train_cfg.height, train_cfg.frames,
                                              train_cfg.edge_radius, train_cfg.flow_range)
        self.model = DVINet(net_cfg)
        if train_cfg.init_from and not ck_path.is_file():
            prev = torch.load(train_cfg.init_from, map_location="cpu", weights_only=False)
            load_weights(self.model, upgrade_state_dict(checkpoint_weights(prev)))  # a new optional head starts fresh
            if train_cfg.trainable_from:
                overwrite_trainable(self.model, train_cfg.stage, train_cfg.trainable_from)
            if train_cfg.reinit:
                reinitialise(self.model, [p.strip() for p in train_cfg.reinit.split(",") if p.strip()])
        self.model.to(self.device)
        use_fast_layout(self.model, self.device, self.net_dtype)  # before the optimiser takes the parameters
        params = set_trainable(self.model, train_cfg.stage, train_cfg.train_all)
        self.dist = init_from_env(self.device)
        self.forward = ClipForward(self.model, self._clip_loss)
        if self.dist.enabled:
            from torch.nn.parallel import DistributedDataParallel

            dev_ids = [self.device.index or 0] if self.device.type == "cuda" else None
            self.forward = DistributedDataParallel(self.forward, device_ids=dev_ids, find_unused_parameters=True)
        groups = params
        if train_cfg.train_all:
            own, rest = split_stage_params(self.model, train_cfg.stage)
            groups = [{"params": own}, {"params": rest, "lr": train_cfg.lr * train_cfg.rest_lr_scale}]
        self.opt = torch.optim.AdamW(groups, lr=train_cfg.lr, weight_decay=train_cfg.weight_decay)
        # the learning rate is a pure function of the step (warm-up, then linear decay to zero at
        # ``steps``), so resuming needs no scheduler state and a changed ``--steps`` is honoured
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, lambda s: lr_factor(s, self.cfg.steps))
        self.step = 0
        self.phase_seconds: dict[str, float] = {}  # of the last train_step: data, forward, backward, optimiser
        if ck_path.is_file():
            self.model.load_state_dict(upgrade_state_dict(ck["model"]))
            self.opt.load_state_dict(ck["optimizer"])
            pad_optimizer_state(self.opt)
            self.step = int(ck["step"])
            self._set_step_lr()
            torch.set_rng_state(ck["torch_rng"])
            self._truncate_log(self.step)
            log.info("resumed %s at step %d", ck_path, self.step)
        # after the resume: a run that had no average yet starts it from its current weights
        self.ema = WeightAverage(self.model, train_cfg.ema_decay) if train_cfg.ema_decay > 0 else None
        if self.ema is not None and ck_path.is_file() and ck.get(EMA_KEY) is not None:
            self.ema.load_state_dict(upgrade_state_dict(ck[EMA_KEY]), ck.get(EMA_UPDATES_KEY))
        self.validator = None
        if train_cfg.validate_every > 0 and self.dist.is_main:
            self.validator = Validator(self.out, self.validation_settings(), train_cfg.validate_data)
            self.validator.truncate(self.step)

    def _set_step_lr(self) -> None:
        self.sched.last_epoch = self.step
        for g, base in zip(self.opt.param_groups, self.sched.base_lrs):
            g["lr"] = base * lr_factor(self.step, self.cfg.steps)

    def _truncate_log(self, step: int) -> None:
        """Drop log rows of steps after the checkpoint (they are re-run after a crash or kill); this also
        upgrades an older log's columns."""
        dropped = truncate_rows(self.out / "log.csv", step, self.LOG_FIELDS)
        if dropped:
            log.info("log.csv: dropped %d row(s) after the checkpoint step %d", dropped, step)

    def validation_settings(self) -> ClipEvalSettings:
        """Clip evaluation as trained: size, graph, iterations, fixed poses and factors of this stage. The
        worlds stay standard whatever ``world_variety`` trains on, so best.pt guards the old distribution."""
        c = self.cfg
        return ClipEvalSettings(clips=c.validate_clips, frames=c.frames, iters=c.iters, width=c.width,
                                height=c.height, edge_radius=c.edge_radius, n_fixed=c.n_fixed,
                                fm_mode=self.fm_mode(), imu_mode=self.imu_mode(),
                                imu_bias="zero",  # as the training clips: zero bias (dataset_source)
                                brightness="off")  # recorded validation clips as recorded, as trained on


    def _validate(self) -> dict:
        """Validate the weights being trained (their average when kept) at this step; see :class:`Validator`."""
        probe = copy.deepcopy(self.model)  # a copy, not a new network: building one would draw from the RNG
        state = self.ema.state_dict() if self.ema is not None else self.model.state_dict()
        row = self.validator.check(probe, state, self.step, self.ema is not None, self.out / "last.pt", self.device)
        log.info("step %d validation: pose error %.4f m mean, %.4f median%s", self.step, row["pose_err_final"],
                 row["pose_err_final_median"], " (best so far: best.pt)" if row["best"] else "")
        return row

    def _validation_due(self) -> bool:
        return self.validator is not None and self.step > 0 and self.step % self.cfg.validate_every == 0

    def fm_mode(self) -> str:
        """The feature-metric factor of this stage: learned from stage 2 on (stage 0 runs no solver)."""
        return "off" if self.cfg.stage in (0, 1) else "learned"

    def imu_mode(self) -> str:
        """The IMU factor of this stage: learned w^u in stage 3 only."""
        return "learned" if self.cfg.stage == 3 else "off"

    def clip_seed(self) -> int:
        """World seed of this rank's clip at the current step."""
        return self.cfg.base_seed + self.step * self.dist.world + self.dist.rank

    def n_fixed(self) -> int:
        """Poses held at ground truth: two in the visual stages, one in stage 3 (the IMU gives scale)."""
        return 1 if self.cfg.stage == 3 else self.cfg.n_fixed

    def _clip_loss(self, model, clip):
        c = self.cfg
        if c.stage == 0:
            gen = torch.Generator().manual_seed(self.clip_seed())  # the perturbation is part of the data
            return flow_refine_loss(model, clip, gen, FlowPretrainSettings(iters=c.iters,
                                                                           net_dtype=self.net_dtype))
        if c.appearance_only:
            gn = self._feature_gn(in_precision(self.net_dtype, clip.images.dtype, model.unet,
                                               normalise_images(clip.images)), clip)
            return gn.loss, gn.metrics()
        kicks = None
        if c.state_noise > 0 and c.stage in (1, 2):
            # its own stream (offset seed), so the kicks do not change the clip's other random draws
            gen = torch.Generator().manual_seed(self.clip_seed() + KICK_SEED_OFFSET)
            kicks = StateKicks(c.state_noise, self.n_fixed(), c.iters, gen)
        res = run_clip(model, clip.images, clip.intr, clip.G0, clip.disps0, clip.ii, clip.jj, self.n_fixed(),
                       c.iters, fm_mode=self.fm_mode(), fm_base=c.fm_base, imu=clip.imu,
                       imu_mode=self.imu_mode(), vel0=clip.vel0,
                       net_dtype=self.net_dtype, perturb=kicks, solver_grad=c.solver_grad)
        weights = LossWeights(**asdict(c.losses))
        if c.stage != 2 or self.step < c.metric_after:
            weights.metric = 0.0
        loss, metrics = clip_loss(res.states, clip.G_gt, clip.coords_gt, clip.valid_gt, clip.ii, clip.jj, res.app,
                                  weights)
        if c.stage == 2 and weights.feature_gn > 0 and res.app is not None:
            gn = self._feature_gn(res.app, clip)
            loss = loss + weights.feature_gn * gn.loss
            metrics.update(gn.metrics())
        return loss, metrics

    def _feature_gn(self, app: torch.Tensor, clip):
        """The feature Gauss-Newton loss of ``app`` (N,C,H,W) on this step's clip, its shifts drawn from
        their own stream (offset seed), so they do not change the clip's other random draws."""
        gen = torch.Generator().manual_seed(self.clip_seed() + FEATURE_GN_SEED_OFFSET)
        return feature_gn_loss(app, clip.ii, clip.jj, clip.coords_gt, clip.valid_gt, gen)

    def _clock(self) -> float:
        """Wall time (s) once queued device work has finished (CUDA runs asynchronously)."""
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
        return time.perf_counter()

    def train_step(self) -> dict:
        """One optimiser step on this rank's clip; returns the loss and the loss terms. Wall seconds of its
        phases (data, forward, backward, optimiser) are left in :attr:`phase_seconds`."""
        c = self.cfg
        vi = c.stage == 3
        t_data = time.perf_counter()
        if self.sampler is not None:
            clip = self.sampler.clip(self.clip_seed(), self.n_fixed(), with_imu=vi)
        else:
            clip = synthetic_clip(self.clip_seed(), c.width, c.height, c.frames, c.edge_radius, self.n_fixed(),
                                  with_imu=vi, flow_range=c.flow_range, variety=c.world_variety,
                                  brightness_range=c.brightness_range, imu_fault=c.imu_fault if vi else 0.0,
                                  vision_fault=c.vision_fault)
        clip = clip.to(self.device)
        self.model.train()
        t_forward = self._clock()
        loss, metrics = self.forward(clip)
        t_backward = self._clock()
        self.phase_seconds = {"data": t_forward - t_data, "forward": t_backward - t_forward}
        self.opt.zero_grad(set_to_none=True)
        if not all_finite(loss, self.dist):
            log.warning("step %d: non-finite loss, skipped", self.step)
            if self.dist.enabled:  # every rank must still take part in DDP's gradient exchange
                (torch.nan_to_num(loss) * 0.0).backward()
                self.opt.zero_grad(set_to_none=True)
            return {"loss": float("nan"), **metrics}
        loss.backward()
        t_opt = self._clock()
        norm = torch.nn.utils.clip_grad_norm_([p for g in self.opt.param_groups for p in g["params"]], c.clip_grad)
        if not torch.isfinite(norm):  # a finite loss can still back-propagate a NaN (e.g. an ill-posed solve)
            log.warning("step %d: non-finite gradient, skipped", self.step)
            self.opt.zero_grad(set_to_none=True)
            return {"loss": float(loss.detach()), **metrics}
        self.opt.step()
        self.sched.step()
        if self.ema is not None:
            self.ema.update(self.model)
        self.phase_seconds.update(backward=t_opt - t_backward, optimiser=self._clock() - t_opt)
        return {"loss": float(loss.detach()), **metrics}

    def _save(self) -> None:
        if self.dist.is_main:  # every rank holds the same weights; one writes them
            extra = ({EMA_KEY: self.ema.state_dict(), EMA_UPDATES_KEY: self.ema.updates} if self.ema is not None
                     else None)
            save_checkpoint(self.out / "last.pt", self.model, self.opt, self.sched, self.step, self.net_cfg, self.cfg,
                            extra)

    def release_distributed(self) -> None:
        """Drop the DistributedDataParallel wrapper (its reducer holds the process group) before the group is
        destroyed: a reducer left for interpreter shutdown can abort the process on gloo's worker threads."""
        import gc

        if self.dist.enabled and not isinstance(self.forward, ClipForward):
            self.forward = self.forward.module
            gc.collect()

    @property
    def stop_requested(self) -> bool:
        return self._stop_requested

    def request_stop(self) -> None:
        """Stop after the step in progress, with a checkpoint (a signal handler calls this: see ``cmd_train``)."""
        self._stop_requested = True

    def _time_is_up(self, t_start: float, max_seconds: float | None) -> bool:
        """Whether to stop for ``max_seconds`` or a :meth:`request_stop`. Every rank stops when any one
        asks (they must stop together: a rank left in the next step's all-reduce would wait forever)."""
        if max_seconds is None and not self.dist.enabled:
            return self._stop_requested
        late = max_seconds is not None and time.time() - t_start > max_seconds
        return any_rank(late or self._stop_requested, self.device, self.dist.enabled)

    def run(self, max_steps: int | None = None, max_seconds: float | None = None, progress: bool = True) -> int:
        """Train until ``cfg.steps`` (or ``max_steps`` more, or ``max_seconds``); returns the step reached.

        Rank 0 writes ``config.json``, ``log.csv`` (its own clip's metrics) and the checkpoints."""
        c = self.cfg
        end = c.steps if max_steps is None else min(c.steps, self.step + max_steps)
        main = self.dist.is_main
        log_path = self.out / "log.csv"
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.json").write_text(json.dumps({"net": asdict(self.net_cfg), "train": asdict(c),
                                                              "world_size": self.dist.world}, indent=2))
        t_start = time.time()
        if self._validation_due() and not any(int(r["step"]) == self.step for r in self.validator.rows()):
            self._validate()  # the run stopped between this step's checkpoint and its validation
        bar = tqdm(total=end - self.step, desc=f"stage {c.stage}", disable=not progress or not main)
        while self.step < end:
            t0 = time.time()
            try:
                m = self.train_step()
            except KeyboardInterrupt:
                # the step may have stopped half-way through its update (weights, optimiser, average): keep
                # the last checkpoint, written whole, rather than save a state that is neither step
                log.info("interrupted in step %d: last.pt keeps the last checkpoint written whole (`dvi-slam "
                         "train` finishes the step on a signal instead)", self.step + 1)
                raise
            self.step += 1
            if main:
                append_row(log_path, {"step": self.step, "seconds": round(time.time() - t0, 3),
                                      **{k: round(v, 5) for k, v in m.items()}}, self.LOG_FIELDS)
            bar.update(1)
            bar.set_postfix(loss=f"{m['loss']:.3f}", terr=f"{m.get('trans_err', float('nan')):.3f}",
                            epe=f"{m.get('target_epe', m.get('feature_landing_px', float('nan'))):.3f}")
            due = self._validation_due()
            if self.step % c.checkpoint_every == 0 or self.step == end or due:
                self._save()
            if due:
                self._validate()
            if self._time_is_up(t_start, max_seconds):
                self._save()
                if self._stop_requested:
                    log.info("stop requested: checkpoint written at step %d", self.step)
                break
        bar.close()
        return self.step


def load_config_file(path: str | Path | None) -> tuple[dict, dict]:
    """(net section, train section) of a YAML config file (or empty dicts)."""
    if not path:
        return {}, {}
    data = load_yaml(path)
    return data.get("net", {}) or {}, data.get("train", {}) or {}


def apply_overrides(section: dict, items: list[str]) -> dict:
    """A copy of a config section with ``KEY=VALUE`` overrides (the CLI's ``--set``); dots reach into nested
    sections (``losses.target_flow=3``); values are parsed as YAML scalars (``3``, ``0.5``, ``true``, ``a``)."""
    import yaml

    out = copy.deepcopy(section)
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set wants KEY=VALUE, not {item!r}")
        *parents, leaf = key.strip().split(".")
        node = out
        for name in parents:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {item!r}: {name} is not a section")
        value = yaml.safe_load(raw)
        if isinstance(value, bool) and raw.strip().lower() not in ("true", "false"):
            value = raw.strip()  # YAML 1.1 reads off/on/no/yes as booleans; ``autocast=off`` means the word
        node[leaf] = value
    return out
