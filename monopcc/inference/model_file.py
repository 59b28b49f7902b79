"""The exported-model file: one `torch.save` of plain types and tensors that the depth node loads.

Layout (see docs/ARCHITECTURE.md): `format`, `version`, `depth_net`, `depth_net_kwargs`, `input_height`,
`input_width`, `K_normalised` (3×3 list), `min_depth_m`, `max_depth_m` (the network's depth limits in metres at
the stored scale), `depth_unit`, `metric_scale` (metres per model depth unit), `depth_state_dict`,
`pose_state_dict`, `provenance`, and (optional, default {}) `pose_net_kwargs`. Version 1 files, which state the
limits in model units (`min_depth`, `max_depth`), keep loading. Only plain types and tensors are stored so that
`torch.load(..., weights_only=True)` reads it and no code from the file ever runs.
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

from monopcc.geometry import SCARED_K_NORMALISED
from monopcc.inference.cache import write_atomically
from monopcc.networks import PoseNet, build_depth_net
from monopcc.safe_load import load_weights_only

FORMAT = "monopcc-model"
# An official MonoPCC weights folder carries no metadata but its input size: it gets the SCARED setting,
# SCAREDDataset's normalised K and the official evaluation depth range, in SCARED's millimetres.
OFFICIAL_K_NORMALISED = SCARED_K_NORMALISED  # the released weights were trained on SCARED
OFFICIAL_MIN_DEPTH, OFFICIAL_MAX_DEPTH = 0.1, 150.0
VERSION = 2
DEPTH_UNITS = ("m", "mm")
_REQUIRED = {
    "format": str, "version": int, "depth_net": str, "depth_net_kwargs": dict, "input_height": int,
    "input_width": int, "K_normalised": list, "depth_unit": str,
    "metric_scale": float, "depth_state_dict": dict, "pose_state_dict": dict, "provenance": dict,
}
BUNDLED_MODEL = "monopcc_efficientnet_synthetic.pt"  # the default of every tool and of depth_node
# The depth limits' keys by version: model units in version 1, metres since version 2.
_LIMIT_KEYS = {1: ("min_depth", "max_depth"), 2: ("min_depth_m", "max_depth_m")}


class ModelFileError(ValueError):
    """A model file that cannot be used; the message names the file and the problem."""


@dataclass
class LoadedModel:
    """An exported model: its metadata and the two networks, built, loaded and in eval mode."""

    path: Path
    depth_net: nn.Module
    pose_net: nn.Module
    depth_net_name: str
    depth_net_kwargs: dict
    pose_net_kwargs: dict
    input_height: int
    input_width: int
    K_normalised: np.ndarray  # (3, 3) float64: fx/W, fy/H, cx/W, cy/H
    min_depth: float  # the network's depth limits, model units (disp_to_depth's)
    max_depth: float
    depth_unit: str
    metric_scale: float
    provenance: dict = field(default_factory=dict)

    @property
    def depth_range_m(self) -> tuple[float, float]:
        """The nearest and farthest depth the network can give, in `depth_unit`s at the stored scale."""
        return self.min_depth * self.metric_scale, self.max_depth * self.metric_scale


def atomic_torch_save(obj, path: str | os.PathLike) -> None:
    """`torch.save` written atomically (`monopcc.inference.cache.write_atomically`): never half-written."""
    write_atomically(path, lambda f: torch.save(obj, f))


def _state_dict_for_file(module: nn.Module, weights_dtype: torch.dtype) -> dict[str, torch.Tensor]:
    """Detached CPU copies; floating tensors cast to `weights_dtype` (fp16 halves the file)."""
    return {k: (v.detach().to("cpu", weights_dtype) if v.is_floating_point() else v.detach().cpu()).clone()
            for k, v in module.state_dict().items()}


def _check_metadata(K_normalised, min_depth, max_depth, depth_unit, metric_scale, input_height, input_width,
                    where: str) -> np.ndarray:
    K = np.asarray(K_normalised, dtype=np.float64)
    if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ModelFileError(f"{where}: K_normalised must be a finite 3×3 with positive fx, fy, got {K.tolist()}")
    if not (0 < min_depth < max_depth) or not math.isfinite(max_depth):
        raise ModelFileError(f"{where}: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    if depth_unit not in DEPTH_UNITS:
        raise ModelFileError(f"{where}: depth_unit must be one of {DEPTH_UNITS}, got {depth_unit!r}")
    if not (math.isfinite(metric_scale) and metric_scale > 0):
        raise ModelFileError(f"{where}: metric_scale must be finite and positive, got {metric_scale}")
    if input_height <= 0 or input_width <= 0 or input_height % 32 or input_width % 32:
        raise ModelFileError(f"{where}: input size must be positive multiples of 32, got {input_height}×{input_width}")
    return K


def export_model(path: str | os.PathLike, depth_net: nn.Module, pose_net: nn.Module, *, depth_net_name: str,
                 depth_net_kwargs: dict, input_height: int, input_width: int, K_normalised, min_depth: float,
                 max_depth: float, depth_unit: str = "m", metric_scale: float = 1.0,
                 provenance: dict | None = None, weights_dtype: torch.dtype = torch.float32,
                 pose_net_kwargs: dict | None = None) -> Path:
    """Write a model file atomically; returns its path. min_depth, max_depth: the network's limits in model
    units (the file states them in metres, × metric_scale). `weights_dtype=torch.float16` halves the size
    (weights are cast back to float32 when loaded)."""
    path = Path(path)
    K = _check_metadata(K_normalised, float(min_depth), float(max_depth), depth_unit, float(metric_scale),
                        int(input_height), int(input_width), str(path))
    payload = {
        "format": FORMAT,
        "version": VERSION,
        "depth_net": str(depth_net_name),
        "depth_net_kwargs": dict(depth_net_kwargs),
        "pose_net_kwargs": dict(pose_net_kwargs or {}),
        "input_height": int(input_height),
        "input_width": int(input_width),
        "K_normalised": K.tolist(),
        "min_depth_m": float(min_depth) * float(metric_scale),
        "max_depth_m": float(max_depth) * float(metric_scale),
        "depth_unit": depth_unit,
        "metric_scale": float(metric_scale),
        "depth_state_dict": _state_dict_for_file(depth_net, weights_dtype),
        "pose_state_dict": _state_dict_for_file(pose_net, weights_dtype),
        "provenance": {str(k): str(v) for k, v in (provenance or {}).items()},
    }
    atomic_torch_save(payload, path)
    return path


def with_depth_net_kwargs(payload: dict, source: str | os.PathLike, out: str | os.PathLike, kwargs: dict,
                          provenance: dict) -> Path:
    """Write `payload`, the model file `source` as `read_model_file` gave it, to `out` (atomically) with the same
    weights, its DepthNet built with `kwargs` over its own and `provenance` added to its own; refused
    (ModelFileError) where the weights do not fit the network those kwargs build."""
    payload = {**payload, "depth_net_kwargs": {**payload["depth_net_kwargs"], **kwargs},
               "provenance": {**payload["provenance"], **{str(k): str(v) for k, v in provenance.items()}}}
    try:
        depth_net = build_depth_net(payload["depth_net"], **payload["depth_net_kwargs"])
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{source}: cannot build depth network {payload['depth_net']!r} with "
                             f"{payload['depth_net_kwargs']}: {e}") from e
    _load_weights(depth_net, payload["depth_state_dict"], "depth", Path(source))
    atomic_torch_save(payload, out)
    return Path(out)


def read_model_file(path: str | os.PathLike) -> dict:
    """Load and validate the raw dictionary of a model file (no networks built)."""
    path = Path(path)
    payload = load_weights_only(path, ModelFileError, "model file")
    if not isinstance(payload, dict):
        raise ModelFileError(f"{path}: not a {FORMAT} file (holds a {type(payload).__name__}, not a dict)")
    if payload.get("format") != FORMAT:
        raise ModelFileError(f"{path}: not a {FORMAT} file (format={payload.get('format')!r})")
    for key, kind in _REQUIRED.items():
        if key not in payload:
            raise ModelFileError(f"{path}: missing key {key!r}")
        if not isinstance(payload[key], kind) and not (kind is float and isinstance(payload[key], int)):
            raise ModelFileError(f"{path}: key {key!r} should be {kind.__name__}, got {type(payload[key]).__name__}")
    if not isinstance(payload.get("pose_net_kwargs", {}), dict):
        raise ModelFileError(f"{path}: key 'pose_net_kwargs' should be dict")
    if payload["version"] > VERSION:
        raise ModelFileError(f"{path}: version {payload['version']} is newer than this code reads ({VERSION})")
    for key in _LIMIT_KEYS.get(payload["version"], _LIMIT_KEYS[VERSION]):
        if not isinstance(payload.get(key), (int, float)) or isinstance(payload.get(key), bool):
            raise ModelFileError(f"{path}: key {key!r} (a depth limit) is missing or not a number")
    for name in ("depth_state_dict", "pose_state_dict"):
        for key, tensor in payload[name].items():
            if not isinstance(tensor, torch.Tensor):
                raise ModelFileError(f"{path}: {name}[{key!r}] is not a tensor")
            if tensor.is_floating_point() and not torch.isfinite(tensor).all():
                raise ModelFileError(f"{path}: {name}[{key!r}] holds NaN or infinite values")
    return payload


def depth_limits(payload: dict) -> tuple[float, float]:
    """A validated payload's (min_depth, max_depth) in model units, from either layout."""
    low, high = (float(payload[key]) for key in _LIMIT_KEYS.get(payload["version"], _LIMIT_KEYS[VERSION]))
    if payload["version"] >= 2:
        low, high = low / float(payload["metric_scale"]), high / float(payload["metric_scale"])
    return low, high


