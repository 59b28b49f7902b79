"""The step losses with real (small) networks: what each switch of the ablation changes."""
import copy
import dataclasses

import pytest
import torch

from monopcc.method.ema import EMA
from monopcc.geometry import disp_to_depth
from monopcc.method.steps import LossConfig, followup_losses, multiscale_smoothness, warmup_losses
from monopcc.networks import build_depth_net
from step_fixtures import BATCH, HEIGHT, WIDTH, make_batch, make_nets

CONFIG = LossConfig()


@pytest.fixture(scope="module")
def nets():
    return make_nets()


@pytest.fixture(scope="module")
def ema(nets):
    ema = EMA(nets)
    with torch.no_grad():  # an EMA copy that differs from the live nets, as after some training
        for p in ema.module.parameters():
            p.add_(0.01 * torch.randn_like(p))
    return ema


@pytest.fixture(scope="module")
def batch():
    return make_batch()


@pytest.fixture(scope="module")
def followup(nets, ema, batch):
    """Follow-up losses (forward only) for a set of switches, each computed once per module."""
    cache = {}

    def run(**switches):
        key = tuple(sorted(switches.items()))
        if key not in cache:
            config = dataclasses.replace(CONFIG, **switches)
            first = ema.module if config.ema else nets
            with torch.no_grad():
                cache[key] = followup_losses(nets["depth"], nets["pose"], first["depth"], first["pose"], batch, config)
        return cache[key]
    return run


@pytest.fixture(scope="module")
def warmup(nets, batch):
    return warmup_losses(nets["depth"], nets["pose"], batch, CONFIG)


def test_lite_depth_net_gives_four_sigmoid_scales():
    net = build_depth_net("lite").eval()
    with torch.no_grad():
        disparities = net(torch.rand(1, 3, HEIGHT, WIDTH))
    assert [tuple(d.shape) for d in disparities] == [(1, 1, HEIGHT >> s, WIDTH >> s) for s in range(4)]
    assert all(((d > 0) & (d < 1)).all() for d in disparities)
    with pytest.raises(ValueError, match="unknown depth net"):
        build_depth_net("resnet50")


def test_warmup_losses_are_finite_and_logged(warmup):
    assert warmup["loss"].requires_grad and warmup["loss"].dim() == 0
    assert set(warmup) == {"loss", "photometric", "smoothness", "automask"}
    assert all(isinstance(v, float) for k, v in warmup.items() if k != "loss")
    assert warmup["loss"].item() == pytest.approx(warmup["photometric"] + warmup["smoothness"], rel=1e-5)
    assert 0.0 < warmup["automask"] <= 1.0


def test_smoothness_is_weighted_per_scale(nets, batch, warmup):
    with torch.no_grad():
        disparities = nets["depth"](batch["frames_aug"][:, 0])
    expected = CONFIG.smoothness_weight * multiscale_smoothness(disparities, batch["frames"][:, 0]).item()
    assert warmup["smoothness"] == pytest.approx(expected, rel=1e-4)


def test_static_frames_are_auto_masked(nets, warmup):
    still = make_batch()
    still["frames"] = still["frames"][:, :1].expand(-1, 3, -1, -1, -1).contiguous()
    still["frames_aug"] = still["frames"]
    with torch.no_grad():
        out = warmup_losses(nets["depth"], nets["pose"], still, CONFIG)
    assert out["automask"] < 0.5 < warmup["automask"]


def test_followup_without_cycle_is_the_warmup_objective(followup, warmup):
    assert followup(cycle=False)["loss"].item() == pytest.approx(warmup["loss"].item(), rel=1e-6)


def test_followup_full_method_logs_every_term(followup):
    out = followup()
    assert set(out) == {"loss", "photometric", "smoothness", "pcp"}
    assert out["loss"].item() == pytest.approx(out["photometric"] + out["smoothness"] + CONFIG.pcp_weight * out["pcp"],
                                               rel=1e-5)
    assert out["pcp"] > 0


