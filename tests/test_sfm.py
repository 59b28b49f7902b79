"""Structure from motion on real pycolmap runs: `monopcc-sfm` on the sample bag's frames against their exact
truth, `convert colmap` on COLMAP's own model files, undistortion, and the errors of input it cannot use."""
import json
import re
import shlex
import warnings
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import torch

from monopcc.data.bag import BagReader, RecordingWriter
from monopcc.data.dataset import BagTripletDataset
from monopcc.data.sfm import (SCALE_NOTE, SFM_STATS_KEY, TWO_VIEW_DISAGREEMENT_DEG, TWO_VIEW_MIN_GAP,
                              UNCERTAIN_ROTATION_DEG, SfmError, SfmSettings, colmap_option_pairs, read_colmap,
                              recorded_stats, relative_rotation_sd_deg, restart_summary, run_sfm, sfm_model, two_view_direction_deg,
                              TwoViewMotion, averaged_rotations, positioned_centres, two_view_motions,
                              two_view_restart, uncertainty_warning, undistortion_maps, write_sfm_bag)
from monopcc.geometry import triangulation_scale
from monopcc.method.losses import sparse_depth_loss
from monopcc.method.steps import LossConfig
from monopcc.evaluation.scoring import EvalSettings, evaluate_model, read_sequence, sfm_agreement
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.messages import K_pixels
from readme import readme_commands
from training import convert, evaluate, sfm

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = "bags/synthetic_colon"
SFM_LINE = shlex.split(readme_commands("monopcc-sfm ")[0], comments=True)  # docs/data.md's, as a user runs it
FRAMES = int(SFM_LINE[SFM_LINE.index("--max-frames") + 1])


def sfm_stats(bag) -> dict:
    """The stats monopcc-sfm wrote into an SfM bag's metadata."""
    with BagReader(bag) as reader:
        assert SFM_STATS_KEY in reader.custom_data
        return recorded_stats(reader)


@pytest.fixture(scope="module")
def sample(request, tmp_path_factory):
    """The sample bag's first FRAMES frames with their truth, and the bag monopcc-sfm makes of them (docs/data.md's
    command, its output in a temporary folder)."""
    root = request.config.rootpath
    truth = read_sequence(root / SAMPLE, EvalSettings(max_frames=FRAMES))
    out = tmp_path_factory.mktemp("sfm") / "sample_sfm"
    assert SFM_LINE[1] == SAMPLE
    assert sfm.main([str(root / SAMPLE), str(out)] + SFM_LINE[3:]) == 0
    return truth, out


def test_monopcc_sfm_agrees_with_the_bags_truth(sample):
    truth, out = sample
    with BagReader(out) as reader:
        assert reader.depth_scale == SCALE_NOTE
    stats = sfm_stats(out)
    assert stats["registered"] == FRAMES and stats["camera_model"] == "PINHOLE"
    assert 0 < stats["rotation_sd_deg"] < UNCERTAIN_ROTATION_DEG / 2 and uncertainty_warning(stats) is None
    assert 0 <= stats["two_view_direction_deg"] < TWO_VIEW_DISAGREEMENT_DEG / 2
    frames = read_sequence(out, EvalSettings())
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in truth]  # the recording's own stamps
    assert all(np.array_equal(a.image, b.image) for a, b in zip(frames, truth))
    sfm_poses = [f.odom_T_cam for f in frames]
    true_poses = [np.linalg.inv(truth[0].odom_T_cam) @ f.odom_T_cam for f in truth]
    relative = [(np.linalg.inv(a) @ b, np.linalg.inv(c) @ d)
                for a, b, c, d in zip(sfm_poses, sfm_poses[1:], true_poses, true_poses[1:])]
    rotation = [np.degrees(np.arccos(np.clip((np.trace(e[:3, :3].T @ t[:3, :3]) - 1) / 2, -1, 1))) for e, t in relative]
    direction = [np.degrees(np.arccos(np.clip(e[:3, 3] @ t[:3, 3] / np.linalg.norm(e[:3, 3]) / np.linalg.norm(t[:3, 3]),
                                              -1, 1))) for e, t in relative]
    assert np.median(rotation) < 0.15, rotation  # the true rotation is about 1° per frame
    assert np.median(direction) < 8.0, direction
    sparse = np.concatenate([f.depth[np.isfinite(f.depth)] for f in frames])
    dense = np.concatenate([t.depth[np.isfinite(f.depth)] for f, t in zip(frames, truth)])
    assert len(sparse) > 50 * FRAMES
    scale = np.median(dense / sparse)
    assert np.mean(np.abs(sparse * scale - dense) / dense) < 0.05


