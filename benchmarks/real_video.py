"""Depth on real endoscope video, scored against its structure from motion, and that truth itself checked.

    python -m benchmarks.real_video truth out/sfm_scenes/test/seq_3000 out/sfm_scenes/test/seq_3001 [--max-frames 60] \
        [--mapper global incremental] [--max-point-error PX] [--colmap STAGE.NAME=VALUE ...] [--camera known SIMPLE_RADIAL]
    python -m benchmarks.real_video score REAL_SFM_BAG [...] --models models/monopcc_efficientnet_synthetic.pt RUN/model.pt \
        [--pictures OUT_FOLDER]
    python -m benchmarks.real_video pairs out/slow_circle/test/seq_3000 [...] --max-gap 1 4
    python -m benchmarks.real_video adapt REAL_SFM_BAG --out out/adapt_real [--also OTHER_SFM_BAG ...] [--minutes 10] \
        [--motion flow|sfm]

`truth`: per bag with exact truth (synthetic held-out scenes), `monopcc.data.sfm.run_sfm` with the bag's
intrinsics and its field of view found as monopcc-sfm finds it, then `monopcc.evaluation.scoring.sfm_agreement`:
frames registered, median relative rotation error against the true rotation per frame, translation direction
error, and the sparse depth's Abs Rel against the dense truth after one scale per sequence, with the points per
frame, the time, and beside the rotation error the reconstruction's own 1σ of it, which reads no truth
(`monopcc.data.sfm.relative_rotation_sd_deg`, what monopcc-sfm warns on). Targets: ≥ 95 % registered, rotation
error ≤ 0.1°, depth Abs Rel ≤ 0.02. `--camera` with a COLMAP camera model runs it as monopcc-sfm runs a folder
without intrinsics (COLMAP finds the camera) and scores that camera through the true one: how far truth made
without a calibration can be trusted.

`score`: bags that `monopcc-sfm` made of real recordings (sparse depth at SfM's scale, scored median-scaled per
frame inside the field of view). Rows: a constant depth (the median-scaled floor), the light's inverse-square
falloff alone (`monopcc.method.light.irradiance_disparity`), then each model; per row the frames, the points per
frame, Abs Rel, Abs Rel ÷ the constant's, and Pearson's r between predicted and SfM depth, means over frames,
and for a model the paired t-test of its per-frame Abs Rel against the falloff's. `--pictures` writes a PNG per bag into that folder: four frames, each beside the light's falloff and each model's
depth, with the SfM points drawn over them in the colour of their depth. Real frames stay outside the repository:
the bags and the pictures are paths.

`pairs`: the two-view motion of optical flow that `--motion flow` trains with, per bag and per `--max-gap`
(1: the sources at the offsets −1/+1 themselves; more: the nearest frame with parallax, up to that many frames
out): the share of the (target, source) pairs usable, and, where the bag has poses, the median rotation and
direction errors of the usable ones against the true motion of the same pair. Target on slow video: ≥ 80 %.

`adapt`: `monopcc-adapt` (`monopcc.training.adapt.adapt`, the flow's motion: the SfM poses and points are never
read) of the starting model (default: the bundled one) on the first bag, timed from the start, then the starting
and the adapted model scored as `score` does on that bag and on each `--also` bag, with the paired t-test of
their per-frame Abs Rel and correlation. Targets on the adapted clip: ≤ 0.6× a constant depth, correlation ≥ 0.7,
within 10 minutes on the 2-core CPU.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

from benchmarks.common import machine
from monopcc.data.fov import detect_mask, recording_mask, resized_mask
from monopcc.data.sfm import (FOUND_CAMERA_MODELS, MAPPERS, SfmError, SfmSettings, colmap_option_pairs,
                              restart_summary, run_sfm)
from monopcc.data.two_view import TwoViewSettings, sequence_motions
from monopcc.evaluation.metrics import collapse_diagnostics, evaluate_depth_image
from monopcc.evaluation.visualize import sparse_truth_panel
from monopcc.evaluation.scoring import (EvalSettings, Evaluation, evaluate_model, network_input, paired_test,
                                        predict_disparity, read_sequence, rotation_angle_deg, sfm_agreement)
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.messages import K_pixels
from monopcc.method.light import irradiance_disparity
from monopcc.method.steps import TWO_VIEW_MOTIONS
from monopcc.training.adapt import AdaptSettings, adapt


def truth(bag: str, max_frames: int | None, settings: SfmSettings, found: bool = False) -> dict:
    """SfM of a bag's frames against its exact truth; `found`: COLMAP finds the camera (`settings.camera_model`)
    instead of reading the bag's CameraInfo, and is scored through the true one."""
    frames = read_sequence(bag, EvalSettings(max_frames=max_frames))
    height, width = frames[0].image.shape[:2]
    images = [f.image for f in frames]
    mask = detect_mask(images)
    K = K_pixels(frames[0].K_normalised, height, width)
    start = time.perf_counter()
    model = run_sfm(images, None if found else K, None if mask.all() else mask, settings)
    seconds = time.perf_counter() - start
    return {"bag": bag, **sfm_agreement(model, [f.odom_T_cam for f in frames], [f.depth for f in frames],
                                        K if found else None),
            "fov": float(mask.mean()), "seconds": seconds, "size": f"{width}x{height}", "mapper": settings.mapper,
            "camera": model.stats["camera_model"] if found else "known",
            "rotation_sd_deg": model.stats["rotation_sd_deg"],
            "two_view_direction_deg": model.stats["two_view_direction_deg"],
            "two_view_restart": model.stats["two_view_restart"]}


