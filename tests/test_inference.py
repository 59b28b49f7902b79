"""monopcc.inference.engine.Engine on the real lite networks, at a small size."""
import copy
import importlib.util
import sys

import cv2
import numpy as np
import pytest
import torch

from monopcc.geometry import SCARED_K_NORMALISED, disp_to_depth
from monopcc.inference.backends import BackendUnavailable, cpu_supports_bf16, default_backend, resolve_backend
from monopcc.inference.engine import Engine, NonFiniteOutput, abs_rel, parity
from monopcc.inference.textures import warmup_frames
from monopcc.networks import PoseNet, build_depth_net, pose_target_to_source

H, W = 64, 96


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    return build_depth_net("lite").eval(), PoseNet().eval()


def _engine(nets, **kwargs):
    settings = dict(input_height=H, input_width=W, min_depth=0.1, max_depth=100.0, backend="fp32", warmup=1)
    settings.update(kwargs)
    return Engine(*nets, **settings)


def _frames(count=3):
    return warmup_frames(2 * H, 2 * W, count=count, seed=5)


def _prepared(rgb):
    small = cv2.resize(rgb, (W, H), interpolation=cv2.INTER_AREA)
    return torch.from_numpy(small).permute(2, 0, 1)[None].float() / 255.0


def test_depth_and_pose_match_the_networks_called_directly(nets):
    depth_net, pose_net = nets
    engine = _engine(nets, metric_scale=2.0)
    first, second = _frames(2)
    a = engine.infer(first, output_size=(50, 70))
    b = engine.infer(second, output_size=(50, 70))
    assert a.T_prev_to_curr is None and b.T_prev_to_curr.shape == (4, 4)
    assert b.depth.shape == (50, 70) and b.depth.dtype == np.float32
    with torch.no_grad():
        x0, x1 = _prepared(first), _prepared(second)
        scaled_disp, _ = disp_to_depth(depth_net(x1)[0], 0.1, 100.0)
        want = 2.0 / cv2.resize(scaled_disp[0, 0].numpy(), (70, 50), interpolation=cv2.INTER_LINEAR)
        # previous frame as the target and the current one as the source one frame later: T_prev_to_curr
        T = pose_target_to_source(pose_net, x0, x1, offset=1)[0].double().numpy()
    np.testing.assert_allclose(b.depth, want, rtol=1e-5)
    np.testing.assert_allclose(b.T_prev_to_curr, T, atol=1e-6)
    assert set(b.timings) == {"prepare", "depth_forward", "pose_forward", "postprocess", "audit"}
    assert b.timings["audit"] == 0.0  # fp32 is not lossy: nothing audits it


@pytest.mark.parametrize("bias, near, far", [(60.0, 1.0, 0.0), (-60.0, 0.0, 1.0)])
def test_each_prediction_reports_the_share_at_each_end_of_the_model_s_range(nets, bias, near, far):
    """A DepthNet whose finest disparity saturates (sigmoid 1: all at min_depth; 0: all at max_depth) reports it;
    the untouched one sits inside its range."""
    frame = _frames(1)[0]
    assert _engine(nets).infer(frame).range_saturation == (0.0, 0.0)
    depth_net = copy.deepcopy(nets[0])
    with torch.no_grad():
        depth_net.decoder.dispconv[0].conv.weight.zero_()
        depth_net.decoder.dispconv[0].conv.bias.fill_(bias)
    assert _engine((depth_net, nets[1])).infer(frame).range_saturation == (near, far)


def test_default_output_size_units_and_reset(nets):
    metres = _engine(nets, depth_unit="m")
    millimetres = _engine(nets, depth_unit="mm")
    frame = _frames(1)[0]
    got_m, got_mm = metres.infer(frame), millimetres.infer(frame)
    assert got_m.depth.shape == frame.shape[:2]
    np.testing.assert_allclose(got_mm.depth, got_m.depth * 1e-3, rtol=1e-6)
    assert metres.infer(frame).T_prev_to_curr is not None
    metres.reset()
    assert metres.infer(frame).T_prev_to_curr is None