def test_sparse_truth_scores_the_bundled_model_as_the_dense_truth_does(sample, request):
    truth, out = sample
    model = resolve_model(bundled_model_path(), "cpu")
    settings = EvalSettings(pictures=0)
    dense = evaluate_model(model, [request.config.rootpath / SAMPLE], EvalSettings(pictures=0, max_frames=FRAMES))
    with warnings.catch_warnings():
        warnings.filterwarnings("error", ".*structure-from-motion truth")  # truth that holds is not warned of
        sparse = evaluate_model(model, [out], settings)
    a, b = dense.summary(), sparse.summary()
    assert a["frames"] == b["frames"] == FRAMES
    assert b["points_per_frame"] > 50 and a["points_per_frame"] > 50_000
    assert abs(a["abs_rel"] - b["abs_rel"]) < 0.03, (a["abs_rel"], b["abs_rel"])  # 0.084 and 0.063 when written
    assert b["correlation"] > 0.8
    assert sparse.snippets["path_ratio"] == [] and sparse.snippets["ate"]  # ATE is scale-free, the path ratio is not
    with pytest.raises(ValueError, match="median-scaled"):
        evaluate_model(model, [out], EvalSettings(median_scaling=False))


def test_the_guide_s_evaluation_of_an_sfm_bag_counts_and_draws_its_points(sample, tmp_path, capsys):
    _, out = sample
    line = shlex.split(readme_commands("monopcc-evaluate out/colon_sfm ")[0], comments=True)
    args = [str(out) if a == "out/colon_sfm" else str(tmp_path / "report") if a == "out/eval_sfm" else a
            for a in line[1:]]
    assert evaluate.main(args) == 0
    summary = json.loads((tmp_path / "report" / "summary.json").read_text())["models"][0]
    assert summary["frames"] == FRAMES and summary["points_per_frame"] > 50 and "| points/frame |" in capsys.readouterr().out
    preview = cv2.imread(str(next((tmp_path / "report" / "previews").glob("*.png"))))
    assert preview.shape[1] == 3 * 320  # input │ prediction │ prediction with the points
    with_points, prediction = preview[:, 640:].astype(int), preview[:, 320:640].astype(int)
    assert 0.005 < (np.abs(with_points - prediction).sum(axis=2) > 30).mean() < 0.2  # dots, not a dense map


def test_the_guide_s_real_video_score_draws_frames_beside_each_depth(sample, tmp_path, capsys):
    from benchmarks import real_video
    _, out = sample
    line = shlex.split(readme_commands(".venv/bin/python -m benchmarks.real_video score out/colon_sfm ")[0],
                       comments=True)
    args = [str(out) if a == "out/colon_sfm" else str(tmp_path / "pictures") if a == "out/sfm_pictures" else a
            for a in line[3:]]
    assert real_video.main(args) == 0
    printed = capsys.readouterr().out
    assert "| models/monopcc_efficientnet_synthetic.pt | 30 |" in printed
    picture = cv2.imread(str(tmp_path / "pictures" / "sample_sfm.png"))
    assert picture.shape == (4 * 256, 3 * 320, 3)  # four frames: the frame │ the light's falloff │ the model


def test_convert_colmap_reads_binary_and_text_models(tmp_path, sample):
    truth, _ = sample
    frames = [f.image for f in truth[:12]]
    K = K_pixels(truth[0].K_normalised, *frames[0].shape[:2])
    model = run_sfm(frames, K, workdir=tmp_path / "colmap")
    binary = max((p for p in (tmp_path / "colmap" / "sparse").iterdir()),
                 key=lambda p: read_colmap(p).num_reg_images())
    text = tmp_path / "text"
    text.mkdir()
    read_colmap(binary).write_text(text)
    assert {"cameras.txt", "images.txt", "points3D.txt"} <= {p.name for p in text.iterdir()}
    expected = write_sfm_bag(model, frames, [int(f.stamp_ns) for f in truth[:12]], tmp_path / "expected")
    for name, sparse_dir in (("binary", binary), ("text", text)):
        out = tmp_path / f"{name}_bag"
        assert convert.main(["colmap", str(sparse_dir), str(tmp_path / "colmap" / "images"), str(out)]) == 0
        got, want = read_sequence(out, EvalSettings()), read_sequence(expected, EvalSettings())
        assert len(got) == len(want) == 12
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.nan_to_num(g.depth), np.nan_to_num(w.depth), rtol=1e-5)
            np.testing.assert_allclose(g.odom_T_cam, w.odom_T_cam, atol=1e-9)
        assert sfm_stats(out)["rotation_sd_deg"] == pytest.approx(model.stats["rotation_sd_deg"], rel=1e-3)


