"""The MonoPCC training loop: warm-up, then follow-up with the EMA-driven cycle constraint, resumable exactly.

The loop composes the two step functions of `monopcc.method.steps`; everything that decides the next update
(weights, EMA copy, AdamW moments, step, phase, data order and random state) is in the checkpoint, and
the learning rate is a pure function of the step, so `resume` continues bit for bit on CPU.

Run directory: `config.json` (resolved), `log.jsonl`, `checkpoints/step_*.pt`, `model.pt` (exported).
Under `torchrun` (WORLD_SIZE > 1) the live networks are wrapped in DistributedDataParallel, the sampler
splits every epoch's permutation between ranks, and only rank 0 logs, checkpoints and exports.
"""
from __future__ import annotations

import json
import math
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, DistributedSampler
from tqdm import tqdm

from monopcc.training.checkpoint import (CheckpointError, capture_rng_state, check_run_dir, checkpoint_path,
                                         latest_checkpoint, load_checkpoint, restore_rng_state, save_checkpoint)
from monopcc.data.dataset import collate_triplets
from monopcc.evaluation.scoring import evaluate_depth
from monopcc.geometry import disp_to_depth
from monopcc.inference.backends import cpu_supports_bf16
from monopcc.inference.model_file import export_model
from monopcc.method.ema import EMA
from monopcc.method.losses import sparse_depth_loss
from monopcc.method.steps import LossConfig, followup_losses, full_resolution_depths, warmup_losses
from monopcc.training.config import TrainConfig, config_differences
from monopcc.networks import PoseNet, build_depth_net
from monopcc.networks.efficientnet import EfficientNetEncoder
from monopcc.training.init_weights import init_efficientnet

WARMUP, FOLLOWUP = "warmup", "followup"


VALIDATION_IMPROVES = ("abs_rel", "sq_rel", "rmse", "rmse_log")


@dataclass(frozen=True)
class Schedule:
    """Steps of each phase and of one learning-rate epoch: `warmup_steps` warm-up, then follow-up."""

    steps_per_epoch: int
    warmup_steps: int
    followup_steps: int

    @classmethod
    def from_config(cls, config: TrainConfig, batches_per_epoch: int) -> "Schedule":
        steps_per_epoch = config.epoch_steps or batches_per_epoch
        warmup = config.warmup_steps if config.warmup_steps is not None else round(config.warmup_epochs * steps_per_epoch)
        followup = (config.followup_steps if config.followup_steps is not None
                    else round(config.followup_epochs * steps_per_epoch))
        if config.max_steps is not None:
            followup = max(0, min(followup, config.max_steps - warmup))
            warmup = min(warmup, config.max_steps)
        return cls(steps_per_epoch, warmup, followup)

    @property
    def total_steps(self) -> int:
        return self.warmup_steps + self.followup_steps

    def phase(self, step: int) -> str:
        return WARMUP if step < self.warmup_steps else FOLLOWUP

    def epoch_in_phase(self, step: int) -> int:
        start = 0 if step < self.warmup_steps else self.warmup_steps
        return (step - start) // self.steps_per_epoch


def learning_rates(config: TrainConfig, schedule: Schedule, step: int) -> tuple[float, float, float]:
    """(depth encoder, depth decoder, PoseNet): the phase's base rates times lr_decay per epoch of the phase,
    times the linear cooldown over the run's last `lr_cooldown_steps` steps."""
    decay = config.lr_decay ** schedule.epoch_in_phase(step)
    steps_left = schedule.total_steps - step
    if config.lr_cooldown_steps and steps_left <= config.lr_cooldown_steps:
        decay *= max(steps_left, 1) / config.lr_cooldown_steps
    if schedule.phase(step) == WARMUP:
        pose = config.lr_rest if config.lr_pose is None else config.lr_pose
        return config.lr_depth_encoder * decay, config.lr_rest * decay, pose * decay
    return (config.lr_followup * decay,) * 3


