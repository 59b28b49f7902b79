"""The two network heads every backend runs: a DepthNet reduced to its full-resolution disparity and a
PoseNet reduced to the motion of one pair. Plain modules, so that tracing, compiling and ONNX export
see one tensor in and tensors out."""
from __future__ import annotations

from torch import nn


class DepthHead(nn.Module):
    """DepthNet → its full-resolution disparity only: (B,3,H,W) → (B,1,H,W)."""

    def __init__(self, depth_net: nn.Module):
        super().__init__()
        self.depth_net = depth_net

    def forward(self, image):
        return self.depth_net(image)[0]


class PoseHead(nn.Module):
    """PoseNet → the motion earlier→later of the pair as (axisangle, translation), each (B,1,3)."""

    def __init__(self, pose_net: nn.Module):
        super().__init__()
        self.pose_net = pose_net

    def forward(self, pair):
        axisangle, translation = self.pose_net(pair)
        return axisangle[:, 0], translation[:, 0]
