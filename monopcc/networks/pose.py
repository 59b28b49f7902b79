"""PoseNet: a 6-channel ResNet18 on an image pair and the Monodepth2 pose decoder.

State dicts: `.encoder` = official `pose_encoder.pth`, `.decoder` = official `pose.pth` (keys `net.0..3`).
"""
import torch
from torch import nn

from monopcc.geometry import transformation_from_parameters
from monopcc.networks.resnet import WIDTH, ResnetEncoder

POSE_SCALE = 0.01  # Monodepth2's output scaling of both halves of the motion (the official weights')


class PoseDecoder(nn.Module):
    """Squeeze the deepest feature, three convolutions, global average: 6-DoF per predicted frame.

    forward(features: list whose last entry is (B,512,h,w)) -> (axisangle, translation), each
    (B,num_frames,1,3). The 0.01 scaling keeps the initial motion near identity; `rotation_scale` replaces it
    for the axis-angle half, which sets how fast rotation can move against translation under Adam.
    """

    def __init__(self, in_channels: int = 512, num_frames: int = 2, channels: int = 256,
                 rotation_scale: float = POSE_SCALE):
        super().__init__()
        if not rotation_scale > 0:
            raise ValueError(f"rotation_scale must be positive, got {rotation_scale}")
        self.num_frames, self.rotation_scale = num_frames, float(rotation_scale)
        self.net = nn.ModuleList([
            nn.Conv2d(in_channels, channels, 1),
            nn.Conv2d(channels, channels, 3, 1, 1),
            nn.Conv2d(channels, channels, 3, 1, 1),
            nn.Conv2d(channels, 6 * num_frames, 1),
        ])
        self.relu = nn.ReLU()

    def forward(self, features: list):
        out = features[-1]
        for conv in self.net[:-1]:
            out = self.relu(conv(out))
        out = self.net[-1](out).mean(dim=(2, 3))
        out = out.reshape(-1, self.num_frames, 1, 6)
        return self.rotation_scale * out[..., :3], POSE_SCALE * out[..., 3:]


class PoseNet(nn.Module):
    """Relative camera motion from two stacked RGB frames.

    forward(pair (B,6,H,W) in [0,1], earlier frame in channels 0:3) -> (axisangle, translation),
    each (B,2,1,3); index 0 is the motion used (`pose_target_to_source`). `encoder` is "resnet18" (the
    official layout at `width` 64; `width` scales the encoder and the decoder) or "efficientnet_lite0";
    `rotation_scale` is the decoder's (`PoseDecoder`).
    """

    def __init__(self, width: int = WIDTH, encoder: str = "resnet18", rotation_scale: float = POSE_SCALE):
        super().__init__()
        if encoder == "resnet18":
            self.encoder = ResnetEncoder(num_input_images=2, width=width)
        elif encoder == "efficientnet_lite0":
            from monopcc.networks.efficientnet import EfficientNetEncoder
            self.encoder = EfficientNetEncoder(num_input_images=2)
        else:
            raise ValueError(f"unknown pose encoder {encoder!r}; choose resnet18 or efficientnet_lite0")
        self.decoder = PoseDecoder(self.encoder.num_ch_enc[-1], channels=256 * width // WIDTH,
                                   rotation_scale=rotation_scale)

    def forward(self, pair: torch.Tensor):
        return self.decoder(self.encoder(pair))


def poses_target_to_sources(pose_net: PoseNet, target: torch.Tensor, sources: list, offsets) -> list:
    """T_target_to_source (B,4,4) for every source (B,3,H,W) at its frame offset, in one batched call.

    Monodepth2 convention: the earlier frame goes first in the pair and the network predicts the
    motion earlier→later, which is inverted when the source precedes the target (offset < 0).
    """
    offsets = list(offsets)
    if len(offsets) != len(sources) or 0 in offsets:
        raise ValueError(f"need one non-zero frame offset per source, got {offsets} for {len(sources)} sources")
    pairs = [torch.cat([source, target] if offset < 0 else [target, source], dim=1)
             for source, offset in zip(sources, offsets)]
    axisangle, translation = pose_net(torch.cat(pairs))
    batch = target.shape[0]
    return [transformation_from_parameters(axisangle[i * batch:(i + 1) * batch, 0],
                                           translation[i * batch:(i + 1) * batch, 0], invert=offset < 0)
            for i, offset in enumerate(offsets)]


def pose_target_to_source(pose_net: PoseNet, target: torch.Tensor, source: torch.Tensor,
                          offset: int) -> torch.Tensor:
    """T_target_to_source (B,4,4) for a source `offset` frames from the target (B,3,H,W each)."""
    return poses_target_to_sources(pose_net, target, [source], [offset])[0]
