"""DepthNets and PoseNet. `build_depth_net` picks a DepthNet by name."""
from monopcc.networks.lite import LiteDepthNet
from monopcc.networks.pose import PoseNet, pose_target_to_source, poses_target_to_sources

DEPTH_NETS = ("lite", "efficientnet_lite0", "monovit")


def build_depth_net(name: str, **kwargs):
    """A DepthNet by name: "lite" (ResNet18, `LiteDepthNet`), "efficientnet_lite0"
    (`EfficientNetDepthNet`) or "monovit" (`MonoViTDepthNet`)."""
    if name == "lite":
        return LiteDepthNet(**kwargs)
    if name == "efficientnet_lite0":
        from monopcc.networks.efficientnet import EfficientNetDepthNet
        return EfficientNetDepthNet(**kwargs)
    if name == "monovit":
        from monopcc.networks.monovit import MonoViTDepthNet
        return MonoViTDepthNet(**kwargs)
    raise ValueError(f"unknown depth net {name!r}; choose one of {', '.join(DEPTH_NETS)}")


__all__ = ["DEPTH_NETS", "LiteDepthNet", "PoseNet", "build_depth_net", "pose_target_to_source", "poses_target_to_sources"]
