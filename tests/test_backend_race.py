"""The openvino and openvino-int8 backends (parity on the bundled model, their caches, int8's audit on real
frames) and backend `auto`'s race (parity decides who may run, the fastest of those is taken, the result is cached
per model and size)."""
import copy
import importlib.util
import json

import numpy as np
import openvino
import pytest
import torch
from torch import nn

from benchmarks.common import SAMPLE_BAG, sample_frames
from monopcc.inference import engine as engine_module
from monopcc.inference.backends import BackendUnavailable, default_backend, race_candidates
from monopcc.inference.engine import AUDIT_FIRST_FRAMES, Engine, abs_rel
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.networks import PoseNet, build_depth_net

H, W = 64, 96


@pytest.fixture(scope="module")
def nets():
    torch.manual_seed(0)
    return build_depth_net("lite", width=16).eval(), PoseNet(width=16).eval()


@pytest.fixture(scope="module")
def race_dir(tmp_path_factory):
    """One cache folder for the race tests, so that a later test reads what an earlier one raced."""
    return tmp_path_factory.mktemp("races")


def _engine(nets, **kwargs):
    settings = dict(input_height=H, input_width=W, min_depth=0.1, max_depth=100.0, backend="fp32", warmup=1)
    settings.update(kwargs)
    return Engine(*nets, **settings)


def test_openvino_matches_torch_fp32_on_the_bundled_model(tmp_path):
    model = resolve_model(bundled_model_path())
    engine = Engine.from_model(model, backend="openvino", cache_dir=tmp_path)
    reference = Engine.from_model(model, backend="fp32")
    assert engine.backend == "openvino" and engine.parity.accepted and engine.parity.abs_rel < 1e-5, engine.parity
    for frame in sample_frames(SAMPLE_BAG, 3):
        got, want = engine.infer(frame), reference.infer(frame)
        assert abs_rel(got.depth, want.depth) < 1e-5
    np.testing.assert_allclose(got.T_prev_to_curr, want.T_prev_to_curr, atol=1e-5)


@pytest.mark.parametrize("name", ["monopcc_efficientnet_light.pt", "monopcc_efficientnet_exposure.pt"])
def test_each_further_bundled_model_compiles_its_own_depth_net_and_matches_fp32_beside_the_default(tmp_path, name):
    """The light model shares the default's weights and the exposure model its PoseNet; each one's DepthNet is
    another network (the light's blend, the exposure's norm), so a cache that holds the default's compiled
    DepthNet must not serve it (it would fail the parity check), while the PoseNet both share with it compiles once."""
    default, other = resolve_model(bundled_model_path()), resolve_model(bundled_model_path(name))
    Engine.from_model(default, backend="openvino", cache_dir=tmp_path)
    engine = Engine.from_model(other, backend="openvino", cache_dir=tmp_path)
    assert engine.backend == "openvino" and engine.parity.accepted and engine.parity.abs_rel < 1e-5, engine.parity
    assert len(list(tmp_path.glob("depth-*.openvino"))) == 2
    assert len(list(tmp_path.glob("pose-*.openvino"))) == 1
    reference = Engine.from_model(other, backend="fp32")
    for frame in sample_frames(SAMPLE_BAG, 2):
        assert abs_rel(engine.infer(frame).depth, reference.infer(frame).depth) < 1e-5


def test_openvino_cache_is_reused_and_keyed_by_weights_and_size(nets, tmp_path):
    """The second build loads the compiled model (the file is not written again) and runs it as compiled, in
    fp32 (a bf16 CPU runs an imported model in bf16 unless told again); other weights or another input size
    compile their own."""
    first = _engine(nets, backend="openvino", cache_dir=tmp_path, check_parity=False)
    compiled = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.openvino")}
    assert len(compiled) == 2  # depth and pose
    second = _engine(nets, backend="openvino", cache_dir=tmp_path, check_parity=False)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.openvino")} == compiled
    for runner in (second._depth, second._pose):
        precision = runner.request.get_compiled_model().get_property("INFERENCE_PRECISION_HINT")
        assert precision == openvino.Type.f32, precision
    frame = first._frames_for_checks[0]
    np.testing.assert_array_equal(second.infer(frame).depth, first.infer(frame).depth)
    other = copy.deepcopy(nets[0])
    with torch.no_grad():
        next(other.parameters()).mul_(1.5)
    _engine((other, nets[1]), backend="openvino", cache_dir=tmp_path, check_parity=False)
    assert len(list(tmp_path.glob("depth-*.openvino"))) == 2 and len(list(tmp_path.glob("pose-*.openvino"))) == 1
    _engine(nets, backend="openvino", cache_dir=tmp_path, input_height=2 * H, check_parity=False)
    assert len(list(tmp_path.glob("*.openvino"))) == 5
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no scratch files left


