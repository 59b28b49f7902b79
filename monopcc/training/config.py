"""A training run's settings: `TrainConfig` (with its `LossConfig`), their limits, their JSON form and the
comparison that `--resume` makes against a checkpoint's settings.

`TrainConfig` declares every setting once; `monopcc.training.recipes` names sets of them and
`training/train.py` makes one flag of each.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

from monopcc.method.steps import LossConfig


EMA_REFRESHES = ("every", "validation")
VALIDATIONS = ("depth", "two_view")


@dataclass
class TrainConfig:
    """Every setting of a run, each declared once: the network input, the losses (`loss`, a
    `LossConfig`), the schedule and the run's bookkeeping. The defaults are the paper's (SCARED,
    256×320, batch 12); `monopcc.training.recipes` names the paper's and the released trainer's settings.

    ema_refresh: apply Eq. 9 every `ema_every` steps (the paper), or only after a validation (every
    `validate_every` steps) that improves Abs Rel, Sq Rel, RMSE or RMSE log (the released trainer;
    needs validation data with ground truth).
    """

    height: int = 256
    width: int = 320
    # The field of view the losses and the two-view geometry keep to: "auto" (each bag's mask file, else the dark
    # frame its images share; the whole frame where there is none), a mask image, or "none".
    fov_mask: str = "auto"
    # The share of training items given a drawn field of view in a black frame (`BagTripletDataset.fov_augment`).
    fov_augment: float = 0.0
    batch_size: int = 12
    # Overrides of the colour jitter's ranges on the networks' inputs (`monopcc.data.augment.ColourJitter.draw`:
    # brightness, contrast, saturation, hue, gamma), e.g. {"brightness": 0.8, "contrast": 0.8, "gamma": 1.0}.
    jitter: dict = field(default_factory=dict)
    num_workers: int = 0
    depth_net: str = "lite"
    depth_net_kwargs: dict = field(default_factory=dict)
    pose_net_kwargs: dict = field(default_factory=dict)
    # The depth (model units) that the DepthNet predicts everywhere before training, set through the bias of
    # its disparity layers; None keeps sigmoid 0.5, i.e. about 2 × loss.min_depth. With a lower min_depth it
    # keeps the starting scale and leaves the scale room to drift down without the sigmoid saturating.
    initial_depth: float | None = None
    recipe: str = "paper"
    loss: LossConfig = field(default_factory=LossConfig)
    # Schedule: epochs of `epoch_steps` steps (default: one pass over the training set per rank).
    warmup_epochs: float = 20
    followup_epochs: float = 10
    epoch_steps: int | None = None
    warmup_steps: int | None = None
    followup_steps: int | None = None
    max_steps: int | None = None
    lr_depth_encoder: float = 1e-4
    lr_rest: float = 5e-5
    lr_pose: float | None = None  # the PoseNet's warm-up rate; None: lr_rest (the paper's two groups)
    # Hold the PoseNet as it came (e.g. from --init-from): no updates, and its batch-norm statistics kept (eval
    # mode); a fine-tune of the depth alone that leaves the odometry's metric scale where it was.
    hold_pose_net: bool = False
    lr_followup: float = 5e-5
    lr_decay: float = 0.9
    # The run's last lr_cooldown_steps steps scale every rate down linearly, to 1/lr_cooldown_steps at the
    # last step, so the final weights stop wandering with the step noise (0: no cooldown).
    lr_cooldown_steps: int = 0
    weight_decay: float = 1e-2
    ema_alpha: float = 0.75
    ema_every: int = 200
    ema_refresh: str = "every"
    # Bookkeeping.
    seed: int = 0
    checkpoint_every: int = 500
    keep_checkpoints: int = 2
    validate_every: int = 1000
    validate_frames: int = 64
    # What validation measures: "depth" (Abs Rel against the validation bags' ground truth) or "two_view" (the depth
    # against the points the run's two-view motion triangulates in the validation bags: no truth needed).
    validation: str = "depth"
    # Stop after this many validations without a better score (Abs Rel, or the two-view error) and export the
    # networks of the best one (0: never stop early).
    early_stop_patience: int = 0
    gt_min_depth: float = 1e-3
    gt_max_depth: float = math.inf
    log_every: int = 10
    device: str = "cpu"
    autocast_bf16: bool = False  # networks only (see autocast_networks); geometry and losses stay float32
    sync_batchnorm: bool = False
    progress: bool = True

    def __post_init__(self):
        if isinstance(self.loss, dict):
            self.loss = loss_config_from_json(self.loss)
        for name, (allowed, must_be) in _SETTING_LIMITS.items():
            value = getattr(self, name)
            if value is None and name in _OPTIONAL_SETTINGS:
                continue
            try:
                valid = not isinstance(value, bool) and bool(allowed(value))
            except TypeError:
                valid = False
            if not valid:
                raise ValueError(f"training setting {name} must be {must_be}, got {value!r}")
        if self.validation not in VALIDATIONS:
            raise ValueError(f"training setting validation must be one of {VALIDATIONS}, got {self.validation!r}")
        if self.early_stop_patience and not self.validate_every:
            raise ValueError("early_stop_patience counts validations: validate_every must be positive")
        if self.ema_refresh not in EMA_REFRESHES:
            raise ValueError(f"training setting ema_refresh must be one of {EMA_REFRESHES}, got {self.ema_refresh!r}")
        if self.initial_depth is not None and not self.loss.min_depth < self.initial_depth < self.loss.max_depth:
            raise ValueError(f"training setting initial_depth must lie between loss.min_depth ({self.loss.min_depth}) "
                             f"and loss.max_depth ({self.loss.max_depth}), got {self.initial_depth!r}")
        if self.ema_refresh == "validation" and not self.validate_every:
            raise ValueError("ema_refresh 'validation' refreshes the EMA copy after validations: "
                             "validate_every must be positive")

    def to_json(self) -> dict:
        out = dataclasses.asdict(self)
        out["loss"] = {k: list(v) if isinstance(v, tuple) else v for k, v in out["loss"].items()}
        out["gt_max_depth"] = None if math.isinf(self.gt_max_depth) else self.gt_max_depth
        return out

    @classmethod
    def from_json(cls, data: dict) -> "TrainConfig":
        """The inverse of `to_json`; also reads the flat layout of earlier runs (loss settings at the top,
        `pcp: false` for a zero weight)."""
        data = dict(data)
        loss_names = {f.name for f in dataclasses.fields(LossConfig)}
        loss = dict(data.pop("loss", {}))
        for name in sorted(loss_names & set(data)):
            loss[name] = data.pop(name)
        if "pcp" in data:
            if not data.pop("pcp"):
                loss["pcp_weight"] = 0.0
        unknown = sorted(set(data) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown training settings: {', '.join(unknown)}")
        if data.get("gt_max_depth", 0) is None:
            data["gt_max_depth"] = math.inf
        return cls(**data, loss=loss_config_from_json(loss))


def loss_config_from_json(data: dict) -> LossConfig:
    """A LossConfig from its JSON form (lists for tuples); unknown names are refused."""
    known = {f.name: f for f in dataclasses.fields(LossConfig)}
    unknown = sorted(set(data) - set(known))
    if unknown:
        raise ValueError(f"unknown loss settings: {', '.join(unknown)}")
    return LossConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in data.items()})


def config_differences(a: TrainConfig, b: TrainConfig) -> dict:
    """{setting: (value in a, value in b)} for every setting, nested ones as `loss.name`, that differs."""
    flat_a, flat_b = _flatten(a.to_json()), _flatten(b.to_json())
    return {k: (flat_a.get(k), flat_b.get(k)) for k in sorted(set(flat_a) | set(flat_b)) if flat_a.get(k) != flat_b.get(k)}


def _flatten(document: dict, prefix: str = "") -> dict:
    out = {}
    for key, value in document.items():
        if isinstance(value, dict) and key == "loss":
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[prefix + key] = value
    return out


def _positive(value) -> bool:
    return value > 0


def _non_negative(value) -> bool:
    return value >= 0


# setting → (test, what the error says it must be); booleans and strings are checked where they are used
JITTER_RANGES = {"brightness": 1.0, "contrast": 1.0, "saturation": 1.0, "hue": 0.5, "gamma": 3.0}  # largest each
_SETTING_LIMITS = {
    **{name: (lambda v: isinstance(v, int) and v > 0 and v % 32 == 0, "a positive multiple of 32")
       for name in ("height", "width")},
    **{name: (lambda v: isinstance(v, int) and v > 0, "a positive integer")
       for name in ("batch_size", "ema_every", "checkpoint_every", "validate_frames",
                    "log_every", "epoch_steps", "max_steps")},
    **{name: (lambda v: isinstance(v, int) and v >= 0, "a non-negative integer")
       for name in ("num_workers", "warmup_steps", "followup_steps", "validate_every", "keep_checkpoints",
                    "lr_cooldown_steps", "early_stop_patience")},
    **{name: (_positive, "positive") for name in ("lr_depth_encoder", "lr_rest", "lr_pose", "lr_followup",
                                                    "gt_max_depth", "initial_depth")},
    **{name: (_non_negative, "zero or more") for name in ("warmup_epochs", "followup_epochs", "weight_decay",
                                                          "gt_min_depth")},
    "lr_decay": (lambda v: 0 < v <= 1, "in (0, 1]"),
    "fov_augment": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    "ema_alpha": (lambda v: 0 <= v <= 1, "in [0, 1]"),
    "jitter": (lambda v: isinstance(v, dict) and set(v) <= set(JITTER_RANGES)
               and all(_non_negative(x) and x <= JITTER_RANGES[k] for k, x in v.items()),
               "a mapping of " + ", ".join(f"{k} in [0, {x:g}]" for k, x in JITTER_RANGES.items())),
}
_OPTIONAL_SETTINGS = ("epoch_steps", "warmup_steps", "followup_steps", "max_steps", "initial_depth", "lr_pose")
