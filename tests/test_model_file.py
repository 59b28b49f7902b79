"""The exported-model file: round trip, fp16 storage, atomic writes, and refusal of bad files."""
import os
import pickle

import numpy as np
import pytest
import torch

from monopcc.inference.model_file import FORMAT, ModelFileError, export_model, load_model, read_model_file
from monopcc.networks import PoseNet, build_depth_net

K = [[0.82, 0.0, 0.5], [0.0, 1.02, 0.5], [0.0, 0.0, 1.0]]
META = dict(depth_net_name="lite", depth_net_kwargs={}, input_height=64, input_width=96, K_normalised=K,
            min_depth=0.1, max_depth=100.0, depth_unit="m", metric_scale=0.05)


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    depth_net, pose_net = build_depth_net("lite"), PoseNet()
    # Non-trivial BatchNorm statistics, so that a file that lost its buffers would give other outputs.
    depth_net.train()(torch.rand(2, 3, 64, 96))
    pose_net.train()(torch.rand(2, 6, 64, 96))
    return depth_net.eval(), pose_net.eval()


@pytest.fixture(scope="module")
def model_path(nets, tmp_path_factory):
    path = tmp_path_factory.mktemp("model") / "model.pt"
    export_model(path, *nets, provenance={"command": "monopcc-train x", "step": 7}, **META)
    return path


def test_round_trip_gives_the_same_networks_and_metadata(nets, model_path):
    loaded = load_model(model_path)
    assert not loaded.depth_net.training and not loaded.pose_net.training
    image, pair = torch.rand(1, 3, 64, 96), torch.rand(1, 6, 64, 96)
    with torch.no_grad():
        for a, b in zip(nets[0](image), loaded.depth_net(image)):
            assert torch.equal(a, b)
        assert all(torch.equal(a, b) for a, b in zip(nets[1](pair), loaded.pose_net(pair)))
    assert (loaded.input_height, loaded.input_width, loaded.depth_unit) == (64, 96, "m")
    assert loaded.metric_scale == 0.05
    assert loaded.min_depth == pytest.approx(0.1) and loaded.max_depth == pytest.approx(100.0)
    assert loaded.depth_range_m == pytest.approx((0.005, 5.0))
    np.testing.assert_array_equal(loaded.K_normalised, np.array(K))
    assert loaded.provenance == {"command": "monopcc-train x", "step": "7"}
    assert not [p for p in os.listdir(model_path.parent) if p != "model.pt"], "temporary file left behind"


def test_float16_storage_halves_the_file_and_loads_as_float32(nets, model_path, tmp_path):
    small = export_model(tmp_path / "small.pt", *nets, weights_dtype=torch.float16, **META)
    assert small.stat().st_size < 0.55 * model_path.stat().st_size
    loaded = load_model(small)
    assert all(p.dtype == torch.float32 for p in loaded.depth_net.parameters())
    image = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        assert torch.allclose(nets[0](image)[0], loaded.depth_net(image)[0], atol=2e-3)


def test_export_replaces_an_existing_file_whole(nets, tmp_path):
    path = tmp_path / "m.pt"
    path.write_bytes(b"old contents")
    export_model(path, *nets, **{**META, "metric_scale": 2.0})
    assert load_model(path).metric_scale == 2.0


@pytest.mark.parametrize("change, message", [
    ({"depth_unit": "cm"}, "depth_unit"),
    ({"min_depth": 5.0, "max_depth": 1.0}, "min_depth"),
    ({"K_normalised": [[1.0, 0.0], [0.0, 1.0]]}, "K_normalised"),
    ({"input_height": 100}, "multiples of 32"),
])
def test_export_refuses_bad_metadata(nets, tmp_path, change, message):
    with pytest.raises(ModelFileError, match=message):
        export_model(tmp_path / "bad.pt", *nets, **{**META, **change})
    assert not (tmp_path / "bad.pt").exists()


def _rewrite(model_path, tmp_path, edit):
    payload = read_model_file(model_path)
    edit(payload)
    path = tmp_path / "edited.pt"
    torch.save(payload, path)
    return path


def _nan_weight(payload):
    payload["depth_state_dict"]["encoder.encoder.conv1.weight"][0, 0, 0, 0] = float("nan")