def test_openvino_asked_for_but_not_installed_says_how_to_install(nets, monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "openvino" else find_spec(name, *a))
    with pytest.raises(BackendUnavailable, match=r"needs openvino, which is not installed: pip install"):
        _engine(nets, backend="openvino")
    assert "openvino" not in race_candidates("cpu")


def test_openvino_int8_keeps_parity_on_real_frames_of_the_bundled_model_at_256x320(tmp_path, monkeypatch):
    """Its depth departs from fp32 (int8 ran) by less than the 1 % bound on the sample bag's frames, which its
    calibration (random textures) never saw; the pose is openvino's fp32. Its audit measures the same departure
    from openvino's depth on the first frames, accepts it, and then audits one frame in AUDIT_EVERY."""
    monkeypatch.setattr(engine_module, "AUDIT_EVERY", 5)
    model = resolve_model(bundled_model_path())
    size = dict(input_height=256, input_width=320)
    engine = Engine.from_model(model, backend="openvino-int8", cache_dir=tmp_path, **size)
    reference = Engine.from_model(model, backend="fp32", **size)
    twin = Engine.from_model(model, backend="openvino", cache_dir=tmp_path, **size)
    assert engine.backend == "openvino-int8" and engine.parity.accepted, engine.parity
    assert twin.audit is None and reference.audit is None and not engine.audit.abs_rels
    departures, from_twin, audit_times, audit_counts = [], [], [], []
    for frame in sample_frames(SAMPLE_BAG, AUDIT_FIRST_FRAMES + 3):
        got, want = engine.infer(frame), reference.infer(frame)
        departures.append(abs_rel(got.depth, want.depth))
        from_twin.append(abs_rel(got.depth, twin.infer(frame).depth))
        audit_times.append(got.timings["audit"])
        audit_counts.append(engine.audit.frames)
    assert 1e-4 < np.mean(departures) < 0.01, departures
    np.testing.assert_allclose(got.T_prev_to_curr, want.T_prev_to_curr, atol=1e-5)
    audit = engine.audit
    assert engine.backend == "openvino-int8" and audit.accepted and audit.fell_back_to is None, audit
    assert audit.frames == AUDIT_FIRST_FRAMES + 1  # the first 8, then frame 10 (one in 5)
    audited = list(range(AUDIT_FIRST_FRAMES)) + [10]
    assert [i for i, t in enumerate(audit_times) if t > 0] == audited
    assert [i for i, n in enumerate(audit_counts) if n > (audit_counts[i - 1] if i else 0)] == audited
    np.testing.assert_allclose(list(audit.abs_rels), [from_twin[i] for i in audited[1:]], rtol=1e-5)
    assert "accepted" in str(audit)


def test_openvino_int8_falls_back_to_openvino_when_its_audit_on_real_frames_refuses(tmp_path, monkeypatch):
    """With a bound below int8's real departure (the start-up check on textures has passed), the audit decides
    after AUDIT_FIRST_FRAMES real frames, refuses, and the engine goes on with openvino: the same depth and pose
    as an openvino engine's from then on."""
    model = resolve_model(bundled_model_path())
    size = dict(input_height=128, input_width=160)
    engine = Engine.from_model(model, backend="openvino-int8", cache_dir=tmp_path, **size)
    twin = Engine.from_model(model, backend="openvino", cache_dir=tmp_path, **size)
    monkeypatch.setattr(engine_module, "PARITY_MAX_ABS_REL", 1e-5)
    frames = sample_frames(SAMPLE_BAG, AUDIT_FIRST_FRAMES + 2)
    backends = []
    for frame in frames:
        got, want = engine.infer(frame), twin.infer(frame)
        backends.append(engine.backend)
    assert backends == ["openvino-int8"] * (AUDIT_FIRST_FRAMES - 1) + ["openvino"] * 3, backends
    assert engine.audit.fell_back_to == "openvino" and not engine.audit.accepted, engine.audit
    assert engine.audit.frames == AUDIT_FIRST_FRAMES and "fell back to openvino" in str(engine.audit)
    np.testing.assert_array_equal(got.depth, want.depth)
    np.testing.assert_allclose(got.T_prev_to_curr, want.T_prev_to_curr, atol=1e-6)
    assert got.timings["audit"] == 0