def test_the_rotations_own_uncertainty_warns_where_the_truth_fails(sample, tmp_path, capsys, monkeypatch):
    """Seen through a circular stop of radius 0.45 H, 12 sample frames reconstruct with the rotation a degree off
    per frame (0.04° with the whole view): the 1σ the reconstruction gives itself, which reads no truth, grows with
    it past `UNCERTAIN_ROTATION_DEG`; monopcc-sfm warns of that bag and not of the whole view's, and so do the
    evaluation that scores against it and the training that takes its motion."""
    truth, _ = sample
    frames, poses, depths = ([f.image for f in truth[:12]], [f.odom_T_cam for f in truth[:12]],
                             [f.depth for f in truth[:12]])
    height, width = frames[0].shape[:2]
    K = K_pixels(truth[0].K_normalised, height, width)
    v, u = np.mgrid[0:height, 0:width]
    circle = (u - width / 2) ** 2 + (v - height / 2) ** 2 < (0.45 * height) ** 2
    whole, stopped = run_sfm(frames, K), run_sfm(frames, K, circle)
    errors = [sfm_agreement(m, poses, depths)["rotation_error_deg"] for m in (whole, stopped)]
    assert errors[0] < 0.1 < 5 * errors[0] < errors[1], errors
    sd = [m.stats["rotation_sd_deg"] for m in (whole, stopped)]
    assert sd[0] < UNCERTAIN_ROTATION_DEG < sd[1] and sd[1] > 2 * sd[0], sd
    assert uncertainty_warning(whole.stats) is None
    cv2.imwrite(str(tmp_path / "stop.png"), circle.astype(np.uint8) * 255)
    assert sfm.main([str(ROOT / SAMPLE), str(tmp_path / "bag"), "--max-frames", "12", "--mask",
                     str(tmp_path / "stop.png")]) == 0
    printed = capsys.readouterr()
    assert f"rotation 1σ {sd[1]:.3f}° per frame" in printed.out
    assert "warning: its rotations between neighbouring frames are uncertain" in printed.err
    assert sfm_stats(tmp_path / "bag")["rotation_sd_deg"] == sd[1]  # the same frames, mask and reconstruction
    model = resolve_model(bundled_model_path(), "cpu")
    with pytest.warns(UserWarning, match="its structure-from-motion truth: its rotations between neighbouring"):
        evaluate_model(model, [tmp_path / "bag"], EvalSettings(pictures=0))
    monkeypatch.setenv("MONOPCC_CACHE_DIR", str(tmp_path / "cache"))
    with pytest.warns(UserWarning, match="structure from motion: its rotations .* its motion may be wrong"):
        BagTripletDataset(tmp_path / "bag", (-1, 1), 256, 320, two_view=SfmSettings(), fov_mask="auto",
                          progress=False)


def test_a_frame_held_by_fewer_than_three_points_is_uncertain_and_the_rest_still_measured(sample, tmp_path):
    """A registered frame whose pose its points leave free (one point left, as a real sinus clip's first frame had)
    made bundle adjustment's covariance rank-deficient and the whole figure unknown: its pairs are now infinitely
    uncertain and the others keep their 1σ."""
    truth, _ = sample
    frames = [f.image for f in truth[:12]]
    run_sfm(frames, K_pixels(truth[0].K_normalised, *frames[0].shape[:2]), workdir=tmp_path)
    reconstruction = max((read_colmap(p) for p in (tmp_path / "sparse").iterdir()), key=lambda r: r.num_reg_images())
    names = [f"{i:06d}.png" for i in range(12)]
    before = relative_rotation_sd_deg(reconstruction, names)
    assert np.isfinite(before).all()
    image = next(i for i in reconstruction.images.values() if i.name == names[5])
    observed = [index for index, point in enumerate(image.points2D) if point.has_point3D()]
    for index in observed[1:]:
        reconstruction.delete_observation(image.image_id, index)
    after = relative_rotation_sd_deg(reconstruction, names)
    assert np.isinf(after[[4, 5]]).all() and np.isfinite(np.delete(after, [4, 5])).all()
    assert sfm_model(reconstruction, names).stats["rotation_sd_deg"] == pytest.approx(np.median(after), rel=1e-9)


def turned_sideways(reconstruction, names: list[str]) -> None:
    """The same rotations, the camera centres turned to travel sideways, in place: a solution bundle adjustment can
    settle in and be sure of, as a slow circular render's did."""
    images = [next(i for i in reconstruction.images.values() if i.name == name) for name in names]
    centres = np.array([image.projection_center() for image in images])
    travel = (centres[-1] - centres[0]) / np.linalg.norm(centres[-1] - centres[0])
    sideways = np.cross(travel, images[0].viewing_direction())
    sideways /= np.linalg.norm(sideways)
    for image, centre in zip(images, centres):
        rotation = image.cam_from_world().rotation.matrix()
        moved = centres[0] + np.linalg.norm(centre - centres[0]) * sideways
        reconstruction.frames[image.frame_id].rig_from_world = pycolmap.Rigid3d(pycolmap.Rotation3d(rotation),
                                                                                -rotation @ moved)