def test_pcp_weight_is_the_one_switch(followup):
    with_pcp, without, doubled = followup(), followup(pcp_weight=0.0), followup(pcp_weight=2.0)
    assert "pcp" not in without
    assert without["photometric"] == pytest.approx(with_pcp["photometric"], rel=1e-6)
    assert doubled["loss"].item() - without["loss"].item() == pytest.approx(2 * with_pcp["pcp"], rel=1e-4)


def test_stm_switch_changes_the_compared_image(followup):
    assert followup(stm=False)["photometric"] != pytest.approx(followup()["photometric"], rel=1e-3)


def test_ema_first_warp_gets_no_gradient_but_live_first_warp_does(nets, batch):
    first = copy.deepcopy(nets)  # trainable, so only the step decides whether it gets gradients
    out = followup_losses(nets["depth"], nets["pose"], first["depth"], first["pose"], batch, CONFIG)
    out["loss"].backward()
    assert all(p.grad is None for p in first.parameters())
    nets.zero_grad(set_to_none=True)
    config = dataclasses.replace(CONFIG, ema=False)
    out = followup_losses(nets["depth"], nets["pose"], first["depth"], first["pose"], batch, config)
    out["loss"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in first["depth"].parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in first["pose"].parameters())
    nets.zero_grad(set_to_none=True)


def test_bad_batch_is_a_clear_error(nets, batch):
    with pytest.raises(ValueError, match="frame offsets"):
        warmup_losses(nets["depth"], nets["pose"], batch, dataclasses.replace(CONFIG, frame_offsets=(-2, -1, 1)))
    assert batch["frames"].shape[:2] == (BATCH, 3)


def test_release_settings_change_the_cycle_term_and_only_it(followup):
    paper = followup(pcp_weight=0.0)
    for change in ({"stm_amplitude_mix": 0.5}, {"stm_all_axes": True}, {"stm_zero_out_of_range": True},
                   {"source_reduction": "mean"}):
        out = followup(pcp_weight=0.0, **change)
        assert out["photometric"] != pytest.approx(paper["photometric"], rel=1e-4), change
        assert out["smoothness"] == pytest.approx(paper["smoothness"], rel=1e-6), change
    # the mean over sources is never below their per-pixel minimum
    assert followup(pcp_weight=0.0, source_reduction="mean")["photometric"] >= paper["photometric"]


def test_pcp_variants_l1_and_frozen_imagenet_features(nets, batch):
    from monopcc.training.trainer import frozen_imagenet_encoder
    net = frozen_imagenet_encoder()
    outs = {}
    for distance in ("cosine", "l1"):
        for features in ("ema", "imagenet"):
            config = dataclasses.replace(CONFIG, pcp_distance=distance, pcp_features=features, pcp_levels=(1, 2))
            outs[distance, features] = followup_losses(nets["depth"], nets["pose"], nets["depth"], nets["pose"],
                                                       batch, config, net)["pcp"]
    assert len({round(v, 6) for v in outs.values()}) == 4 and all(v > 0 for v in outs.values())
    with pytest.raises(ValueError, match="frozen perceptual network"):
        followup_losses(nets["depth"], nets["pose"], nets["depth"], nets["pose"], batch,
                        dataclasses.replace(CONFIG, pcp_features="imagenet"))


def test_abt_makes_forward_warping_blind_to_a_source_gain(nets, batch):
    from monopcc.method.losses import affine_brightness_transform
    image, target = torch.rand(2, 3, 8, 8), torch.rand(2, 3, 8, 8)
    torch.testing.assert_close(affine_brightness_transform(0.6 * image + 0.1, target),
                               affine_brightness_transform(image, target), atol=1e-5, rtol=0)
    darker = dict(batch, frames=torch.cat([batch["frames"][:, :1], 0.5 * batch["frames"][:, 1:]], 1))
    plain_config = dataclasses.replace(CONFIG, automask=False)
    abt_config = dataclasses.replace(plain_config, abt=True)
    plain = [warmup_losses(nets["depth"], nets["pose"], b, plain_config)["photometric"] for b in (batch, darker)]
    matched = [warmup_losses(nets["depth"], nets["pose"], b, abt_config)["photometric"] for b in (batch, darker)]
    assert abs(matched[1] - matched[0]) < abs(plain[1] - plain[0]) / 5