class TrainNets(nn.Module):
    """The live DepthNet and PoseNet; `forward` is one phase's loss so DistributedDataParallel can wrap it.

    With `hold_pose` the PoseNet is held whole: no gradients (so no optimizer group moves it) and eval mode
    always, so that its batch-norm statistics stay those it came with.
    """

    def __init__(self, depth: nn.Module, pose: nn.Module, loss_config: LossConfig, hold_pose: bool = False):
        super().__init__()
        self.depth = depth
        self.pose = pose.requires_grad_(False).eval() if hold_pose else pose
        self.loss_config = loss_config
        self.hold_pose = hold_pose
        # the frozen ImageNet encoder of pcp_features "imagenet": rebuilt from the package, so kept out of
        # the state dict (checkpoints, DDP) by not registering it as a submodule
        self.__dict__["perceptual_net"] = (frozen_imagenet_encoder() if loss_config.pcp
                                           and loss_config.pcp_features == "imagenet" else None)

    def train(self, mode: bool = True) -> "TrainNets":
        super().train(mode)
        if self.hold_pose:
            self.pose.eval()
        return self

    def _apply(self, fn, *args, **kwargs):
        if self.perceptual_net is not None:
            self.perceptual_net._apply(fn, *args, **kwargs)
        return super()._apply(fn, *args, **kwargs)

    def forward(self, batch: dict, phase: str, ema: "TrainNets | None" = None) -> dict:
        if phase == WARMUP:
            return warmup_losses(self.depth, self.pose, batch, self.loss_config)
        first_warp = ema if ema is not None else self
        return followup_losses(self.depth, self.pose, first_warp.depth, first_warp.pose, batch, self.loss_config,
                               self.perceptual_net)


def frozen_imagenet_encoder() -> nn.Module:
    """EfficientNet-Lite0 with the installed package's ImageNet weights, in eval mode, without gradients."""
    encoder = EfficientNetEncoder()
    init_efficientnet(encoder.net)
    return encoder.eval().requires_grad_(False)


def _to_float32(value):
    if torch.is_tensor(value):
        return value.float() if value.is_floating_point() else value
    if isinstance(value, (list, tuple)):
        return type(value)(_to_float32(v) for v in value)
    return value


def bf16_autocast_warning(device_type: str) -> str | None:
    """Why bf16 autocast does not pay on this device (a CPU without native bf16 emulates it, several times
    slower than float32), or None."""
    if device_type == "cpu" and not cpu_supports_bf16():
        return ("warning: this CPU has no native bf16 (avx512_bf16 or AMX), so bf16 autocast is emulated and "
                "several times slower than float32 here; train without --autocast-bf16")
    return None


def autocast_networks(modules: list, device_type: str, dtype=torch.bfloat16) -> list:
    """Run each module's forward under autocast and hand float32 outputs back, so that the networks
    compute in bf16 while geometry, sampling and losses (outside them) stay float32. Returns the hook
    handles (`.remove()` undoes it); the state-dict layout is unchanged."""
    handles = []
    for module in modules:
        contexts = []

        def enter(mod, args, contexts=contexts):
            contexts.append(torch.autocast(device_type, dtype=dtype))
            contexts[-1].__enter__()

        def leave(mod, args, output, contexts=contexts):
            contexts.pop().__exit__(None, None, None)
            return _to_float32(output)

        handles += [module.register_forward_pre_hook(enter), module.register_forward_hook(leave)]
    return handles


def build_nets(config: TrainConfig) -> TrainNets:
    depth_net = build_depth_net(config.depth_net, **config.depth_net_kwargs)
    if config.initial_depth is not None:
        set_initial_depth(depth_net, config.initial_depth, config.loss.min_depth, config.loss.max_depth)
    return TrainNets(depth_net, PoseNet(**config.pose_net_kwargs), config.loss, hold_pose=config.hold_pose_net)


def _disparity_layers(depth_net: nn.Module, what: str) -> list:
    """The decoder's disparity layers (`dispconv…`, each ending in a Conv2d `conv`), whose outputs are the logits
    of the sigmoid disparities."""
    layers = [module for name, module in depth_net.decoder.named_modules()
              if "dispconv" in name and isinstance(getattr(module, "conv", None), nn.Conv2d)]
    if not layers:
        raise ValueError(f"{what}: no disparity layers found in {type(depth_net).__name__}")
    return layers