@pytest.mark.parametrize("edit, message", [
    (lambda p: p.update(format="other"), "not a monopcc-model file"),
    (lambda p: p.pop("pose_state_dict"), "missing key 'pose_state_dict'"),
    (lambda p: p.update(version=99), "newer"),
    (lambda p: p["depth_state_dict"].pop("decoder.dispconv.0.conv.weight"), "depth weights do not fit"),
    (lambda p: p["pose_state_dict"].update({"decoder.net.3.weight": torch.zeros(3, 256, 1, 1)}), "pose weights"),
    (_nan_weight, "NaN"),
    (lambda p: p.update(depth_net="resnet9000"), "cannot build depth network"),
    (lambda p: p.pop("min_depth_m"), "min_depth_m"),
    (lambda p: p.update(max_depth_m="far"), "max_depth_m"),
])
def test_load_refuses_damaged_files_naming_them(model_path, tmp_path, edit, message):
    path = _rewrite(model_path, tmp_path, edit)
    with pytest.raises(ModelFileError, match=message) as error:
        load_model(path)
    assert str(path) in str(error.value)


def test_the_file_states_its_depth_limits_in_metres_and_version_1_files_keep_loading(model_path, tmp_path):
    """Version 2 states the limits in metres at the stored scale; a version 1 file, with the limits in model
    units, loads to the same limits."""
    payload = read_model_file(model_path)
    assert payload["version"] == 2 and "min_depth" not in payload
    assert (payload["min_depth_m"], payload["max_depth_m"]) == pytest.approx((0.1 * 0.05, 100.0 * 0.05))

    def to_version_1(p):
        p.update(version=1, min_depth=0.1, max_depth=100.0)
        del p["min_depth_m"], p["max_depth_m"]

    old = load_model(_rewrite(model_path, tmp_path, to_version_1))
    assert (old.min_depth, old.max_depth, old.depth_range_m) == (0.1, 100.0, pytest.approx((0.005, 5.0)))
    with pytest.raises(ModelFileError, match="'min_depth'"):
        load_model(_rewrite(model_path, tmp_path, lambda p: p.update(version=1)))


def test_truncated_and_missing_files_are_refused(model_path, tmp_path):
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(model_path.read_bytes()[:4096])
    with pytest.raises(ModelFileError, match="not a readable model file"):
        load_model(truncated)
    with pytest.raises(ModelFileError, match="not found"):
        load_model(tmp_path / "absent.pt")


class _Payload:
    def __reduce__(self):
        return (os.system, ("touch " + str(_Payload.marker),))


def test_a_pickle_carrying_code_is_refused_without_running_it(tmp_path):
    _Payload.marker = tmp_path / "code-ran"
    path = tmp_path / "evil.pt"
    torch.save({"format": FORMAT, "payload": _Payload()}, path, pickle_protocol=pickle.HIGHEST_PROTOCOL)
    with pytest.raises(ModelFileError, match="not a readable model file"):
        load_model(path)
    assert not _Payload.marker.exists()


def test_init_pose_from_takes_the_pose_net_alone(tmp_path):
    from monopcc.training.init_weights import init_from
    torch.manual_seed(0)
    source = tmp_path / "source.pt"
    export_model(source, build_depth_net("lite", width=8), PoseNet(width=8), depth_net_name="lite",
                 depth_net_kwargs={"width": 8}, pose_net_kwargs={"width": 8}, input_height=64, input_width=64,
                 K_normalised=np.eye(3), min_depth=0.1, max_depth=100.0)
    depth_net, pose_net = build_depth_net("lite", width=8), PoseNet(width=8)
    depth_before = {k: v.clone() for k, v in depth_net.state_dict().items()}
    init_from(None, pose_net, source)
    stored = torch.load(source, weights_only=True)
    assert all(torch.equal(v, stored["pose_state_dict"][k]) for k, v in pose_net.state_dict().items())
    assert all(torch.equal(v, depth_before[k]) for k, v in depth_net.state_dict().items())