def pair_rows(bag: str, max_gap: int) -> dict:
    frames = read_sequence(bag, EvalSettings())
    height, width = frames[0].image.shape[:2]
    images = [f.image for f in frames]
    mask = recording_mask(bag, images)
    K = np.broadcast_to(K_pixels(frames[0].K_normalised, height, width), (len(frames), 3, 3))
    start = time.perf_counter()
    T, usable, _, _, sources = sequence_motions(images, K, (-1, 1), TwoViewSettings(max_gap=max_gap), fov=mask)
    seconds = time.perf_counter() - start
    rotation, direction = [], []
    if all(f.odom_T_cam is not None for f in frames):
        for target, column in zip(*np.nonzero(usable)):
            true = np.linalg.inv(frames[sources[target, column]].odom_T_cam) @ frames[target].odom_T_cam
            estimated = T[target, column]
            rotation.append(rotation_angle_deg(estimated[:3, :3].T @ true[:3, :3]))
            cosine = estimated[:3, 3] @ true[:3, 3] / np.linalg.norm(true[:3, 3])
            direction.append(np.degrees(np.arccos(np.clip(cosine, -1, 1))))
    inside = sources >= 0
    gaps = np.abs(sources - np.arange(len(frames))[:, None])[inside & usable]
    return {"bag": bag, "max_gap": max_gap, "pairs": int(inside.sum()), "usable": float(usable[inside].mean()),
            "median_gap": float(np.median(gaps)) if gaps.size else None,
            "rotation_error_deg": float(np.median(rotation)) if rotation else None,
            "direction_error_deg": float(np.median(direction)) if direction else None, "seconds": seconds}


def light_rows(bags: list[str], settings: EvalSettings) -> list[dict]:
    """Per frame with truth, the errors of `irradiance_disparity` inside the field of view (as `evaluate_model`)."""
    rows = []
    for bag in bags:
        frames = read_sequence(bag, settings)
        mask = recording_mask(bag, [f.image for f in frames], settings.fov_mask)
        for frame in frames:
            if frame.depth is None:
                continue
            depth = frame.depth if mask is None else np.where(mask, frame.depth, np.nan)
            disparity = irradiance_disparity(frame.image)
            errors, _ = evaluate_depth_image(depth, disparity, settings.gt_min_depth, settings.gt_max_depth)
            rows.append({"bag": str(bag), "stamp_ns": frame.stamp_ns, **errors,
                         **collapse_diagnostics(depth, disparity, settings.gt_min_depth, settings.gt_max_depth),
                         "points": int(np.count_nonzero(np.nan_to_num(depth) > settings.gt_min_depth))})
    return rows