@pytest.fixture(scope="module")
def sample_colmap(sample, tmp_path_factory):
    """run_sfm on the sample's first 12 frames with its work kept: (truth, model, COLMAP's reconstruction, the
    database, names)."""
    truth, _ = sample
    work = tmp_path_factory.mktemp("sfm_work")
    frames = [f.image for f in truth[:12]]
    model = run_sfm(frames, K_pixels(truth[0].K_normalised, *frames[0].shape[:2]), workdir=work)
    reconstruction = max((read_colmap(p) for p in (work / "sparse").iterdir()), key=lambda r: r.num_reg_images())
    return truth[:12], model, reconstruction, work / "database.db", [f"{i:06d}.png" for i in range(12)]


def test_a_direction_of_travel_the_two_views_contradict_is_warned_of(sample_colmap):
    """The sample's reconstruction travels the way each pair's own essential matrix says; turned sideways it is
    contradicted by those pairs, and warned of, whatever the 1σ."""
    _, model, reconstruction, database, names = sample_colmap
    reconstruction = pycolmap.Reconstruction(reconstruction)
    motions = two_view_motions(database, reconstruction, names)
    assert {(m.first, m.second) for m in motions} >= {(a, b) for a, b in zip(names, names[1:])}
    assert all(m.gap == names.index(m.second) - names.index(m.first) > 0 for m in motions)
    agreed = two_view_direction_deg(motions, reconstruction)
    assert agreed == pytest.approx(model.stats["two_view_direction_deg"]) and agreed < TWO_VIEW_DISAGREEMENT_DEG / 2
    assert two_view_direction_deg(motions, reconstruction, min_gap=12) is None  # no pair that far apart
    assert model.stats["two_view_restart"] is None  # nothing to restart from
    turned_sideways(reconstruction, names)
    contradicted = two_view_direction_deg(motions, reconstruction)
    assert contradicted > 6 * TWO_VIEW_DISAGREEMENT_DEG, contradicted
    stats = dict(model.stats, two_view_direction_deg=contradicted)
    assert stats["rotation_sd_deg"] < UNCERTAIN_ROTATION_DEG
    warning = uncertainty_warning(stats)
    assert warning.startswith("its direction of travel disagrees with its frames' own two-view geometry")
    assert f"between frames {TWO_VIEW_MIN_GAP} or more apart" in warning and "not truth" in warning
    assert uncertainty_warning(dict(stats, two_view_direction_deg=None)) is None  # a bag from `convert colmap`


def motions_of(cam_R_world: list, centres: np.ndarray, gaps=(1, 2, 4, 8)) -> list:
    """The exact `TwoViewMotion`s between frames `gaps` apart of cameras (R (3, 3), centre (3,)) named "0", "1" …"""
    motions = []
    for gap in gaps:
        for a in range(len(centres) - gap):
            b = a + gap
            t = -cam_R_world[b] @ (centres[b] - centres[a])  # second_t_first
            motions.append(TwoViewMotion(str(a), str(b), gap, cam_R_world[b] @ cam_R_world[a].T, t / np.linalg.norm(t)))
    return motions


@pytest.mark.parametrize("path", ["circle", "straight"])
def test_rotation_and_translation_averaging_recover_exact_motions(path):
    """From exact pairwise motions, averaged_rotations gives back every rotation and positioned_centres every centre
    up to one scale, on a circular path and on a straight one at uneven speed (where directions alone leave the
    positions along the line free: the smoothness puts them within about half a step)."""
    rng = np.random.default_rng(0)
    n = 20
    angles = np.radians(np.arange(n) * 1.5)
    rotations = [cv2.Rodrigues(np.array([0.01 * i, a, 0.02 * np.sin(i)]))[0] for i, a in enumerate(angles)]
    if path == "circle":
        centres = np.column_stack([np.sin(angles), 0.1 * np.sin(3 * angles), 1 - np.cos(angles)])
    else:
        centres = np.outer(np.arange(n) + 0.2 * rng.standard_normal(n), [0.3, 0.1, 1.0])
    centres = centres - centres[0]
    names = [str(i) for i in range(n)]
    motions = motions_of(rotations, centres)
    found = averaged_rotations(motions, names, rotations[0])
    assert max(np.abs(f - r).max() for f, r in zip(found, rotations)) < 1e-9
    positions = positioned_centres(motions, names, found)
    assert np.allclose(positions[0], 0) and np.isclose(np.linalg.norm(positions[1:]), 1.0)
    scale = (positions.ravel() @ centres.ravel()) / (positions.ravel() @ positions.ravel())
    assert scale > 0  # travel along the motions' directions, not against them
    error = np.linalg.norm(scale * positions - centres, axis=1).max() / np.linalg.norm(np.diff(centres, axis=0), axis=1).mean()
    assert error < (2e-3 if path == "circle" else 0.6), error  # of a mean step between neighbours