def _load_weights(module: nn.Module, state_dict: dict, what: str, path: Path) -> None:
    try:
        module.load_state_dict(state_dict, strict=True)
    except RuntimeError as e:
        raise ModelFileError(f"{path}: {what} weights do not fit the network: {e}") from e


def load_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> LoadedModel:
    """Read a model file, build DepthNet and PoseNet from it and return them in eval mode on `device`."""
    path = Path(path)
    payload = read_model_file(path)
    min_depth, max_depth = depth_limits(payload)
    K = _check_metadata(payload["K_normalised"], min_depth, max_depth,
                        payload["depth_unit"], float(payload["metric_scale"]), payload["input_height"],
                        payload["input_width"], str(path))
    try:
        depth_net = build_depth_net(payload["depth_net"], **payload["depth_net_kwargs"])
    except (TypeError, ValueError, KeyError) as e:
        raise ModelFileError(f"{path}: cannot build depth network {payload['depth_net']!r} "
                             f"with {payload['depth_net_kwargs']}: {e}") from e
    pose_net_kwargs = payload.get("pose_net_kwargs", {})
    try:
        pose_net = PoseNet(**pose_net_kwargs)
    except (TypeError, ValueError) as e:
        raise ModelFileError(f"{path}: cannot build the pose network with {pose_net_kwargs}: {e}") from e
    _load_weights(depth_net, payload["depth_state_dict"], "depth", path)
    _load_weights(pose_net, payload["pose_state_dict"], "pose", path)
    return LoadedModel(
        path=path,
        depth_net=depth_net.to(device).eval(),
        pose_net=pose_net.to(device).eval(),
        depth_net_name=payload["depth_net"],
        depth_net_kwargs=dict(payload["depth_net_kwargs"]),
        pose_net_kwargs=dict(pose_net_kwargs),
        input_height=payload["input_height"],
        input_width=payload["input_width"],
        K_normalised=K,
        min_depth=min_depth,
        max_depth=max_depth,
        depth_unit=payload["depth_unit"],
        metric_scale=float(payload["metric_scale"]),
        provenance=dict(payload["provenance"]),
    )