def set_initial_depth(depth_net: nn.Module, depth: float, min_depth: float, max_depth: float) -> None:
    """Set the bias of each disparity layer so that, with zero input to it, the sigmoid disparity maps to
    `depth` through `disp_to_depth(·, min_depth, max_depth)`."""
    sigmoid = (1 / depth - 1 / max_depth) / (1 / min_depth - 1 / max_depth)
    with torch.no_grad():
        for layer in _disparity_layers(depth_net, "initial_depth"):
            layer.conv.bias.fill_(math.log(sigmoid / (1 - sigmoid)))


def _fit_logit_map(logits: torch.Tensor, log_depth: torch.Tensor, depth_range: tuple) -> tuple[float, float]:
    """(slope, offset) of the affine map of `logits` whose depths under `depth_range` best match `log_depth`
    (same shape), least squares in log depth (L-BFGS from the identity)."""
    z, wanted = logits.flatten().double(), log_depth.flatten().double()
    params = torch.tensor([1.0, 0.0], dtype=torch.float64, requires_grad=True)
    optimizer = torch.optim.LBFGS([params], max_iter=200, line_search_fn="strong_wolfe")

    def closure():
        optimizer.zero_grad()
        depth = disp_to_depth(torch.sigmoid(params[0] * z + params[1]), *depth_range)[1]
        loss = (depth.log() - wanted).square().mean()
        loss.backward()
        return loss

    with torch.enable_grad():
        optimizer.step(closure)
    return float(params[0]), float(params[1])


def refit_depth_range(depth_net: nn.Module, images: torch.Tensor, old_range: tuple, new_range: tuple,
                      unit_ratio: float = 1.0) -> float:
    """Make a DepthNet trained for the limits `old_range` (min, max) give, under `new_range`, the depths it gave
    (× `unit_ratio`, old units → new) on `images` (B,3,H,W), as far as an affine map of each disparity layer's
    logits can: the map is fitted to those logits in log depth and folded into the layer's weights.
    Returns the median |log(new depth ÷ wanted depth)| on the finest scale after the refit."""
    layers = _disparity_layers(depth_net, "refit_depth_range")
    logits = {}
    hooks = [layer.register_forward_hook(lambda module, args, out, i=i: logits.__setitem__(i, out.detach()))
             for i, layer in enumerate(layers)]
    was_training = depth_net.training
    depth_net.eval()
    try:
        with torch.no_grad():
            depth_net(images)
            wanted = {}
            for i, layer in enumerate(layers):
                depth = disp_to_depth(torch.sigmoid(logits[i]), *old_range)[1] * unit_ratio
                wanted[i] = depth.clamp(new_range[0] * 1.001, new_range[1] / 1.001)
                slope, offset = _fit_logit_map(logits[i], wanted[i].log(), new_range)
                layer.conv.weight.mul_(float(slope))
                layer.conv.bias.mul_(float(slope)).add_(float(offset))
            disparities = depth_net(images)
            finest = disp_to_depth(disparities[0], *new_range)[1]
    finally:
        for hook in hooks:
            hook.remove()
        depth_net.train(was_training)
    return float((finest / wanted[0]).log().abs().median())


def build_optimizer(nets: TrainNets, config: TrainConfig) -> torch.optim.AdamW:
    """AdamW with a group per rate of `learning_rates`: the depth encoder, the rest of the DepthNet, and
    the PoseNet (the paper's second group is the last two at one rate, `lr_rest`)."""
    encoder = [p for p in nets.depth.encoder.parameters() if p.requires_grad]
    encoder_ids = {id(p) for p in encoder}
    decoder = [p for p in nets.depth.parameters() if id(p) not in encoder_ids and p.requires_grad]
    pose = [p for p in nets.pose.parameters() if p.requires_grad]
    rates = learning_rates(config, Schedule.from_config(config, 1), 0)
    return torch.optim.AdamW([{"params": params, "lr": lr} for params, lr in zip((encoder, decoder, pose), rates)],
                             weight_decay=config.weight_decay)