def test_a_restart_from_the_two_views_finds_the_truth_again(sample_colmap):
    """From the sideways solution, the poses the two views give alone (rotation and translation averaging), then
    bundle adjustment, come back to the bag's truth: rotations, direction of travel and sparse depth as close as
    the mapper's own; with pairs that do not join the frames there is no restart."""
    truth, model, reconstruction, database, names = sample_colmap
    wrong = pycolmap.Reconstruction(reconstruction)
    turned_sideways(wrong, names)
    motions = two_view_motions(database, reconstruction, names)
    true_poses, true_depths = [f.odom_T_cam for f in truth], [f.depth for f in truth]
    mapper = sfm_agreement(model, true_poses, true_depths)
    assert sfm_agreement(sfm_model(wrong, names), true_poses, true_depths)["direction_error_deg"] > 45
    restart = two_view_restart(wrong, motions, names, refine_intrinsics=False)
    assert two_view_direction_deg(motions, restart) < TWO_VIEW_DISAGREEMENT_DEG / 2
    again = sfm_agreement(sfm_model(restart, names), true_poses, true_depths)
    assert again["registered"] == 1.0
    assert again["rotation_error_deg"] < max(2 * mapper["rotation_error_deg"], 0.05), (again, mapper)
    assert again["direction_error_deg"] < max(2 * mapper["direction_error_deg"], 5.0), (again, mapper)
    assert again["depth_abs_rel"] < max(1.5 * mapper["depth_abs_rel"], 0.03), (again, mapper)
    apart = [m for m in motions if {m.first, m.second} <= set(names[:6]) or {m.first, m.second} <= set(names[6:])]
    assert two_view_restart(wrong, apart, names, refine_intrinsics=False) is None


def test_run_sfm_restarts_where_the_direction_is_warned_of_and_keeps_only_what_the_two_views_agree_with(
        sample_colmap, monkeypatch):
    """Where the direction of travel is warned of (here: a threshold of 0°, so that every model is), run_sfm
    restarts from the two views, says so in the stats, and keeps the restart only where its own direction is not
    warned of (with 0°, never: the mapper's model comes back as it was)."""
    import monopcc.data.sfm as module

    truth, model, _, _, _ = sample_colmap
    frames = [f.image for f in truth]
    monkeypatch.setattr(module, "TWO_VIEW_DISAGREEMENT_DEG", 0.0)
    again = run_sfm(frames, K_pixels(truth[0].K_normalised, *frames[0].shape[:2]))
    restart = again.stats["two_view_restart"]
    assert restart == {"before_deg": model.stats["two_view_direction_deg"], "after_deg": restart["after_deg"],
                       "kept": False}
    assert 0 < restart["after_deg"] < TWO_VIEW_DISAGREEMENT_DEG / 2  # the restart agrees with the two views too
    assert again.stats["two_view_direction_deg"] == restart["before_deg"]
    assert all(np.array_equal(a.cam_T_world, b.cam_T_world) for a, b in zip(again.views, model.views))
    assert restart_summary(restart).startswith("restarted from the two views (")
    held = run_sfm(frames, K_pixels(truth[0].K_normalised, *frames[0].shape[:2]), settings=SfmSettings(restart=False))
    assert held.stats["two_view_restart"] is None  # monopcc-sfm --no-restart


@pytest.mark.parametrize("mapper", ["global", "incremental"])
def test_each_mapper_repeats_exactly_and_agrees_with_the_truth(sample, mapper):
    """One thread a stage and a fixed seed: the same frames give the same model twice (several threads did not:
    one run of four on a forward-moving narrow render was 10× off in depth)."""
    truth, _ = sample
    frames = [f.image for f in truth[:12]]
    K = K_pixels(truth[0].K_normalised, *frames[0].shape[:2])
    first, second = (run_sfm(frames, K, settings=SfmSettings(mapper=mapper)) for _ in range(2))
    assert first.stats["registered"] == 12
    for a, b in zip(first.views, second.views):
        assert np.array_equal(a.cam_T_world, b.cam_T_world) and np.array_equal(a.points, b.points)
    agreement = sfm_agreement(first, [f.odom_T_cam for f in truth[:12]], [f.depth for f in truth[:12]])
    assert agreement["rotation_error_deg"] < 0.2 and agreement["depth_abs_rel"] < 0.05, agreement


