"""Narrow lite networks (the bundled model's) keep the official parameter names and survive export."""
import pytest
import torch

from monopcc.geometry import SCARED_K_NORMALISED
from monopcc.inference.model_file import export_model, load_model
from monopcc.networks import PoseNet, build_depth_net


def test_narrow_networks_keep_the_official_names_and_scale_their_channels():
    full, narrow = PoseNet(), PoseNet(width=16)
    assert list(full.state_dict()) == list(narrow.state_dict())
    assert narrow.encoder.num_ch_enc == (16, 16, 32, 64, 128)
    assert narrow.encoder.state_dict()["encoder.conv1.weight"].shape == (16, 6, 7, 7)
    depth = build_depth_net("lite", width=16)
    assert list(depth.state_dict()) == list(build_depth_net("lite").state_dict())
    features = depth.encoder(torch.rand(1, 3, 64, 96))
    assert [f.shape[1] for f in features] == [16, 16, 32, 64, 128]
    assert [d.shape[-2:] for d in depth(torch.rand(1, 3, 64, 96))] == [(64, 96), (32, 48), (16, 24), (8, 12)]


def test_export_records_the_widths_of_both_networks(tmp_path):
    torch.manual_seed(0)
    depth, pose = build_depth_net("lite", width=16), PoseNet(width=16, rotation_scale=0.05)
    path = export_model(tmp_path / "m.pt", depth, pose, depth_net_name="lite", depth_net_kwargs={"width": 16},
                        pose_net_kwargs={"width": 16, "rotation_scale": 0.05}, input_height=64, input_width=96,
                        K_normalised=SCARED_K_NORMALISED, min_depth=0.1, max_depth=100.0)
    model = load_model(path)
    assert model.pose_net_kwargs == {"width": 16, "rotation_scale": 0.05}
    pair = torch.rand(1, 6, 64, 96)
    for mine, loaded, x in ((pose.eval(), model.pose_net, pair), (depth.eval(), model.depth_net, pair[:, :3])):
        with torch.no_grad():
            torch.testing.assert_close(loaded(x), mine(x))


def test_rotation_scale_scales_the_axis_angle_alone():
    torch.manual_seed(0)
    default, scaled = PoseNet(width=16), PoseNet(width=16, rotation_scale=0.05)
    scaled.load_state_dict(default.state_dict())
    pair = torch.rand(2, 6, 64, 96)
    with torch.no_grad():
        (axisangle, translation), (axisangle_5x, translation_5x) = default.eval()(pair), scaled.eval()(pair)
    torch.testing.assert_close(axisangle_5x, 5 * axisangle)
    torch.testing.assert_close(translation_5x, translation)
    with pytest.raises(ValueError, match="rotation_scale"):
        PoseNet(width=16, rotation_scale=0.0)