@pytest.mark.parametrize("backend", ["channels_last"] + (["bf16"] if cpu_supports_bf16() else []))
def test_fast_cpu_backends_pass_their_parity_check(nets, backend):
    engine = _engine(nets, backend=backend)
    assert engine.backend == backend and engine.parity.accepted, engine.parity
    reference = _engine(nets)
    frames = _frames(3)
    for frame in frames:
        got, want = engine.infer(frame), reference.infer(frame)
        assert abs_rel(got.depth, want.depth) < 0.01
    np.testing.assert_allclose(got.T_prev_to_curr, want.T_prev_to_curr, atol=5e-3)


def test_parity_refuses_a_one_percent_departure(nets):
    reference = _engine(nets)
    report = parity(_engine(nets, metric_scale=1.02), reference, _frames(2))
    assert not report.accepted and report.abs_rel == pytest.approx(0.02, rel=1e-3)
    assert parity(_engine(nets), reference, _frames(2)).max_abs_diff == 0.0


def test_auto_backend_resolves_to_this_machine():
    assert resolve_backend("auto", "cpu") == default_backend("cpu")
    assert default_backend("cpu") == ("bf16" if cpu_supports_bf16() else "channels_last")
    with pytest.raises(ValueError, match="unknown backend"):
        resolve_backend("tpu", "cpu")
    if not torch.cuda.is_available():
        with pytest.raises(BackendUnavailable, match="CUDA"):
            resolve_backend("cuda", "cuda")


def test_onnx_backend_runs_or_says_what_is_missing(nets):
    if importlib.util.find_spec("onnxruntime") is None:
        with pytest.raises(BackendUnavailable, match="onnxruntime"):
            _engine(nets, backend="onnx")
    else:
        assert _engine(nets, backend="onnx").parity.accepted


@pytest.mark.parametrize("backend", ["onnx", "openvino"])
def test_the_light_s_prior_and_the_input_transforms_export_and_pass_parity(backend):
    """The EfficientNet DepthNet with `grey`, `exposure_norm` by the gain and `falloff_prior` (its residual
    over the light's falloff) as the node runs it: exported to ONNX and OpenVINO, within the parity check of
    eager fp32."""
    torch.manual_seed(0)  # requirements.txt installs both
    depth_net = build_depth_net("efficientnet_lite0", grey=True, exposure_norm="gain", falloff_prior=True).eval()
    with torch.no_grad():
        depth_net.falloff_gain.fill_(2.0)  # a gain the export must carry
    engine = _engine((depth_net, PoseNet(width=16).eval()), backend=backend)
    assert engine.backend == backend and engine.parity.accepted, engine.parity


@pytest.mark.parametrize("backend", ["onnx", "openvino"])
def test_the_light_s_blend_exports_and_passes_parity(backend):
    """`light_blend` (the bundled light model's setting) as the node runs it: exported to ONNX and OpenVINO, within
    the parity check of eager fp32."""
    torch.manual_seed(0)
    depth_net = build_depth_net("efficientnet_lite0", light_blend=0.75, depth_range=(0.004355, 1.3066)).eval()
    engine = _engine((depth_net, PoseNet(width=16).eval()), backend=backend)
    assert engine.backend == backend and engine.parity.accepted, engine.parity


def test_monovit_exports_to_onnx_with_dynamic_size(tmp_path):
    """MonoViT's merged relative-position kernels must keep static shapes, or the exporter refuses the graph."""
    import onnxruntime
    from monopcc.inference.onnx import export_onnx
    torch.manual_seed(0)
    depth_net, pose_net = build_depth_net("monovit").eval(), PoseNet().eval()
    depth_path, _ = export_onnx(depth_net, pose_net, tmp_path, 128, 160)
    session = onnxruntime.InferenceSession(str(depth_path), providers=["CPUExecutionProvider"])
    image = torch.rand(1, 3, 192, 256)  # another size than the export's
    (disp,) = session.run(None, {"image": image.numpy()})
    with torch.no_grad():
        expected = depth_net(image)[0]
    assert disp.shape == (1, 1, 192, 256)
    np.testing.assert_allclose(disp, expected.numpy(), atol=1e-4)


def test_bad_inputs_are_rejected(nets):
    with pytest.raises(ValueError, match="multiples of 32"):
        _engine(nets, input_height=60)
    with pytest.raises(ValueError, match="depth_unit"):
        _engine(nets, depth_unit="cm")
    engine = _engine(nets)
    with pytest.raises(ValueError, match="uint8 RGB"):
        engine.infer(np.zeros((10, 10), np.uint8))