def test_normalised_depth_makes_the_warps_blind_to_the_depth_scale(nets, batch):
    from monopcc.method.steps import warp_depth
    sigmoid = torch.rand(2, 1, 8, 10) * 0.5 + 0.1
    depth = disp_to_depth(sigmoid, CONFIG.min_depth, CONFIG.max_depth)[1]
    min_disp, max_disp = 1 / CONFIG.max_depth, 1 / CONFIG.min_depth
    twice_as_far = (1 / (2 * depth) - min_disp) / (max_disp - min_disp)  # the sigmoid of 2·D
    torch.testing.assert_close(warp_depth(sigmoid, CONFIG), depth)
    normalised = dataclasses.replace(CONFIG, normalise_depth=True)
    torch.testing.assert_close(warp_depth(twice_as_far, normalised), warp_depth(sigmoid, normalised))
    torch.testing.assert_close(warp_depth(sigmoid, normalised).mean(dim=(1, 2, 3)), torch.ones(2))
    plain, scale_free = (warmup_losses(nets["depth"], nets["pose"], batch, c)["photometric"] for c in (CONFIG, normalised))
    assert scale_free != plain


@pytest.mark.parametrize("setting, value", [("source_reduction", "max"), ("stm_amplitude_mix", 1.5),
                                            ("pcp_distance", "l2"), ("pcp_features", "vgg"), ("pcp_levels", (5,)),
                                            ("pcp_weight", -1.0), ("abt", 1),
                                            ("normalise_depth", "yes"), ("motion", "imu"),
                                            ("odometry_scale", 0.0), ("flow_fallback", "drop"), ("flow_length", "imu"),
                                            ("scale_anchor", -0.1)])
def test_invalid_loss_settings_are_refused_by_name(setting, value):
    with pytest.raises(ValueError, match=setting):
        LossConfig(**{setting: value})


class _FixedDepth(torch.nn.Module):
    """A DepthNet stand-in that predicts one fixed depth (B,1,H,W) in model units, as its sigmoid disparity."""

    def __init__(self, depth: torch.Tensor):
        super().__init__()
        min_disp, max_disp = 1 / CONFIG.max_depth, 1 / CONFIG.min_depth
        self.disparity = (1 / depth - min_disp) / (max_disp - min_disp)

    def forward(self, images):
        return [self.disparity]