def test_colmap_options_reach_colmap_and_wrong_ones_are_refused_before_the_work(sample, tmp_path, capsys):
    """docs/data.md's second monopcc-sfm line (COLMAP's Huber loss in bundle adjustment, points ≤ 0.5 px) against
    its first on the same frames; an extraction option; and every kind of wrong option."""
    truth, plain = sample
    line = shlex.split(readme_commands("monopcc-sfm ")[1], comments=True)
    assert line[1] == SAMPLE and "--colmap" in line
    assert sfm.main([str(ROOT / SAMPLE), str(tmp_path / "huber")] + line[3:]) == 0
    huber, default = sfm_stats(tmp_path / "huber"), sfm_stats(plain)
    assert huber["registered"] == default["registered"] == FRAMES
    assert huber["reprojection_error_px"] != default["reprojection_error_px"]  # another bundle adjustment
    assert huber["observations_per_frame"] < default["observations_per_frame"]  # stricter points
    frames = [f.image for f in truth[:8]]
    K = K_pixels(truth[0].K_normalised, *frames[0].shape[:2])
    few = run_sfm(frames, K, settings=SfmSettings(colmap=colmap_option_pairs(["extraction.sift.max_num_features=40"])))
    assert few.stats["points"] < run_sfm(frames, K).stats["points"] / 4  # 40 features a frame instead of thousands
    for texts, message in ((["mapping.mapper.no_such_option=1"], "no option 'mapping.mapper.no_such_option'"),
                           (["verification.ransac.max_error=far"], "max_error cannot be 'far'"),
                           (["mapping.mapper.bundle_adjustment.ceres.loss_function_type=SOFT"], "cannot be 'SOFT'"),
                           (["mapping.mapper.skip_retriangulation=maybe"], "cannot be 'maybe'"),
                           (["ransac.max_error=2"], "STAGE one of extraction, matching, verification, mapping"),
                           (["extraction.sift.max_num_features"], "STAGE.NAME=VALUE")):
        with pytest.raises(SfmError, match=re.escape(message)):
            run_sfm([np.zeros((8, 8, 3), np.uint8)] * 3, settings=SfmSettings(colmap=colmap_option_pairs(texts)))
    assert sfm.main([str(ROOT / SAMPLE), str(tmp_path / "out"), "--max-frames", "4", "--colmap", "mapping.nothing=1"]) == 2
    assert "no option 'mapping.nothing'" in capsys.readouterr().err and not (tmp_path / "out").exists()


@pytest.mark.parametrize("camera_model", ["RADIAL"])  # SIMPLE_RADIAL, the default: tests/test_benchmarks_run.py
def test_a_camera_colmap_finds_gives_the_truth_the_known_one_gives(sample, camera_model):
    """Without intrinsics (a real clip with no calibration) COLMAP finds the camera: on the sample frames its focal
    length within 5 % of the true one, and the sparse depth, looked up through the true camera, as close to the
    dense truth as with the intrinsics given. Looked up through a camera 20 % off, the same points score far
    worse: the lookup follows each point's ray."""
    truth, _ = sample
    frames, poses, depths = [f.image for f in truth], [f.odom_T_cam for f in truth], [f.depth for f in truth]
    K = K_pixels(truth[0].K_normalised, *frames[0].shape[:2])
    known = sfm_agreement(run_sfm(frames, K), poses, depths)
    model = run_sfm(frames, settings=SfmSettings(camera_model=camera_model))
    assert model.stats["camera_model"] == camera_model and model.stats["registered"] == len(frames)
    found = sfm_agreement(model, poses, depths, K)
    assert abs(found["focal_ratio"] - 1.0) < 0.05, found
    assert found["depth_abs_rel"] < 1.2 * known["depth_abs_rel"] + 0.005, (found, known)
    assert found["rotation_error_deg"] < 0.1, found
    off = K.copy()
    off[:2, :2] *= 0.8
    assert sfm_agreement(model, poses, depths, off)["depth_abs_rel"] > 3 * found["depth_abs_rel"]