def summary(name: str, rows: list[dict]) -> dict:
    mean = {key: float(np.mean([r[key] for r in rows])) for key in ("abs_rel", "floor_abs_rel", "correlation",
                                                                   "points")}
    return {"name": name, "frames": len(rows), **mean, "over_constant": mean["abs_rel"] / mean["floor_abs_rel"]}


def score_rows(bags: list[str], models: list[str], settings: EvalSettings) -> tuple[list[dict], list]:
    """The `score` rows (constant, light, each model) on `bags`, and each model's `Evaluation`; a model's row has
    `p_against_light`, the paired t-test of its per-frame Abs Rel against the light's falloff's."""
    light = light_rows(bags, settings)
    rows = [{**summary("a constant depth", light), "abs_rel": float(np.mean([r["floor_abs_rel"] for r in light])),
             "over_constant": 1.0, "correlation": 0.0},
            summary("the light's falloff: depth ∝ 1/√(grey level), blurred", light)]
    evaluations = [evaluate_model(resolve_model(path, "cpu"), bags, settings) for path in models]
    light_evaluation = Evaluation("the light's falloff", rows=light)
    rows += [{**summary(path, evaluation.rows),
              "p_against_light": paired_test(evaluation, light_evaluation)["abs_rel"]["p_value"]}
             for path, evaluation in zip(models, evaluations)]
    return rows, evaluations


def model_label(path: str) -> str:
    """A short name for a model in pictures: a run folder's name (also for its model.pt), else the file's stem."""
    path = Path(path)
    return path.name if path.is_dir() else path.parent.name if path.name == "model.pt" else path.stem


def write_pictures(bags: list[str], models: list[str], settings: EvalSettings, folder: Path, count: int = 4
                   ) -> list[Path]:
    """Per bag, `folder/<bag name>.png`: `count` frames spread over those with at least the median number of SfM
    points, one row each: the frame, then the light's falloff and each model's depth inside the field of view,
    median-scaled to the truth and drawn on one colour scale per row (the truth's 2nd–98th percentiles), with the
    points over them in the colour of their depth (`sparse_truth_panel`: a point that stands out is a depth the
    prediction misses). Returns the files."""
    loaded = [resolve_model(path, "cpu") for path in models]
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for bag in bags:
        frames = [frame for frame in read_sequence(bag, settings) if frame.depth is not None]
        mask = recording_mask(bag, [f.image for f in frames], settings.fov_mask)
        points = np.array([np.count_nonzero(np.nan_to_num(f.depth) > 0) for f in frames])
        rich = np.flatnonzero(points >= max(np.median(points), 1)) if frames else points
        if not rich.size:
            print(f"{bag}: no frame with SfM points, no picture")
            continue
        rows = []
        for index in sorted(set(rich[np.linspace(0, len(rich) - 1, count).round().astype(int)].tolist())):
            frame = frames[index]
            height, width = frame.depth.shape
            inside = np.ones((height, width), bool) if mask is None else resized_mask(mask, height, width)
            truth = np.where(inside, frame.depth, np.nan)
            valid = np.isfinite(truth) & (truth > 0)
            disparities = [irradiance_disparity(frame.image)] + [
                predict_disparity(m.depth_net, network_input([frame.image], m, "cpu"), m.min_depth, m.max_depth)[0]
                for m in loaded]
            low, high = np.percentile(truth[valid], (2.0, 98.0))
            panels = [cv2.cvtColor(cv2.resize(frame.image, (width, height)), cv2.COLOR_RGB2BGR)]
            for name, disparity in zip(["light's falloff"] + [model_label(m) for m in models], disparities):
                depth = 1.0 / np.maximum(cv2.resize(disparity, (width, height)), 1e-6)
                depth = np.where(inside, depth * np.median(truth[valid]) / np.median(depth[valid]), np.nan)
                panel = sparse_truth_panel(depth, truth, low, high)[0]
                cv2.putText(panel, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1, cv2.LINE_AA)
                panels.append(panel)
            rows.append(np.hstack(panels))
        path = folder / f"{Path(bag).name}.png"
        if not cv2.imwrite(str(path), np.vstack(rows)):
            raise OSError(f"{path}: cannot write the picture")
        written.append(path)
    return written