def test_known_motion_drives_the_warp_in_model_units_and_trains_the_pose_net_by_regression():
    """The plane scene (metres) with its true depth in units of 0.5 m: with the known motion and the right
    odometry_scale the warm-up's photometric term is the interpolation error alone; a wrong scale or no known
    motion (the untrained PoseNet) is far worse. The PoseNet's gradient comes from the regression term only."""
    from plane_scene import make_plane_scene
    from monopcc.method.losses import pose_regression_loss
    scene = make_plane_scene()
    frames = torch.stack([scene.target, scene.source], dim=1)  # (1, 2, 3, H, W): the target, one source
    batch = {"frames": frames, "frames_aug": frames, "K": scene.K, "inv_K": scene.inv_K,
             "T_target_to_sources": scene.T_target_to_source[:, None]}
    depth_net, pose_net = _FixedDepth(scene.depth_target / 0.5), make_nets()["pose"]
    known = dataclasses.replace(CONFIG, frame_offsets=(1,), automask=False, smoothness_weight=0.0,
                                motion="odometry", odometry_scale=0.5)
    losses = {scale: warmup_losses(depth_net, pose_net, batch, dataclasses.replace(known, odometry_scale=scale))
              for scale in (0.5, 0.25)}
    posenet = warmup_losses(depth_net, pose_net, batch, dataclasses.replace(known, motion="posenet"))
    assert losses[0.5]["photometric"] < 0.01
    assert 4 * losses[0.5]["photometric"] < min(losses[0.25]["photometric"], posenet["photometric"])
    assert "pose" not in posenet and losses[0.5]["pose"] > 0

    pose_grads = torch.autograd.grad(losses[0.5]["loss"], list(pose_net.decoder.parameters()))
    assert any(g.abs().sum() > 0 for g in pose_grads)
    with torch.no_grad():  # another PoseNet: the regression term changes, the warp does not
        for p in pose_net.decoder.parameters():
            p.add_(0.1 * torch.randn_like(p))
    moved = warmup_losses(depth_net, pose_net, batch, known)
    assert moved["photometric"] == losses[0.5]["photometric"] and moved["pose"] != losses[0.5]["pose"]

    T = scene.T_target_to_source
    shifted = T.clone()
    shifted[:, :3, 3] += torch.tensor([0.03, 0.0, -0.04])
    points = torch.cat([torch.rand(1, 3, 100), torch.ones(1, 1, 100)], dim=1)
    assert pose_regression_loss([T], [T], points) == 0
    torch.testing.assert_close(pose_regression_loss([shifted], [T], points), torch.tensor(0.05))
    turned = T @ torch.tensor([[1.0, -0.01, 0, 0], [0.01, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]])
    twice_as_far = torch.cat([2 * points[:, :3], points[:, 3:]], dim=1)
    torch.testing.assert_close(pose_regression_loss([turned], [T], twice_as_far),
                               2 * pose_regression_loss([turned], [T], points))


def test_known_motion_drives_both_warps_of_the_cycle(nets, ema, batch):
    """In follow-up with known motion, neither the live nor the first-warp PoseNet moves the photometric term."""
    from monopcc.geometry import transformation_from_parameters
    motion = transformation_from_parameters(torch.tensor([[[0.01, -0.02, 0.005]]]), torch.tensor([[[0.02, 0.0, 0.05]]]))
    known = dict(batch, T_target_to_sources=torch.stack([torch.linalg.inv(motion[0]), motion[0]]).expand(BATCH, 2, 4, 4))
    odometry = dataclasses.replace(CONFIG, motion="odometry")
    live, first = copy.deepcopy(nets["pose"]), copy.deepcopy(ema.module["pose"])

    def photometric(config):
        with torch.no_grad():
            losses = followup_losses(nets["depth"], live, ema.module["depth"], first, known, config)
        return losses["photometric"], losses.get("pose")

    before = {name: photometric(c) for name, c in (("odometry", odometry), ("posenet", CONFIG))}
    with torch.no_grad():
        for p in list(live.decoder.parameters()) + list(first.decoder.parameters()):
            p.add_(0.1 * torch.randn_like(p))
    after = {name: photometric(c) for name, c in (("odometry", odometry), ("posenet", CONFIG))}
    assert after["odometry"][0] == before["odometry"][0] and after["odometry"][1] != before["odometry"][1]
    assert after["posenet"][0] != before["posenet"][0] and before["posenet"][1] is None


def test_known_motion_needs_the_batch_s_motion_and_a_free_depth_scale(nets, batch):
    config = dataclasses.replace(CONFIG, motion="odometry")
    with pytest.raises(ValueError, match="needs batches with T_target_to_sources"):
        warmup_losses(nets["depth"], nets["pose"], batch, config)
    unposed = dict(batch, T_target_to_sources=torch.full((BATCH, 2, 4, 4), float("nan")))
    with pytest.raises(ValueError, match="must be finite"):
        warmup_losses(nets["depth"], nets["pose"], unposed, config)
    with pytest.raises(ValueError, match="motion"):
        LossConfig(motion="odometry", normalise_depth=True)