class ResumableSampler(DistributedSampler):
    """DistributedSampler (a seeded permutation per epoch, split between ranks) that can start part way
    through an epoch, so a resumed run sees exactly the batches the interrupted one had not yet seen."""

    def __init__(self, dataset: Dataset, num_replicas: int, rank: int, seed: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=True)
        self.start = 0

    def set_position(self, epoch: int, start: int) -> None:
        self.set_epoch(epoch)
        self.start = start

    def __iter__(self):
        return iter(list(super().__iter__())[self.start:])

    def __len__(self) -> int:
        return self.num_samples - self.start


class SeededItems(Dataset):
    """Makes each item's random augmentation a function of (seed, epoch, index) alone, whatever worker
    loads it and whenever, by seeding torch/NumPy/Python generators around the item's `__getitem__`."""

    def __init__(self, dataset: Dataset, seed: int):
        self.dataset = dataset
        self.seed = seed
        self.epoch = 0

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int):
        item_seed = (self.seed * 1_000_003 + self.epoch) * 10_000_019 + index
        np_state = np.random.get_state()
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(item_seed)
            np.random.seed(item_seed % 2**32)
            try:
                return self.dataset[index]
            finally:
                np.random.set_state(np_state)


@dataclass
class DistInfo:
    rank: int = 0
    world_size: int = 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def current(cls) -> "DistInfo":
        if dist.is_available() and dist.is_initialized():
            return cls(dist.get_rank(), dist.get_world_size())
        return cls()


class _StopSignal:
    """Turns SIGINT/SIGTERM into a flag the loop checks after each step (then checkpoints and stops)."""

    def __init__(self):
        self.received = None
        self._previous = {}

    def __enter__(self):
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                self._previous[sig] = signal.signal(sig, self._handle)
            except ValueError:  # not the main thread: signals stay with the caller
                pass
        return self

    def _handle(self, signum, frame):
        self.received = signal.Signals(signum).name

    def __exit__(self, *exc):
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    interrupted: str | None
    model_path: Path | None
    nets: TrainNets
    ema: EMA | None
    stopped: str | None = None     # why training ended before its last step (early stop, time limit)
    best_step: int | None = None   # the validation whose networks were exported, with early stopping
    best_score: float | None = None  # its score


def _to_device(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) if isinstance(v, torch.Tensor) else v for k, v in batch.items()}


class _Log:
    """JSON lines on rank 0 only."""

    def __init__(self, path: Path, enabled: bool):
        self.file = path.open("a") if enabled else None

    def write(self, **row) -> None:
        if self.file is not None:
            self.file.write(json.dumps(row) + "\n")
            self.file.flush()

    def close(self) -> None:
        if self.file is not None:
            self.file.close()


def new_ema(nets: TrainNets, config: TrainConfig) -> EMA:
    """The EMA copy of the live networks with the run's α and period."""
    return EMA(nets, alpha=config.ema_alpha, every=config.ema_every)


def _training_state(nets: TrainNets, ema: EMA | None, optimizer, step: int, config: TrainConfig,
                    best_validation: dict | None, early: "EarlyStop") -> dict:
    return {"step": step, "config": config.to_json(), "nets": nets.state_dict(),
            "ema": ema.state_dict() if ema is not None else None, "optimizer": optimizer.state_dict(),
            "rng": capture_rng_state(), "best_validation": best_validation, "early_stop": early.state()}