def test_undistortion_maps_invert_the_camera_model():
    camera = pycolmap.Camera.create_from_model_name(1, "OPENCV", 200.0, 160, 128)
    camera.params = [200.0, 205.0, 80.5, 64.5, -0.25, 0.05, 0.001, -0.002]
    K, maps = undistortion_maps(camera)
    assert maps is not None and np.allclose(K, [[200, 0, 80], [0, 205, 64], [0, 0, 1]])
    v, u = np.mgrid[0:128, 0:160]
    pinhole = ((np.sin(u / 5.0) + np.cos(v / 7.0)) * 60 + 128).astype(np.float32)  # a pattern in the pinhole view
    # the distorted frame: each of its pixels shows the pinhole pixel of the same ray
    normalised = camera.cam_from_img(np.stack([u.ravel(), v.ravel()], 1).astype(np.float64) + 0.5)
    source = (normalised @ K[:2, :2].T + K[:2, 2]).reshape(128, 160, 2).astype(np.float32)
    distorted = cv2.remap(pinhole, source[..., 0], source[..., 1], cv2.INTER_LINEAR)
    undistorted = cv2.remap(distorted, maps[0], maps[1], cv2.INTER_LINEAR)
    inner = np.s_[24:-24, 24:-24]
    left = np.abs(undistorted[inner] - pinhole[inner]).mean()
    assert left < 0.5, left  # grey levels of a 10–250 pattern
    assert np.abs(distorted[inner] - pinhole[inner]).mean() > 5 * left  # the distortion is far from negligible
    assert undistortion_maps(pycolmap.Camera.create_from_model_name(2, "PINHOLE", 200.0, 160, 128))[1] is None


def test_input_structure_from_motion_cannot_use_is_a_clear_error(tmp_path, sample, capsys):
    truth, _ = sample
    frames = [f.image for f in truth]
    with pytest.raises(SfmError, match="at least 3 frames"):
        run_sfm(frames[:2])
    with pytest.raises(SfmError, match="of one size"):
        run_sfm(frames[:3] + [cv2.resize(frames[3], (160, 128))])
    with pytest.raises(SfmError, match="registered no pair"):
        run_sfm([np.full((128, 160, 3), 90, np.uint8)] * 6)
    with pytest.raises(SfmError, match="mask"):
        run_sfm(frames[:4], mask=np.ones((10, 10), bool))
    with pytest.raises(SfmError, match="mapper must be one of global, incremental"):
        run_sfm(frames[:4], settings=SfmSettings(mapper="hierarchical"))
    with pytest.raises(SfmError, match="camera model must be one of SIMPLE_RADIAL, RADIAL, OPENCV"):
        run_sfm(frames[:4], settings=SfmSettings(camera_model="PINHOLE"))
    assert sfm.main([str(tmp_path / "missing"), str(tmp_path / "out")]) == 2
    assert "missing" in capsys.readouterr().err
    assert convert.main(["colmap", str(tmp_path), str(tmp_path), str(tmp_path / "bag")]) == 2
    assert "cameras, images and points3D" in capsys.readouterr().err
    with pytest.raises(SfmError, match="holds none"):
        sfm_model(read_colmap_empty(tmp_path), ["a.png"])


def test_refined_intrinsics_stay_one_camera_across_extraction_calls(sample, tmp_path, request):
    """More frames than one extraction call takes (16), intrinsics refined by COLMAP (as for a folder without them):
    every frame shares the one camera the mapping refines (a camera per call gave "2 different cameras" and no
    bag)."""
    truth, _ = sample
    assert len(truth) > 16
    assert sfm.main([str(request.config.rootpath / SAMPLE), str(tmp_path / "bag"), "--max-frames", str(len(truth)),
                     "--refine-intrinsics"]) == 0
    stats = sfm_stats(tmp_path / "bag")
    assert stats["camera_model"] == "PINHOLE" and stats["registered"] >= 0.9 * len(truth), stats


def read_colmap_empty(tmp_path):
    """An empty COLMAP model written by pycolmap (no image)."""
    folder = tmp_path / "empty"
    folder.mkdir()
    pycolmap.Reconstruction().write_text(folder)
    return read_colmap(folder)


@pytest.fixture(scope="module")
def sfm_cache(tmp_path_factory):
    """One motion cache for the tests below: the same frames' reconstruction is made once."""
    return tmp_path_factory.mktemp("cache")


def _bag_without_poses(path, truth):
    """The sample frames with their camera info and depth, no pose topic: what SfM motion trains on."""
    with RecordingWriter(path, compressed_images=True, compress=True) as writer:
        for frame in truth:
            height, width = frame.image.shape[:2]
            writer.write_frame(frame.stamp_ns, frame.image, K_pixels(frame.K_normalised, height, width), frame.depth)
    return path