def test_nan_producing_model_raises_a_clear_error(nets):
    depth_net, pose_net = nets
    broken = copy.deepcopy(depth_net)
    first_conv = next(m for m in broken.modules() if isinstance(m, torch.nn.Conv2d))
    with torch.no_grad():
        first_conv.weight.fill_(float("nan"))
    engine = _engine((broken, pose_net), warmup=0)
    with pytest.raises(NonFiniteOutput, match="NaN"):
        engine.infer(_frames(1)[0])


@pytest.fixture(scope="module")
def model_file(nets, tmp_path_factory):
    from monopcc.inference.model_file import export_model
    return export_model(tmp_path_factory.mktemp("model") / "lite.pt", *nets, depth_net_name="lite",
                        depth_net_kwargs={}, input_height=H, input_width=W,
                        K_normalised=SCARED_K_NORMALISED, min_depth=0.1, max_depth=100.0)


def test_predict_writes_mm_png_metre_npy_and_previews_for_folder_video_and_bag(model_file, tmp_path):
    from monopcc.data.bag import RecordingWriter
    from training.predict import main as predict
    frames = _frames(2)
    folder = tmp_path / "images"
    folder.mkdir()
    video = cv2.VideoWriter(str(tmp_path / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 5, frames[0].shape[1::-1])
    with RecordingWriter(tmp_path / "bag", storage="sqlite3") as bag:
        for i, frame in enumerate(frames):
            cv2.imwrite(str(folder / f"f{i}.png"), cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            video.write(cv2.cvtColor(frame, cv2.COLOR_RGB2BGR))
            bag.write_frame(1_000 + i, frame, np.array([[50.0, 0, 48], [0, 50.0, 32], [0, 0, 1]]))
    video.release()
    expected = {"images": ["f0", "f1"], "clip.avi": ["000000", "000001"], "bag": ["1000", "1001"]}
    for source, names in expected.items():
        out = tmp_path / f"out_{source}"
        assert predict(["--input", str(tmp_path / source), "--out", str(out), "--model", str(model_file),
                        "--backend", "fp32", "--output-size", "40x60"]) == 0
        assert sorted(p.stem for p in (out / "depth").glob("*.npy")) == names
        assert sorted(p.stem for p in (out / "preview").glob("*.png")) == names
        metres = np.load(out / "depth" / f"{names[0]}.npy")
        millimetres = cv2.imread(str(out / "depth" / f"{names[0]}.png"), cv2.IMREAD_UNCHANGED)
        assert metres.shape == (40, 60) and millimetres.dtype == np.uint16
        np.testing.assert_allclose(millimetres, np.rint(metres * 1000), atol=1)


def test_predict_and_export_onnx_fail_clearly(model_file, tmp_path, capsys):
    from training.export_onnx import main as export
    from training.predict import main as predict
    assert predict(["--input", str(tmp_path / "nothing"), "--out", str(tmp_path / "o"),
                    "--model", str(model_file)]) == 2
    assert "no such file or folder" in capsys.readouterr().err
    if importlib.util.find_spec("onnx") is None:
        assert export(["--model", str(model_file), "--out", str(tmp_path / "onnx")]) == 2
        assert "needs the 'onnx' package" in capsys.readouterr().err
    else:
        assert export(["--model", str(model_file), "--out", str(tmp_path / "onnx")]) == 0
        assert (tmp_path / "onnx" / "depth.onnx").is_file() and (tmp_path / "onnx" / "pose.onnx").is_file()


def test_official_weights_folder_loads_as_a_model(tmp_path):
    from monopcc.inference.model_file import OFFICIAL_K_NORMALISED, ModelFileError, resolve_model
    from monopcc.networks.official import official_layout, write_official_folder
    torch.manual_seed(3)
    depth_net, pose_net = build_depth_net("monovit"), PoseNet()
    write_official_folder(tmp_path / "official", official_layout(depth_net, pose_net, 192, 256))
    model = resolve_model(tmp_path / "official")
    assert (model.depth_net_name, model.input_height, model.input_width) == ("monovit", 192, 256)
    np.testing.assert_allclose(model.K_normalised, OFFICIAL_K_NORMALISED)
    for mine, loaded in ((depth_net, model.depth_net), (pose_net, model.pose_net)):
        for key, value in mine.state_dict().items():
            assert torch.equal(loaded.state_dict()[key], value), key
    with pytest.raises(ModelFileError, match="nor an official MonoPCC weights folder"):
        resolve_model(tmp_path)


def _randomise_batch_norms(net):
    generator = torch.Generator().manual_seed(1)
    for module in net.modules():
        if isinstance(module, torch.nn.BatchNorm2d):
            channels = module.num_features
            module.running_mean.copy_(torch.randn(channels, generator=generator) * 0.1)
            module.running_var.copy_(torch.rand(channels, generator=generator) + 0.5)
            module.weight.data.copy_(torch.rand(channels, generator=generator) + 0.5)
            module.bias.data.copy_(torch.randn(channels, generator=generator) * 0.1)
    return net


@pytest.mark.parametrize("name", ["efficientnet_lite0", "monovit"])
def test_batch_norm_folds_into_every_convolution(name):
    """EfficientNet (F.pad, depthwise convolutions, ReLU6) folds as one graph; MonoViT, which torch.fx cannot
    trace as a whole, folds submodule by submodule. The outputs stay those of the unfolded network."""
    from monopcc.inference.backends import fold_batch_norm
    torch.manual_seed(0)
    net = _randomise_batch_norms(build_depth_net(name).eval())
    folded = fold_batch_norm(net)
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in net.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in folded.modules())
    image = torch.rand(1, 3, H, W)
    with torch.no_grad():
        for got, want in zip(folded(image), net(image)):
            torch.testing.assert_close(got, want, atol=1e-5, rtol=1e-4)


def test_engine_resolves_device_auto(nets):
    engine = _engine(nets, backend=default_backend("auto"), device="auto", check_parity=False)
    assert engine.device.type == ("cuda" if torch.cuda.is_available() else "cpu")
    assert engine.backend == resolve_backend("auto", "auto") and engine.startup_seconds > 0


@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None, reason="onnxruntime not installed")
def test_the_cache_key_follows_the_code_of_the_network(tmp_path, monkeypatch):
    """Two networks of one repr and one set of weights whose classes compute otherwise (another source file) get
    different keys: a compiled model made before a change to the code is not read after it."""
    from monopcc.inference.cache import weights_digest

    def network(name: str, forward: str) -> torch.nn.Module:
        path = tmp_path / f"{name}.py"
        path.write_text("import torch\n\nclass Net(torch.nn.Module):\n    def __init__(self):\n"
                        "        super().__init__()\n        self.fc = torch.nn.Linear(2, 2)\n\n"
                        f"    def forward(self, x):\n        return {forward}\n")
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        monkeypatch.setitem(sys.modules, name, module)  # as an imported module is
        spec.loader.exec_module(module)
        torch.manual_seed(0)
        return module.Net()

    a, b, again = network("a", "self.fc(x)"), network("b", "self.fc(x).clamp(0, 1)"), network("again", "self.fc(x)")
    assert repr(a) == repr(b) and all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters()))
    assert weights_digest(a) != weights_digest(b)
    assert weights_digest(a) == weights_digest(again)  # the same code in another file: the same key


def test_onnx_cache_is_keyed_by_model_and_size(nets, tmp_path):
    """Another model or input size in the same cache folder gets its own export; scratch files are removed."""
    depth_net, pose_net = nets
    other = copy.deepcopy(depth_net)
    with torch.no_grad():
        next(other.parameters()).mul_(1.5)
    frame = _frames(1)[0]
    for depth, height in ((depth_net, H), (other, H), (depth_net, 2 * H)):
        engine = _engine((depth, pose_net), backend="onnx", cache_dir=tmp_path, input_height=height)
        reference = _engine((depth, pose_net), input_height=height)
        assert abs_rel(engine.infer(frame).depth, reference.infer(frame).depth) < 1e-5
    assert len(list(tmp_path.glob("depth-*.onnx"))) == 3 and len(list(tmp_path.glob("pose-*.onnx"))) == 2
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.endswith(".onnx")) == []
    _engine(nets, backend="onnx", cache_dir=tmp_path)  # a cache hit: no new file
    assert len(list(tmp_path.iterdir())) == 5
