"""Small real networks and a batch for the step tests: lite DepthNet, PoseNet, two sources."""
import torch

from monopcc.geometry import SCARED_K_NORMALISED, scale_intrinsics
from monopcc.networks import PoseNet, build_depth_net

HEIGHT, WIDTH, BATCH = 64, 64, 2  # the smallest size the decoder's reflection padding allows


def make_nets(seed: int = 0) -> torch.nn.ModuleDict:
    torch.manual_seed(seed)
    return torch.nn.ModuleDict({"depth": build_depth_net("lite"), "pose": PoseNet()}).train()


def make_batch(seed: int = 0, offsets=(-1, 1)) -> dict:
    g = torch.Generator().manual_seed(seed)
    frames = torch.rand(BATCH, 1 + len(offsets), 3, HEIGHT, WIDTH, generator=g)
    K = scale_intrinsics(torch.tensor(SCARED_K_NORMALISED), HEIGHT, WIDTH)
    K = K.expand(BATCH, 4, 4).contiguous()
    return {"frames": frames, "frames_aug": (frames * 1.1).clamp(0, 1), "K": K, "inv_K": torch.linalg.inv(K)}