def test_light_blend_writes_the_bundled_light_model_and_bare_names_find_the_bundled_models(model_path, tmp_path, capsys):
    """models/monopcc_efficientnet_light.pt is what `monopcc-light-blend` writes from the default model (models/
    README.md's command): the same weights, the blend and the depth range set; a bare bundled name resolves to
    the shipped file, and the default stays the synthetic model whatever the names sort to."""
    from pathlib import Path

    from monopcc.inference.model_file import BUNDLED_MODEL, bundled_model_path, resolve_model
    from training import light_blend
    default = bundled_model_path()
    assert default.name == BUNDLED_MODEL == "monopcc_efficientnet_synthetic.pt"
    assert light_blend.main([str(default), str(tmp_path / "light.pt")]) == 0
    written, shipped = read_model_file(tmp_path / "light.pt"), read_model_file(bundled_model_path(
        "monopcc_efficientnet_light.pt"))
    source = read_model_file(default)
    assert written["depth_net_kwargs"] == {**source["depth_net_kwargs"], "light_blend": 0.75,
                                           "depth_range": [0.004355, 1.3066]}
    for payload in (written, shipped):
        assert payload["depth_net_kwargs"] == written["depth_net_kwargs"]
        assert payload["provenance"] == written["provenance"] and "light_blend" in payload["provenance"]
        for name in ("depth_state_dict", "pose_state_dict"):
            assert payload[name].keys() == source[name].keys()
            assert all(torch.equal(payload[name][k], source[name][k]) for k in source[name])
    light = resolve_model("monopcc_efficientnet_light.pt")
    assert light.path == bundled_model_path("monopcc_efficientnet_light.pt") and light.depth_net.light_blend == 0.75
    with pytest.raises(ModelFileError, match="missing.pt: model file not found"):
        resolve_model(str(tmp_path / "missing.pt"))
    with pytest.raises(FileNotFoundError, match="no bundled model nosuch.pt"):
        resolve_model("nosuch.pt")
    assert light_blend.main([str(model_path), str(tmp_path / "lite.pt")]) == 2  # a ResNet18 "lite" DepthNet
    assert "efficientnet_lite0" in capsys.readouterr().err and not (tmp_path / "lite.pt").exists()
    assert light_blend.main([str(default), str(tmp_path / "bad.pt"), "--weight", "1.0"]) == 2
    assert "light_blend must be in [0, 1)" in capsys.readouterr().err and not Path(tmp_path / "bad.pt").exists()


def test_the_bundled_exposure_model_keeps_the_default_s_pose_net_and_ignores_the_exposure():
    """models/monopcc_efficientnet_exposure.pt (models/README.md): the default model's PoseNet bit for bit (held
    whole while its depth was fine-tuned, so the odometry's metres are the default's) and the same limits and
    scale; its depth on the sample bag's frames barely moves under an exposure change x ↦ 0.6·x + 12 or a halving,
    which moves the default model's depth several times as much."""
    from benchmarks.common import SAMPLE_BAG, sample_frames
    from monopcc.inference.engine import Engine, abs_rel
    from monopcc.inference.model_file import resolve_model
    default, exposure = resolve_model("monopcc_efficientnet_synthetic.pt"), resolve_model("monopcc_efficientnet_exposure.pt")
    assert exposure.depth_net_kwargs == {**default.depth_net_kwargs, "exposure_norm": True}
    assert (exposure.min_depth, exposure.max_depth, exposure.metric_scale) == (default.min_depth, default.max_depth,
                                                                               default.metric_scale)
    held, original = exposure.pose_net.state_dict(), default.pose_net.state_dict()
    assert held.keys() == original.keys() and all(torch.equal(held[k], original[k]) for k in original)

    def moved(model, frame, gain, offset):
        engine = Engine.from_model(model, backend="fp32")
        changed = np.clip(frame.astype(np.float32) * gain + offset, 0, 255).astype(np.uint8)
        depth, other = engine.infer(frame).depth, engine.infer(changed).depth
        return abs_rel(other * np.median(depth) / np.median(other), depth)

    for frame in sample_frames(SAMPLE_BAG, 2):
        for gain, offset in ((0.6, 12.0), (0.5, 0.0)):
            assert moved(exposure, frame, gain, offset) < 0.02 < 0.04 < moved(default, frame, gain, offset)