def test_flow_motion_takes_rotation_and_direction_from_the_batch_and_length_from_the_pose_net():
    """The plane scene with its true motion given as a two-view motion (unit translation): the warp turns and
    heads as the flow says and goes as far as the PoseNet says, so the photometric term reaches the
    interpolation error exactly when the PoseNet's length is right; the photometric gradient reaches the
    PoseNet's translation and not its rotation; a flagged pair moves with the PoseNet's whole motion."""
    from plane_scene import make_plane_scene
    from monopcc.method.steps import (forward_photometric, full_resolution_depths, two_view_motion, views_from_batch,
                                      warp_motion)
    scene = make_plane_scene()
    frames = torch.stack([scene.target, scene.source], dim=1)
    T = scene.T_target_to_source.clone()
    length = T[:, :3, 3].norm()
    T[:, :3, 3] /= length
    batch = {"frames": frames, "frames_aug": frames, "K": scene.K, "inv_K": scene.inv_K,
             "T_target_to_sources": T[:, None], "motion_usable": torch.tensor([[True]])}
    config = dataclasses.replace(CONFIG, frame_offsets=(1,), automask=False, smoothness_weight=0.0, motion="flow",
                                 flow_length="posenet")
    depth_net = _FixedDepth(scene.depth_target)

    class _Translation(torch.nn.Module):  # a PoseNet stand-in: no rotation, a translation of learnt length
        def __init__(self, value):
            super().__init__()
            self.axisangle = torch.nn.Parameter(torch.zeros(1, 1, 1, 3))
            self.translation = torch.nn.Parameter(torch.tensor(value).reshape(1, 1, 1, 3))

        def forward(self, pairs):
            return self.axisangle.expand(len(pairs), 1, 1, 3), self.translation.expand(len(pairs), 1, 1, 3)

    right = _Translation([0.0, 0.0, float(length)])   # right length, wrong direction: only its length counts
    short = _Translation([0.0, 0.0, 0.5 * float(length)])
    exact, too_short = (warmup_losses(depth_net, net, batch, config) for net in (right, short))
    assert exact["photometric"] < 0.01 and 4 * exact["photometric"] < too_short["photometric"]
    views = views_from_batch(batch, config)
    depths = full_resolution_depths(depth_net(frames[:, 0]), *frames.shape[-2:], config)
    T_warp, _ = warp_motion(short, views, batch, depths[0], config)
    photometric_grad = torch.autograd.grad(forward_photometric(views, depths, T_warp, config)[0],
                                           [short.axisangle, short.translation])
    assert photometric_grad[0].abs().sum() == 0 and photometric_grad[1].abs().sum() > 0
    assert exact["pose"] > 0  # the regression pulls the PoseNet's direction onto the flow's

    predicted = [scene.T_target_to_source * 0 + torch.eye(4)]
    predicted[0][:, 2, 3] = 0.3
    flagged = dict(batch, motion_usable=torch.tensor([[False]]))
    assert torch.equal(two_view_motion(predicted, flagged, scene.depth_target, config)[0], predicted[0])
    torch.testing.assert_close(two_view_motion(predicted, batch, scene.depth_target, config)[0][:, :3, :3], scene.T_target_to_source[:, :3, :3])
    torch.testing.assert_close(two_view_motion(predicted, batch, scene.depth_target, config)[0][:, :3, 3].norm(), torch.tensor(0.3))
    with pytest.raises(ValueError, match="motion_usable"):
        warmup_losses(depth_net, right, {k: v for k, v in batch.items() if k != "motion_usable"}, config)


def _triangulated_plane():
    """The plane scene, its true translation length, its motion with a unit translation, and points (1,N,3) on a
    grid of the target, triangulated with that unit translation (depth ÷ length)."""
    from plane_scene import make_plane_scene
    scene = make_plane_scene()
    length = scene.T_target_to_source[:, :3, 3].norm()
    unit = scene.T_target_to_source.clone()
    unit[:, :3, 3] /= length
    height, width = scene.depth_target.shape[-2:]
    ys, xs = torch.meshgrid(torch.arange(3, height, 7.0), torch.arange(2, width, 9.0), indexing="ij")
    z = scene.depth_target[0, 0, ys.long(), xs.long()] / length
    return scene, length, unit, torch.stack([xs / (width - 1), ys / (height - 1), z], dim=-1).reshape(1, -1, 3)