def print_score_table(bags: list[str], rows: list[dict]) -> None:
    print(f"bags: {', '.join(bags)}")
    print("| depth | frames | points/frame | Abs Rel | ÷ constant depth | correlation | p against the falloff |")
    print("|---|---|---|---|---|---|---|")
    for row in rows:
        p = "" if "p_against_light" not in row else "–" if row["p_against_light"] is None else \
            f"{row['p_against_light']:.2g}"
        print(f"| {row['name']} | {row['frames']} | {row['points']:.0f} | {row['abs_rel']:.3f} | "
              f"{row['over_constant']:.2f} | {row['correlation']:+.2f} | {p} |", flush=True)
    print("(p: the paired t-test of the per-frame Abs Rel against the light's falloff's, over the same frames)")


def adapt_rows(args, settings: EvalSettings) -> list[dict]:
    """Adapt on the first bag, then score the starting and the adapted model on it and on each `--also` bag."""
    start_model = str(args.model or bundled_model_path())
    out = Path(args.out)
    adapted = adapt(args.bags[0], out / "model.pt", out / "run", start_model,
                    AdaptSettings(time_limit_s=args.minutes * 60, shading_weight=args.shading_weight,
                                  max_steps=args.max_steps, validate_every=args.validate_every, progress=False,
                                  motion=args.motion))
    best = "no validation" if adapted.best_score is None else \
        f"{adapted.best_score:.5f} (best step {adapted.best_step})"
    print(f"adapted on {args.bags[0]} (motion {args.motion}): {adapted.steps} steps in {adapted.seconds / 60:.1f} min "
          f"({adapted.stopped or 'all steps'}), held-out two-view error {adapted.start_score:.5f} → {best}, "
          f"{adapted.train_triplets} training triplets")
    rows = []
    for bag in [args.bags[0]] + args.also:
        table, (before, after) = score_rows([bag], [start_model, str(adapted.model_path)], settings)
        print_score_table([bag], table)
        test = paired_test(before, after)
        p_abs_rel, p_correlation = test["abs_rel"]["p_value"], test["correlation"]["p_value"]
        print("paired t-test, starting against adapted: " + ", ".join(
            f"{name} p {'–' if value is None else f'{value:.2g}'}"
            for name, value in (("Abs Rel", p_abs_rel), ("correlation", p_correlation))))
        rows.append({"bag": bag, "rows": table, "p_abs_rel": p_abs_rel, "p_correlation": p_correlation,
                     "minutes": adapted.seconds / 60,
                     "steps": adapted.steps, "best_step": adapted.best_step, "stopped": adapted.stopped})
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    check = sub.add_parser("truth", help="SfM against the exact truth of synthetic bags")
    check.add_argument("bags", nargs="+")
    check.add_argument("--max-frames", type=int)
    check.add_argument("--mapper", nargs="+", choices=MAPPERS, default=[SfmSettings.mapper])
    check.add_argument("--max-point-error", type=float, default=SfmSettings.max_point_error)
    check.add_argument("--colmap", nargs="+", default=[], metavar="STAGE.NAME=VALUE", help="as monopcc-sfm's")
    check.add_argument("--camera", nargs="+", choices=("known",) + FOUND_CAMERA_MODELS, default=["known"],
                       help="known: the bag's CameraInfo; a COLMAP camera model: found by COLMAP, as monopcc-sfm "
                            "finds it without intrinsics")
    score = sub.add_parser("score", help="models against the SfM truth of real recordings")
    score.add_argument("bags", nargs="+")
    score.add_argument("--models", nargs="*", default=[])
    score.add_argument("--fov-mask", default="auto")
    score.add_argument("--pictures", help="folder for a picture per bag: frames beside each depth, SfM points over")
    motion = sub.add_parser("pairs", help="usable two-view pairs at the offsets and chosen by parallax")
    motion.add_argument("bags", nargs="+")
    motion.add_argument("--max-gap", type=int, nargs="+", default=[1, TwoViewSettings.max_gap])
    adapting = sub.add_parser("adapt", help="monopcc-adapt on a real recording, scored on its SfM truth and others'")
    adapting.add_argument("bags", nargs=1)
    adapting.add_argument("--out", required=True, help="folder for the run and the adapted model")
    adapting.add_argument("--also", nargs="*", default=[], help="other SfM bags to score both models on")
    adapting.add_argument("--model", help="the starting model (default: the bundled one)")
    adapting.add_argument("--minutes", type=float, default=10.0)
    adapting.add_argument("--shading-weight", type=float, default=0.0)
    adapting.add_argument("--motion", choices=TWO_VIEW_MOTIONS, default=AdaptSettings.motion,
                          help="as monopcc-adapt's")
    adapting.add_argument("--max-steps", type=int, default=400)
    adapting.add_argument("--validate-every", type=int, default=25)
    adapting.add_argument("--fov-mask", default="auto")
    for command in (check, score, motion, adapting):
        command.add_argument("--json", help="also write the rows here")
    args = parser.parse_args(argv)
    print(machine())
    rows = []
    if args.mode == "truth":
        print("| bag | mapper | camera (found ÷ true focal) | size | field of view | frames | registered | "
              "rotation error ° (true per frame) | its 1σ ° | direction error ° | against the two views ° | "
              "restarted from the two views | depth Abs Rel (one scale) | points/frame | s |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for bag, mapper, camera in ((b, m, c) for b in args.bags for m in args.mapper for c in args.camera):
            try:
                row = truth(bag, args.max_frames, SfmSettings(
                    mapper=mapper, max_point_error=args.max_point_error, colmap=colmap_option_pairs(args.colmap),
                    camera_model=SfmSettings.camera_model if camera == "known" else camera), found=camera != "known")
            except SfmError as error:  # one failed reconstruction is a row of the table, not the end of it
                rows.append({"bag": bag, "mapper": mapper, "camera": camera, "error": str(error)})
                print(f"| {bag} | {mapper} | {camera} | failed: {error} |", flush=True)
                continue
            rows.append(row)
            focal = "" if row["focal_ratio"] is None else f" ({row['focal_ratio']:.3f})"
            print(f"| {bag} | {mapper} | {row['camera']}{focal} | {row['size']} | {row['fov']:.0%} | {row['frames']} | "
                  f"{row['registered']:.0%} | "
                  f"{row['rotation_error_deg']:.3f} ({row['true_rotation_deg']:.2f}) | "
                  f"{'–' if row['rotation_sd_deg'] is None else format(row['rotation_sd_deg'], '.4f')} | "
                  f"{row['direction_error_deg']:.2f} | "
                  f"{'–' if row['two_view_direction_deg'] is None else format(row['two_view_direction_deg'], '.1f')} | "
                  f"{restart_summary(row['two_view_restart']) or '–'} | {row['depth_abs_rel']:.4f} | {row['points_per_frame']:.0f} | "
                  f"{row['seconds']:.0f} |", flush=True)
    elif args.mode == "pairs":
        print("| bag | max gap | pairs | usable | median gap of the usable | rotation error ° | direction error ° | s |")
        print("|---|---|---|---|---|---|---|---|")
        for bag in args.bags:
            for max_gap in args.max_gap:
                row = pair_rows(bag, max_gap)
                rows.append(row)
                gap, rotation, direction = (("–" if row[k] is None else f"{row[k]:{f}}") for k, f in
                                            (("median_gap", ".0f"), ("rotation_error_deg", ".3f"),
                                             ("direction_error_deg", ".3f")))
                print(f"| {bag} | {max_gap} | {row['pairs']} | {row['usable']:.0%} | {gap} | {rotation} | {direction} | "
                      f"{row['seconds']:.0f} |", flush=True)
    elif args.mode == "adapt":
        rows = adapt_rows(args, EvalSettings(pictures=0, fov_mask=args.fov_mask))
    else:
        rows, _ = score_rows(args.bags, args.models, EvalSettings(pictures=0, fov_mask=args.fov_mask))
        print_score_table(args.bags, rows)
        if args.pictures:
            for path in write_pictures(args.bags, args.models, EvalSettings(pictures=0, fov_mask=args.fov_mask),
                                       Path(args.pictures)):
                print(f"wrote {path}")
    if args.json:
        with open(args.json, "w") as out:
            json.dump(rows, out, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