def test_openvino_int8_is_cached_apart_from_openvino_and_not_raced(nets, tmp_path):
    """Its DepthNet is compiled under a key of its own (the PoseNet's is openvino's); the second build loads both
    and writes nothing; `auto` leaves it out."""
    _engine(nets, backend="openvino", cache_dir=tmp_path, check_parity=False)
    _engine(nets, backend="openvino-int8", cache_dir=tmp_path, check_parity=False)
    compiled = {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.openvino")}
    assert len([p for p in compiled if p.name.startswith("depth-")]) == 2 and len(compiled) == 3
    int8 = _engine(nets, backend="openvino-int8", cache_dir=tmp_path, check_parity=False)
    assert {p: p.stat().st_mtime_ns for p in tmp_path.glob("*.openvino")} == compiled
    fp32 = _engine(nets, backend="openvino", cache_dir=tmp_path, check_parity=False)
    frame = int8._frames_for_checks[0]
    assert abs_rel(int8.infer(frame).depth, fp32.infer(frame).depth) > 1e-4  # the cached int8 model, not fp32's
    assert "openvino-int8" not in race_candidates("cpu") and "openvino" in race_candidates("cpu")


def test_openvino_int8_without_nncf_says_how_to_install(nets, monkeypatch):
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "nncf" else find_spec(name, *a))
    needs = r"needs nncf, which is not installed: pip install 'monopcc_ros\[openvino-int8\]'"
    with pytest.raises(BackendUnavailable, match=needs):
        _engine(nets, backend="openvino-int8")
    assert "openvino" in race_candidates("cpu")


def test_auto_takes_the_fastest_of_the_backends_that_pass_parity(nets, race_dir):
    engine = _engine(nets, backend="auto", cache_dir=race_dir)
    race = engine.race
    assert not race.cached and race.refused == {}, race
    assert set(race.milliseconds) == set(race_candidates("cpu")) and default_backend("cpu") in race.milliseconds
    assert race.choice == engine.backend == min(race.milliseconds, key=race.milliseconds.get)
    assert engine.parity.accepted
    stored = json.loads(next(race_dir.glob("auto-*.json")).read_text())
    assert stored["choice"] == race.choice and stored["milliseconds"] == race.milliseconds


def test_auto_reads_its_race_back_per_model_and_size(nets, race_dir):
    """Run after the test above: the same model and size read its race (no new race, the file untouched);
    another size or other weights race anew, each into its own file."""
    raced = {p: p.stat().st_mtime_ns for p in race_dir.glob("auto-*.json")}
    assert len(raced) == 1, "run with test_auto_takes_the_fastest_of_the_backends_that_pass_parity"
    again = _engine(nets, backend="auto", cache_dir=race_dir)
    assert again.race.cached and again.backend == again.race.choice and again.race.milliseconds
    assert {p: p.stat().st_mtime_ns for p in race_dir.glob("auto-*.json")} == raced
    assert not _engine(nets, backend="auto", cache_dir=race_dir, input_width=2 * W).race.cached
    other = copy.deepcopy(nets[0])
    with torch.no_grad():
        next(other.parameters()).mul_(1.5)
    assert not _engine((other, nets[1]), backend="auto", cache_dir=race_dir).race.cached
    assert len(list(race_dir.glob("auto-*.json"))) == 3


class NoiseGatedDepthNet(nn.Module):
    """A DepthNet that halves its disparity when the image is pixel noise. The ONNX export traces it on a
    random example, so the exported graph keeps the halving for every image: onnx and openvino then give
    twice torch's depth on smooth frames, a real departure that their parity check must catch."""

    def __init__(self, net: nn.Module):
        super().__init__()
        self.net = net

    def forward(self, image):
        outputs = self.net(image)
        if (image[..., 1:] - image[..., :-1]).abs().mean() > 0.2:  # uniform noise: 1/3; smooth frames: ~0.02
            outputs = [0.5 * disp for disp in outputs]
        return outputs


def test_auto_never_takes_a_backend_that_fails_parity(nets, tmp_path):
    engine = _engine((NoiseGatedDepthNet(nets[0]), nets[1]), backend="auto", cache_dir=tmp_path)
    runtimes = set(race_candidates("cpu")) - {default_backend("cpu")}
    assert runtimes, "no ONNX runtime installed to race"
    assert set(engine.race.refused) == runtimes, engine.race
    assert all("Abs Rel" in why and "refused" in why for why in engine.race.refused.values())
    assert engine.backend == engine.race.choice == default_backend("cpu")
    exported = _engine((NoiseGatedDepthNet(nets[0]), nets[1]), backend="openvino", cache_dir=tmp_path,
                       check_parity=False)
    frame = engine._frames_for_checks[0]
    assert abs_rel(exported.infer(frame).depth, engine.infer(frame).depth) > 0.5  # about twice the depth
