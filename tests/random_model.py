"""Model files of randomly initialised lite networks, for the tests that are about plumbing, not accuracy."""
from pathlib import Path

import torch

from monopcc.geometry import SCARED_K_NORMALISED
from monopcc.inference.model_file import export_model
from monopcc.networks import PoseNet, build_depth_net

K_NORM = [list(row) for row in SCARED_K_NORMALISED]
# TrainConfig settings of width-16 lite networks: tests that train for plumbing, with checkpoints of MBs, not 100s
NARROW_NETS = {"depth_net_kwargs": {"width": 16}, "pose_net_kwargs": {"width": 16}}


def random_model_file(path: Path, width: int = 64, input_height: int = 64, input_width: int = 96, seed: int = 0,
                      depth_net: torch.nn.Module | None = None, **settings) -> Path:
    """Export lite DepthNet and PoseNet of `width` (seeded) at the given network input to `path`; `depth_net`
    replaces the DepthNet (a doctored one); `settings` go to `export_model` (K_normalised, weights_dtype, …)."""
    torch.manual_seed(seed)
    kwargs = {} if width == 64 else {"width": width}
    depth_net = depth_net if depth_net is not None else build_depth_net("lite", **kwargs)
    settings = {"K_normalised": K_NORM, "min_depth": 0.1, "max_depth": 100.0, **settings}
    return export_model(path, depth_net, PoseNet(**kwargs), depth_net_name="lite", depth_net_kwargs=kwargs,
                        pose_net_kwargs=kwargs, input_height=input_height, input_width=input_width, **settings)