def test_sfm_pair_motions_give_the_true_rotation_direction_and_length(sample, tmp_path, monkeypatch, sfm_cache):
    """The dataset's SfM motion: the reconstruction's rotation and direction, and points whose z makes the true
    depth give the pair's true translation length (`triangulation_scale`, as training's warps use it)."""
    monkeypatch.setenv("MONOPCC_CACHE_DIR", str(sfm_cache))
    truth, _ = sample
    bag = _bag_without_poses(tmp_path / "plain", truth)
    data = BagTripletDataset(bag, (-1, 1), 256, 320, two_view=SfmSettings(), depth_topic="/ground_truth/depth",
                             fov_mask="auto", progress=False)
    assert len(data) == FRAMES - 2 and data.two_view_flags == {None: FRAMES - 1}  # each pair once
    rotation, direction, length = [], [], []
    for index in range(0, len(data), 3):
        item = data[index]
        target = int(data.samples[index][1])
        for column, offset in enumerate((-1, 1)):
            true = np.linalg.inv(truth[target + offset].odom_T_cam) @ truth[target].odom_T_cam  # T_t→s, metres
            T = item["T_target_to_sources"][column].double().numpy()
            rotation.append(np.degrees(np.arccos(np.clip((np.trace(T[:3, :3].T @ true[:3, :3]) - 1) / 2, -1, 1))))
            direction.append(np.degrees(np.arccos(np.clip(T[:3, 3] @ true[:3, 3] / np.linalg.norm(true[:3, 3]), -1, 1))))
            scale = triangulation_scale(item["depth_gt"][None].nan_to_num(0.0), item["two_view_points"][None, column])
            length.append(float(scale[0]) / np.linalg.norm(true[:3, 3]))
    assert np.median(rotation) < 0.15 and np.median(direction) < 8.0
    assert abs(np.median(length) - 1.0) < 0.1, np.percentile(length, (10, 50, 90))


def test_monopcc_train_with_sfm_motion_trains_on_a_bag_without_poses(sample, tmp_path, monkeypatch, sfm_cache):
    """`monopcc-train --motion sfm --sparse-depth-weight …`: trains on a recording with no pose topic, logs the
    regression and the sparse term, and a second run reuses the cached reconstruction."""
    from training.train import main
    monkeypatch.setenv("MONOPCC_CACHE_DIR", str(sfm_cache))
    bag = _bag_without_poses(tmp_path / "plain", sample[0])
    common = [str(bag), "--motion", "sfm", "--sparse-depth-weight", "0.1", "--warmup-steps", "2", "--followup-steps",
              "1", "--height", "64", "--width", "96", "--batch-size", "2", "--pose-net-kwargs", '{"width": 16}',
              "--depth-net-kwargs", '{"width": 16}', "--no-progress", "--validate-every", "0"]
    assert main(common + ["--run-dir", str(tmp_path / "run")]) == 0
    log = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    steps = [entry for entry in log if "sparse_depth" in entry]
    assert steps and all(entry["sparse_depth"] > 0 and entry["pose"] > 0 for entry in steps)
    config = json.loads((tmp_path / "run" / "config.json").read_text())
    assert config["motion_pairs"] == {"usable": FRAMES - 1}
    cached = sorted((sfm_cache / "two_view").glob("*.npz"))
    assert len(cached) == 1  # the same frames as the test before: its reconstruction
    written = cached[0].stat().st_mtime_ns
    assert main(common + ["--run-dir", str(tmp_path / "again"), "--fov-augment", "1"]) == 0  # drawn views too
    assert cached[0].stat().st_mtime_ns == written
    assert json.loads((tmp_path / "again" / "config.json").read_text())["train"]["fov_augment"] == 1.0
    with pytest.raises(ValueError, match="sparse_depth_weight"):
        LossConfig(motion="flow", sparse_depth_weight=0.1)


def test_sparse_depth_loss_is_blind_to_scale_and_sees_shape():
    torch.manual_seed(0)
    depth = torch.rand(2, 1, 16, 20) + 0.5
    points = torch.full((2, 30, 3), float("nan"))
    xy = torch.rand(2, 25, 2)
    sampled = torch.nn.functional.grid_sample(depth, (xy[:, :, None] * 2 - 1), align_corners=True)[:, 0, :, 0]
    points[:, :25, :2], points[:, :25, 2] = xy, sampled * torch.tensor([[3.0], [0.2]])  # a scale per image
    assert sparse_depth_loss(depth, points) < 1e-5
    bent = points.clone()
    bent[:, :25, 2] *= 1 + xy[..., 0]  # the points lean away from the depth's shape
    depth.requires_grad_(True)
    loss = sparse_depth_loss(depth, bent)
    assert loss > 0.05
    loss.backward()
    assert depth.grad.abs().sum() > 0
    assert sparse_depth_loss(depth, torch.full((2, 5, 3), float("nan"))) == 0