def resolve_model(path: str | os.PathLike, device: str | torch.device = "cpu") -> LoadedModel:
    """A model from an exported model file, a training run directory (its model.pt) or an official
    MonoPCC weights folder (SCARED intrinsics and depth range, unit mm, unknown scale: metric_scale 1). A bare
    file name that is not a file here but a bundled model's (models/README.md) is that bundled model."""
    from monopcc.networks.official import is_official_folder, load_official_folder
    path = Path(path)
    if not path.exists() and path.name == str(path) and path.suffix == ".pt":
        path = bundled_model_path(path.name)
    if is_official_folder(path):
        official = load_official_folder(path)
        return LoadedModel(path=path, depth_net=official.depth_net.to(device).eval(),
                           pose_net=official.pose_net.to(device).eval(), depth_net_name="monovit",
                           depth_net_kwargs={}, pose_net_kwargs={}, input_height=official.height,
                           input_width=official.width, K_normalised=np.array(OFFICIAL_K_NORMALISED),
                           min_depth=OFFICIAL_MIN_DEPTH, max_depth=OFFICIAL_MAX_DEPTH, depth_unit="mm",
                           metric_scale=1.0, provenance={"source": "official MonoPCC weights folder",
                                                         "scale": "unknown (monocular)"})
    if path.is_dir():
        if not (path / "model.pt").is_file() and (path / "checkpoints").is_dir():
            raise ModelFileError(f"{path}: a training run that has not finished: its model.pt is written at its last "
                                 f"step; continue it with `monopcc-train --resume {path}`")
        if not (path / "model.pt").is_file():
            raise ModelFileError(f"{path}: a folder, but neither a training run (no model.pt) nor an official "
                                 "MonoPCC weights folder (needs encoder.pth, depth.pth, pose_encoder.pth, pose.pth)")
        path = path / "model.pt"
    return load_model(path, device)


def bundled_model_path(name: str = BUNDLED_MODEL) -> Path:
    """A model shipped with the package (default: the default model), `share/monopcc_ros/models/NAME`, looked up
    in order in:
    the package's share directory from the ament index (a colcon workspace, or any prefix on
    AMENT_PREFIX_PATH), the install prefix this module was installed under, the interpreter's prefix (a pip
    install), and `models/` in the source tree."""
    candidates = []
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            candidates.append(Path(get_package_share_directory("monopcc_ros")) / "models")
        except (PackageNotFoundError, ValueError, OSError):  # not in the index, or AMENT_PREFIX_PATH unset
            pass
    except ImportError:  # no ament_index_python: a plain pip environment
        pass
    here = Path(__file__).resolve()
    site = here.parents[1]  # …/lib/pythonX.Y/site-packages when installed
    if site.name in ("site-packages", "dist-packages") and site.parent.parent.name == "lib":
        candidates.append(site.parents[2] / "share" / "monopcc_ros" / "models")
    candidates += [Path(sys.prefix) / "share" / "monopcc_ros" / "models", here.parents[2] / "models"]
    candidates = list(dict.fromkeys(candidates))
    for folder in candidates:
        if (folder / name).is_file():
            return folder / name
    raise FileNotFoundError(f"no bundled model {name} found in " + " or ".join(str(c) for c in candidates)
                            + "; give a model file or an official weights folder")