def checkpoint_config(path: Path) -> TrainConfig:
    """The settings a checkpoint was written with (CheckpointError naming the file if unreadable)."""
    checkpoint = load_checkpoint(path)
    try:
        return TrainConfig.from_json(checkpoint["config"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its training settings cannot be read: {e}") from e


def _resume(path: Path, nets: TrainNets, optimizer, config: TrainConfig, override: bool):
    """Load the training state of checkpoint `path` into `nets` and `optimizer`; (EMA or None, step,
    best validation, early-stop state or None). Settings that differ from the checkpoint's are refused, naming them, unless
    `override`. A checkpoint of another run (keys, shapes) is a CheckpointError naming the file."""
    checkpoint = load_checkpoint(path)
    try:
        differences = config_differences(TrainConfig.from_json(checkpoint["config"]), config)
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: its training settings cannot be read: {e}") from e
    if differences and not override:
        listed = ", ".join(f"{k} (checkpoint {a!r}, given {b!r})" for k, (a, b) in differences.items())
        raise CheckpointError(f"{path}: settings differ from the checkpoint's: {listed}; resume with the "
                              f"checkpoint's settings, or override them explicitly")
    try:
        nets.load_state_dict(checkpoint["nets"])
        optimizer.load_state_dict(checkpoint["optimizer"])
        ema = None
        if checkpoint["ema"] is not None:
            ema = new_ema(nets, config)
            state = checkpoint["ema"] if not override else {**checkpoint["ema"], "alpha": ema.alpha, "every": ema.every}
            ema.load_state_dict(state)
        restore_rng_state(checkpoint["rng"])
        return ema, int(checkpoint["step"]), checkpoint.get("best_validation"), checkpoint.get("early_stop")
    except KeyError as e:
        raise CheckpointError(f"{path}: not a training checkpoint (missing {e})") from e
    except (RuntimeError, ValueError, TypeError) as e:
        raise CheckpointError(f"{path}: does not fit this run's networks or optimizer: {e}") from e


def _bytes_needed(nets: TrainNets, config: TrainConfig) -> int:
    """Disk a run needs: `keep_checkpoints` + 1 (one being written) checkpoints of weights, EMA copy and two
    AdamW moments, and the exported model, with a quarter for headroom."""
    weights = sum(t.numel() * t.element_size() for t in nets.state_dict().values())
    return int(1.25 * weights * (4 * (config.keep_checkpoints + 1) + 1))


def _calibrate_and_export(run_dir: Path, nets: TrainNets, config: TrainConfig, K_normalised, val_set,
                          provenance: dict, fallback_scale: float | None = None) -> tuple[Path, dict | None]:
    """Validate the final live DepthNet (if there is ground truth) and export the model file.

    metric_scale, metres per model depth unit, is the odometry's (`loss.odometry_scale`) when the warps moved
    with known motion, else the median of the per-frame median-scaling ratios on validation, else
    `fallback_scale`, else 1.
    """
    summary = None
    metric_scale = 1.0 if fallback_scale is None else fallback_scale
    if val_set is not None and config.validation == "depth":
        summary = evaluate_depth(nets.depth, val_set, config.loss.min_depth, config.loss.max_depth, config.gt_min_depth,
                                 config.gt_max_depth, max_frames=config.validate_frames, device=config.device)
        if summary is not None:
            metric_scale = summary["median_ratio"]
    if config.loss.motion == "odometry":
        metric_scale = config.loss.odometry_scale
    path = export_model(run_dir / "model.pt", nets.depth, nets.pose, depth_net_name=config.depth_net,
                        depth_net_kwargs=config.depth_net_kwargs, pose_net_kwargs=config.pose_net_kwargs,
                        input_height=config.height,
                        input_width=config.width, K_normalised=K_normalised, min_depth=config.loss.min_depth,
                        max_depth=config.loss.max_depth, depth_unit="m", metric_scale=metric_scale,
                        provenance=provenance)
    return path, summary


def train_step(model: nn.Module, nets: TrainNets, optimizer, batch: dict, phase: str, ema: EMA | None,
               learning_rates: tuple) -> dict:
    """One optimisation step of `phase`: set the groups' rates, the phase's losses on `batch` (already on
    the device), backward, AdamW step. `model` is `nets` or its DistributedDataParallel wrapper. Returns
    the losses (the "loss" tensor and float logs)."""
    for group, lr in zip(optimizer.param_groups, learning_rates):
        group["lr"] = lr
    nets.train()
    losses = model(batch, phase, ema.module if ema is not None else None)
    optimizer.zero_grad(set_to_none=True)
    losses["loss"].backward()
    optimizer.step()
    return losses


def improves(summary: dict, best: dict | None) -> bool:
    """Whether a validation improves any of Abs Rel, Sq Rel, RMSE or RMSE log on the best so far (the
    released trainer's condition for refreshing the EMA copy)."""
    return best is None or any(summary[k] < best[k] for k in VALIDATION_IMPROVES)


def train(config: TrainConfig, train_set: Dataset, run_dir: str | Path, *, K_normalised, val_set=None,
          resume: bool = False, override: bool = False, nets: TrainNets | None = None,
          provenance: dict | None = None, run_info: dict | None = None, time_limit_s: float | None = None,
          metric_scale: float | None = None) -> TrainResult:
    """Train (or continue training) in `run_dir`. `nets` carries initial weights; ignored on resume.
    On resume, settings that differ from the checkpoint's are refused unless `override`.
    `run_info` (plain types, e.g. the data description) is stored beside the settings in config.json.
    `metric_scale` is the exported model's where neither known motion nor validation truth gives one.

    Returns after the last step (exporting `model.pt`), after `config.early_stop_patience` validations without
    a better score or once `time_limit_s` seconds have passed (exporting the networks of the best validation,
    `stopped` says why), or after SIGINT/SIGTERM (checkpoint written, `interrupted` names the signal).
    """
    run_dir = Path(run_dir)
    info = DistInfo.current()
    device = torch.device(config.device)
    torch.manual_seed(config.seed)
    np.random.seed(config.seed)
    nets = (nets if nets is not None and not resume else build_nets(config)).to(device)
    if config.sync_batchnorm and info.world_size > 1:
        nets = nn.SyncBatchNorm.convert_sync_batchnorm(nets)
    optimizer = build_optimizer(nets, config)
    ema, step, best_validation, early_state = None, 0, None, None
    if resume:
        ema, step, best_validation, early_state = _resume(latest_checkpoint(run_dir), nets, optimizer, config,
                                                          override)
    early = EarlyStop.from_state(early_state, config.early_stop_patience)
    deadline = None if time_limit_s is None else time.monotonic() + time_limit_s
    stopped = None
    if config.ema_refresh == "validation" and config.loss.ema and val_set is None:
        raise ValueError("ema_refresh 'validation' needs validation data with ground-truth depth")
    model = DistributedDataParallel(nets) if info.world_size > 1 else nets

    items = SeededItems(train_set, config.seed)
    sampler = ResumableSampler(items, info.world_size, info.rank, config.seed)
    batches_per_epoch = len(sampler) // config.batch_size
    if batches_per_epoch == 0:
        raise ValueError(f"the training set has {len(train_set)} triplets: fewer than one batch of "
                         f"{config.batch_size} per process ({info.world_size} processes)")
    schedule = Schedule.from_config(config, batches_per_epoch)
    if info.is_main:
        check_run_dir(run_dir, _bytes_needed(nets, config))
        resolved = {"world_size": info.world_size, "global_batch_size": config.batch_size * info.world_size,
                    "steps_per_epoch": schedule.steps_per_epoch, "warmup_steps": schedule.warmup_steps,
                    "followup_steps": schedule.followup_steps, "train_triplets": len(train_set),
                    "threads": torch.get_num_threads()}
        document = {"train": config.to_json(), "resolved": resolved, **(run_info or {})}
        (run_dir / "config.json").write_text(json.dumps(document, indent=2) + "\n")
    log = _Log(run_dir / "log.jsonl", info.is_main)
    bar = tqdm(total=schedule.total_steps, initial=step, disable=not (config.progress and info.is_main),
               dynamic_ncols=True, unit="step")
    interrupted = None
    hooks = autocast_networks([nets.depth.encoder, nets.depth.decoder, nets.pose], device.type) \
        if config.autocast_bf16 else []
    if config.autocast_bf16 and info.is_main and (warning := bf16_autocast_warning(device.type)):
        bar.write(warning)
    try:
        with _StopSignal() as stop:
            while step < schedule.total_steps and interrupted is None and stopped is None:
                epoch, offset = divmod(step, batches_per_epoch)
                sampler.set_position(epoch, offset * config.batch_size)
                items.epoch = epoch
                loader = DataLoader(items, batch_size=config.batch_size, sampler=sampler, drop_last=True,
                                    num_workers=config.num_workers, collate_fn=collate_triplets,
                                    generator=torch.Generator().manual_seed(config.seed + epoch))
                tick = time.perf_counter()
                for batch in loader:
                    phase = schedule.phase(step)
                    if phase == FOLLOWUP and config.loss.ema and ema is None:
                        ema = new_ema(nets, config)
                    lrs = learning_rates(config, schedule, step)
                    losses = train_step(model, nets, optimizer, _to_device(batch, device), phase, ema, lrs)
                    if ema is not None and config.ema_refresh == "every":
                        ema.update(nets, step - schedule.warmup_steps + 1)
                    step += 1
                    now = time.perf_counter()
                    frames_per_s = config.batch_size * info.world_size / max(now - tick, 1e-9)
                    tick = now
                    if step % config.log_every == 0 or step == schedule.total_steps:
                        values = _mean_over_ranks(losses, info, device)
                        log.write(step=step, phase=phase, epoch=schedule.epoch_in_phase(step - 1),
                                  lr_depth_encoder=lrs[0], lr_rest=lrs[1], lr_pose=lrs[2], frames_per_s=round(frames_per_s, 3),
                                  **values)
                    bar.update(1)
                    bar.set_postfix(phase=phase, loss=f"{float(losses['loss'].detach()):.4f}", fps=f"{frames_per_s:.1f}")
                    validated = False
                    if val_set is not None and config.validate_every and step % config.validate_every == 0:
                        summary = _validate(nets, val_set, config, step, log, bar, info)
                        validated = summary is not None
                        if validated and config.validation == "depth" and phase == FOLLOWUP \
                                and improves(summary, best_validation):
                            if ema is not None and config.ema_refresh == "validation":
                                ema.apply(nets)
                                log.write(step=step, phase="ema_refresh")
                            best_validation = {k: min(summary[k], (best_validation or summary)[k])
                                               for k in VALIDATION_IMPROVES}
                        if validated and early.patience:
                            stopped = early.update(step, summary["score"])
                    if deadline is not None and time.monotonic() > deadline and stopped is None:
                        stopped = f"the time limit of {time_limit_s:.0f} s"
                    stopped = _agreed_stop(stopped, info, device, elsewhere="stopped on rank 0")
                    interrupted = _agreed_stop(stop.received, info, device)
                    if info.is_main and (step % config.checkpoint_every == 0 or interrupted or stopped
                                         or (validated and early.best_step == step)
                                         or step == schedule.total_steps):
                        save_checkpoint(run_dir, step, _training_state(nets, ema, optimizer, step, config,
                                                                       best_validation, early),
                                        keep=config.keep_checkpoints,
                                        keep_step=early.best_step if early.patience else None)
                    if interrupted or stopped or step >= schedule.total_steps:
                        break
    finally:
        bar.close()
        for hook in hooks:
            hook.remove()
    model_path = None
    if interrupted is None and early.patience and early.best_step not in (None, step):  # export the best
        nets.load_state_dict(load_checkpoint(checkpoint_path(run_dir, early.best_step))["nets"])
    if stopped and info.is_main:
        log.write(step=step, phase="stopped", reason=stopped, best_step=early.best_step, best_score=early.best)
    if interrupted is None and info.is_main:
        model_path, summary = _calibrate_and_export(run_dir, nets, config, K_normalised, val_set,
                                                    provenance or {}, metric_scale)
        if summary is not None:
            log.write(step=step, phase="final", **{f"val_{k}": v for k, v in summary.items()})
    log.close()
    return TrainResult(run_dir, step, interrupted, model_path, nets, ema, stopped, early.best_step, early.best)


def _mean_over_ranks(losses: dict, info: DistInfo, device: torch.device) -> dict:
    """The step's loss terms as floats, averaged over all processes (the global batch's values)."""
    names = sorted(losses)
    values = torch.tensor([float(losses[k].detach()) if torch.is_tensor(losses[k]) else float(losses[k])
                           for k in names], dtype=torch.float64, device=device)
    if info.world_size > 1:
        dist.all_reduce(values)
        values /= info.world_size
    return dict(zip(names, values.tolist()))


def _agreed_stop(received: str | None, info: DistInfo, device: torch.device,
                 elsewhere: str = "signal on another rank") -> str | None:
    """Whether to stop after this step; with several processes all stop together if any was signalled (or
    decided to stop: `elsewhere` says why on the others)."""
    if info.world_size == 1:
        return received
    flag = torch.tensor([1.0 if received else 0.0], device=device)
    dist.all_reduce(flag, op=dist.ReduceOp.MAX)
    return (received or elsewhere) if flag.item() > 0 else None


def _validate(nets: TrainNets, val_set, config: TrainConfig, step: int, log: _Log, bar, info: DistInfo) -> dict | None:
    """Validation of the live networks (on rank 0; None elsewhere or without ground truth for "depth"), with its
    "score" (lower is better): Abs Rel, or the two-view error of `config.validation` "two_view"."""
    if not info.is_main:
        return None
    if config.validation == "two_view":
        summary = two_view_validation(nets, val_set, config)
        log.write(step=step, phase="validation", **{f"val_{k}": v for k, v in summary.items()})
        bar.write(f"step {step}: validation two-view error {summary['score']:.5f} on {summary['frames']} triplets")
        return summary
    summary = evaluate_depth(nets.depth, val_set, config.loss.min_depth, config.loss.max_depth, config.gt_min_depth,
                             config.gt_max_depth, max_frames=config.validate_frames, device=config.device)
    if summary is not None:
        summary["score"] = summary["abs_rel"]
        log.write(step=step, phase="validation", **{f"val_{k}": v for k, v in summary.items()})
        bar.write(f"step {step}: validation Abs Rel {summary['abs_rel']:.4f} (constant depth "
                  f"{summary['floor_abs_rel']:.4f}, correlation {summary['correlation']:.3f}) on "
                  f"{summary['frames']} frames")
    return summary


@torch.no_grad()
def two_view_validation(nets: TrainNets, val_set, config: TrainConfig, batch_size: int = 8) -> dict:
    """How far the DepthNet (in eval mode) is from the recording's own two-view geometry on up to
    `config.validate_frames` evenly spaced validation triplets: `sparse_depth_loss` of the depth against the
    points triangulated from each usable pair (the flow's inliers, or the reconstruction's points with "sfm"),
    scale-invariant. A score that needs no ground truth and, unlike the photometric error, still sees the depth's
    shape where slow motion leaves little parallax (benchmarks/RESULTS.md). {"score", "frames"}."""
    indices = np.unique(np.linspace(0, len(val_set) - 1, min(config.validate_frames, len(val_set))).round().astype(int))
    was_training = nets.training
    nets.eval()
    total = 0.0
    try:
        for start in range(0, len(indices), batch_size):
            chunk = [int(i) for i in indices[start:start + batch_size]]
            batch = _to_device(collate_triplets([val_set[i] for i in chunk]), torch.device(config.device))
            if "two_view_points" not in batch:
                raise ValueError("validation 'two_view' needs validation items with two-view motion (motion flow or "
                                 "sfm)")
            frames = batch["frames"][:, 0]
            depth = full_resolution_depths(nets.depth(frames)[:1], *frames.shape[-2:], config.loss)[0]
            points = batch["two_view_points"].masked_fill(~batch["motion_usable"][..., None, None], float("nan"))
            loss = sparse_depth_loss(depth.repeat_interleave(points.shape[1], dim=0), points.flatten(0, 1))
            total += float(loss) * len(chunk)
    finally:
        nets.train(was_training)
    return {"score": total / len(indices), "frames": len(indices)}


class EarlyStop:
    """Counts validations since the best score (lower is better); `update` says why to stop once `patience` of them
    have not improved on it (0: never). Its state travels in the checkpoint, so a resumed run counts on."""

    def __init__(self, patience: int, best: float | None = None, best_step: int | None = None, stale: int = 0):
        self.patience, self.best, self.best_step, self.stale = patience, best, best_step, stale

    @classmethod
    def from_state(cls, state: dict | None, patience: int) -> "EarlyStop":
        return cls(patience, **(state or {}))

    def state(self) -> dict:
        return {"best": self.best, "best_step": self.best_step, "stale": self.stale}

    def update(self, step: int, score: float) -> str | None:
        if self.best is None or score < self.best:
            self.best, self.best_step, self.stale = float(score), step, 0
            return None
        self.stale += 1
        if self.patience and self.stale >= self.patience:
            return f"{self.stale} validations without a better score than step {self.best_step}'s {self.best:.5g}"
        return None