def test_flow_length_by_triangulation_aligns_the_pair_s_points_with_the_depth():
    """Points triangulated with the unit translation (depth ÷ the true length) give the warp the true length
    at the true depth, whatever the PoseNet predicts; at twice the depth, twice the length (the ratio is what
    the flow fixes); a pair without points moves with the PoseNet."""
    from monopcc.geometry import triangulation_scale
    from monopcc.method.steps import two_view_motion
    scene, length, unit, points = _triangulated_plane()
    points = torch.cat([points, torch.full((1, 5, 3), float("nan"))], dim=1)  # padding rows are ignored
    torch.testing.assert_close(triangulation_scale(scene.depth_target, points), length[None])
    torch.testing.assert_close(triangulation_scale(2 * scene.depth_target, points), 2 * length[None])
    batch = {"T_target_to_sources": unit[:, None], "motion_usable": torch.tensor([[True]]),
             "two_view_points": points[:, None]}
    config = dataclasses.replace(CONFIG, frame_offsets=(1,), motion="flow", flow_length="triangulation")
    predicted = [torch.eye(4)[None].clone()]
    predicted[0][:, 2, 3] = 5.0
    torch.testing.assert_close(two_view_motion(predicted, batch, scene.depth_target, config)[0],
                               scene.T_target_to_source)
    empty = dict(batch, two_view_points=torch.full_like(points[:, None], float("nan")))
    assert torch.equal(two_view_motion(predicted, empty, scene.depth_target, config)[0], predicted[0])


def test_scale_anchor_holds_the_depth_scale_that_a_triangulated_length_leaves_free():
    """With the triangulated length, the plane scene's photometric term is the same at D and at 1.5·D (the warp
    scales its length with the depth): nothing in it fixes the scale. The anchor term is there only then, is
    larger at the scale farther from √(min · max) and its gradient pulls the depth towards it."""
    scene, _, unit, points = _triangulated_plane()
    points = points[:, None]
    frames = torch.stack([scene.target, scene.source], dim=1)
    batch = {"frames": frames, "frames_aug": frames, "K": scene.K, "inv_K": scene.inv_K,
             "T_target_to_sources": unit[:, None], "motion_usable": torch.tensor([[True]]), "two_view_points": points}
    config = dataclasses.replace(CONFIG, frame_offsets=(1,), automask=False, smoothness_weight=0.0, motion="flow",
                                 flow_length="triangulation")
    assert config.anchors_scale
    pose_net = make_nets()["pose"]
    near, far = (warmup_losses(_FixedDepth(k * scene.depth_target), pose_net, batch, config) for k in (1.0, 1.5))
    assert near["photometric"] == pytest.approx(far["photometric"], rel=1e-3, abs=1e-4)
    middle = (CONFIG.min_depth * CONFIG.max_depth) ** 0.5
    assert float(scene.depth_target.mean()) < 1.5 * float(scene.depth_target.mean()) < middle
    assert 0 < far["scale_anchor"] < near["scale_anchor"]
    depth = scene.depth_target.clone().requires_grad_()
    from monopcc.method.losses import scale_anchor_loss
    (grad,) = torch.autograd.grad(scale_anchor_loss(depth, middle), depth)
    assert (grad < 0).all()  # descending the gradient deepens every pixel, towards the anchor
    assert float(scale_anchor_loss(torch.full((2, 1, 4, 4), middle), middle)) < 1e-12
    for unanchored in (dataclasses.replace(config, scale_anchor=0.0), dataclasses.replace(config, flow_length="posenet")):
        assert not unanchored.anchors_scale
        assert "scale_anchor" not in warmup_losses(_FixedDepth(scene.depth_target), pose_net, batch, unanchored)
