"""Evaluate a model on bags with ground truth: depth errors, pose ATE/RE, pictures, paired comparisons.

    monopcc-evaluate BAG [BAG ...] --model MODEL [--report DIR]
    monopcc-evaluate BAG [BAG ...] --compare MODEL_A MODEL_B [--report DIR]

MODEL is an exported model file, a run directory (its model.pt) or an official MonoPCC weights folder.
Depth (per frame, then averaged): the prediction is resized to the ground truth's resolution, the mask
keeps ground truth in (--gt-min-depth, cap), the prediction is median-scaled per frame (switch off with
--no-median-scaling for metric models) and clipped, as the official evaluation. Pose: ATE of 5-frame
snippets with one least-squares scale (SfMLearner convention) and RE, and the path ratio: each snippet's
distance travelled at the model's stored metric scale ÷ the true one (1 for metric odometry). `--compare`
evaluates both models on the same frames and runs a paired t-test (scipy.stats.ttest_rel) per metric.

The report folder holds summary.json / summary.md, per_frame.json, error_maps/ (per-pixel Abs Rel, jet),
previews/ (input | prediction | ground truth) and trajectory.png (ground truth vs aligned prediction).
Each frame's constant-depth floor, depth correlation and range saturation (the share of pixels at either end
of the model's depth range) are reported beside the errors.

`--corruption KIND [KIND ...]` (brightness, contrast, darkening, global, global+local, or all) also
evaluates every model on the test images under each corruption and severity (`monopcc.evaluation.scoring.corrupt`)
and adds corruption.md / corruption.json (Abs Rel and RMSE per severity, the relative degradation against
the clean score, and with two models the paired t-test of their per-frame degradations) and
corruption.png (Abs Rel against severity for every model).

    monopcc-evaluate BAG --compare MODEL_A MODEL_B --corruption all --report out/robustness
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monopcc.data.bag import BagError
from monopcc.evaluation.corruption import CORRUPTION_LEVELS, corruption_list
from monopcc.evaluation.metrics import DEPTH_ERROR_NAMES
from monopcc.evaluation.scoring import (DIAGNOSTIC_NAMES, EvalSettings, Evaluation, aligned_trajectory, degradation_test,
                                        evaluate_corruptions, evaluate_model, paired_test)
from monopcc.evaluation.visualize import colorize_depth, colorize_error, sparse_truth_panel

SPARSE_SHARE = 0.05  # ground truth on fewer of a frame's pixels than this is drawn as points (structure from motion)
from monopcc.inference.live import SCALE_WINDOWS
from monopcc.inference.model_file import ModelFileError, resolve_model

SETTLED_FRAMES = 30  # --scale-from-odometry: frames the live scale gets before it is scored on its own
# Ground-truth caps (metres) of the public datasets; bags hold metres.
DATASET_CAPS = {"scared": 0.150, "simcol3d": 0.200, "servct": 0.180, "hamlyn": 0.300}


# ---------------------------------------------------------------------------------------------- report
def plot_trajectories(evaluation: Evaluation, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for bag, gt, pred_local in evaluation.trajectories:
        gt_xyz, pred_xyz = aligned_trajectory(gt, pred_local)
        for ax, (i, j), label in zip(axes, ((0, 2), (1, 2)), ("x–z (top)", "y–z (side)")):
            ax.plot(gt_xyz[:, i] * 1e3, gt_xyz[:, j] * 1e3, "k-", label=f"ground truth {Path(bag).name}")
            ax.plot(pred_xyz[:, i] * 1e3, pred_xyz[:, j] * 1e3, "r--", label="prediction (aligned, sim(3))")
            ax.set_title(label)
            ax.set_xlabel("mm")
            ax.set_ylabel("mm")
            ax.axis("equal")
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_pictures(evaluation: Evaluation, report: Path) -> None:
    (report / "error_maps").mkdir(parents=True, exist_ok=True)
    (report / "previews").mkdir(parents=True, exist_ok=True)
    for name, image, pred, gt in evaluation.pictures:
        valid = np.isfinite(gt) & (gt > 0)
        low, high = np.percentile(gt[valid], (2, 98)) if valid.any() else (None, None)
        if valid.any() and valid.mean() < SPARSE_SHARE:  # input │ prediction │ prediction with the true points
            truth, error_map = sparse_truth_panel(pred, gt, low, high)
        else:
            error_map = colorize_error(np.where(valid, np.abs(pred - gt) / np.where(valid, gt, 1.0), np.nan), 0.5)
            truth = colorize_depth(gt, low, high)
        cv2.imwrite(str(report / "error_maps" / f"{name}.png"), error_map)
        panel = np.concatenate([cv2.cvtColor(image, cv2.COLOR_RGB2BGR), colorize_depth(pred, low, high), truth], axis=1)
        cv2.imwrite(str(report / "previews" / f"{name}.png"), panel)


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.4f}"


def summary_markdown(summaries: list[dict], comparison: dict | None, settings: EvalSettings) -> str:
    columns = list(DEPTH_ERROR_NAMES) + ["ate_mean", "re_mean", "path_ratio_mean"] + list(DIAGNOSTIC_NAMES)
    lines = [f"Median scaling: {'per frame' if settings.median_scaling else 'off (metric)'}; "
             f"ground truth in ({settings.gt_min_depth}, {settings.gt_max_depth}) m. floor_abs_rel: a constant "
             f"depth per frame, median-scaled; correlation: Pearson's r of predicted and true depth per frame; "
             f"range_saturation_near/_far: the share of valid pixels predicted at the model's nearest / farthest "
             f"depth.", "",
             "| model | frames | points/frame | " + " | ".join(columns) + " |", "|---|---|---|" + "---|" * len(columns)]
    for s in summaries:
        points = "–" if s.get("points_per_frame") is None else f"{s['points_per_frame']:.0f}"
        lines.append(f"| {s['model']} | {s['frames']} | {points} | " + " | ".join(_fmt(s.get(c)) for c in columns) + " |")
    if comparison:
        lines += ["", "Paired t-test (A = first model, B = second):", "",
                  "| metric | A | B | p-value | n |", "|---|---|---|---|---|"]
        for name, c in comparison.items():
            p = "–" if c["p_value"] is None else f"{c['p_value']:.3g}"
            lines.append(f"| {name} | {c['a']:.4f} | {c['b']:.4f} | {p} | {c['n']} |")
    return "\n".join(lines) + "\n"


def write_report(report: Path, evaluations: list[Evaluation], settings: EvalSettings,
                 comparison: dict | None = None) -> dict:
    report.mkdir(parents=True, exist_ok=True)
    summaries = [e.summary() for e in evaluations]
    document = {"settings": vars(settings) | {"gt_max_depth": None if np.isinf(settings.gt_max_depth)
                                               else settings.gt_max_depth},
                "models": summaries, "comparison": comparison}
    (report / "summary.json").write_text(json.dumps(document, indent=2) + "\n")
    (report / "summary.md").write_text(summary_markdown(summaries, comparison, settings))
    (report / "per_frame.json").write_text(json.dumps({e.model: e.rows for e in evaluations}) + "\n")
    for index, evaluation in enumerate(evaluations):
        folder = report if len(evaluations) == 1 else report / f"model_{'ab'[index]}"
        folder.mkdir(parents=True, exist_ok=True)
        write_pictures(evaluation, folder)
        if evaluation.trajectories:
            plot_trajectories(evaluation, folder / "trajectory.png")
    return document


def corruption_document(evaluations: list[Evaluation], corrupted: list[dict]) -> dict:
    """Per model and (kind, severity): Abs Rel, RMSE and the relative Abs Rel degradation against the
    clean score; with two models, the per-severity degradation test (A against B)."""
    clean = [e.summary() for e in evaluations]
    rows = []
    for (kind, severity) in corrupted[0]:
        row = {"corruption": kind, "severity": severity, "models": []}
        for summary, by_key in zip(clean, corrupted):
            s = by_key[kind, severity].summary()
            row["models"].append({"model": summary["model"], "abs_rel": s["abs_rel"], "rmse": s["rmse"],
                                  "relative_degradation": s["abs_rel"] / summary["abs_rel"] - 1})
        if len(evaluations) == 2:
            row["a_vs_b"] = degradation_test(evaluations[0], corrupted[0][kind, severity],
                                             evaluations[1], corrupted[1][kind, severity])
        rows.append(row)
    return {"clean": [{"model": s["model"], "abs_rel": s["abs_rel"], "rmse": s["rmse"]} for s in clean],
            "corrupted": rows}


def corruption_markdown(document: dict) -> str:
    models = [c["model"] for c in document["clean"]]
    lines = ["Abs Rel / RMSE (m) / relative Abs Rel degradation against clean, per corruption and severity.", "",
             "| corruption | severity | " + " | ".join(models) + (" | A/B degradation (p) |" if len(models) == 2
                                                                   else ""),
             "|---|---|" + "---|" * (len(models) + (len(models) == 2))]
    lines.append("| clean | – | " + " | ".join(f"{c['abs_rel']:.4f} / {c['rmse']:.4f}" for c in document["clean"])
                 + (" | – |" if len(models) == 2 else " |"))
    for row in document["corrupted"]:
        cells = [f"{m['abs_rel']:.4f} / {m['rmse']:.4f} / {m['relative_degradation']:+.1%}" for m in row["models"]]
        if "a_vs_b" in row:
            t = row["a_vs_b"]
            ratio = "–" if t["ratio"] is None else f"{t['ratio']:.2f}"
            cells.append(f"{ratio} ({'–' if t['p_value'] is None else format(t['p_value'], '.3g')})")
        lines.append(f"| {row['corruption']} | {row['severity']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_corruptions(document: dict, path: Path) -> None:
    """Abs Rel against severity (0 = clean), one panel per corruption kind with severities, a line per model."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = list(dict.fromkeys(r["corruption"] for r in document["corrupted"]))
    fig, axes = plt.subplots(1, len(kinds), figsize=(3.6 * len(kinds), 3.4), squeeze=False)
    for ax, kind in zip(axes[0], kinds):
        rows = [r for r in document["corrupted"] if r["corruption"] == kind]
        for index, clean in enumerate(document["clean"]):
            ax.plot([0] + [r["severity"] for r in rows], [clean["abs_rel"]] + [r["models"][index]["abs_rel"]
                                                                                for r in rows],
                    "o-", label=clean["model"])
        ax.set_title(kind)
        ax.set_xlabel("severity (0: clean)")
        ax.set_ylabel("Abs Rel")
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="monopcc-evaluate", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bags", nargs="+", help="bags with ground-truth depth and/or odometry")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--model", type=Path, help="model file, run directory or official weights folder")
    which.add_argument("--compare", type=Path, nargs=2, metavar=("MODEL_A", "MODEL_B"),
                       help="two models on the same frames, with a paired t-test per metric")
    parser.add_argument("--report", type=Path, default=Path("out/evaluation"), help="report folder")
    parser.add_argument("--no-median-scaling", action="store_true", help="metric models: no per-frame scaling")
    parser.add_argument("--scale-from-odometry", action="store_true",
                        help="metric depth at the scale measured live from the bag's recorded camera poses, as "
                             "depth_node's scale_topic does (implies --no-median-scaling); the summary adds the "
                             f"metric Abs Rel from frame {SETTLED_FRAMES} on")
    parser.add_argument("--scale-method", choices=sorted(SCALE_WINDOWS), default=EvalSettings().scale_method,
                        help="with --scale-from-odometry: the path in model units from two-view geometry at each "
                             "frame's depth (triangulation) or the PoseNet's (posenet), as depth_node's scale_method")
    parser.add_argument("--dataset", choices=sorted(DATASET_CAPS), help="use that dataset's ground-truth cap")
    parser.add_argument("--gt-max-depth", type=float, help="ground-truth cap in metres (overrides --dataset)")
    parser.add_argument("--gt-min-depth", type=float, default=1e-3, help="ground-truth minimum in metres")
    parser.add_argument("--frame-step", type=int, default=1, help="evaluate every N-th frame")
    parser.add_argument("--max-frames", type=int, help="at most this many frames per bag")
    parser.add_argument("--pictures", type=int, default=6, help="frames per bag with error map and preview")
    parser.add_argument("--image-topic")
    parser.add_argument("--depth-topic")
    parser.add_argument("--pose-topic")
    parser.add_argument("--fov-mask", help="score only the field of view: auto (the bag folder's fov_mask.png, else "
                                           "the dark frame all its images share) or a mask image (non-zero inside)")
    parser.add_argument("--corruption", nargs="+", metavar="KIND",
                        help="also evaluate under these corruptions of the test images, every severity: "
                             f"all, {', '.join(CORRUPTION_LEVELS)}")
    parser.add_argument("--device", default="cpu")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cap = args.gt_max_depth if args.gt_max_depth is not None else DATASET_CAPS.get(args.dataset, float("inf"))
    settings = EvalSettings(median_scaling=not (args.no_median_scaling or args.scale_from_odometry),
                            scale_from_odometry=args.scale_from_odometry, scale_method=args.scale_method,
                            gt_min_depth=args.gt_min_depth,
                            gt_max_depth=cap, frame_step=args.frame_step, max_frames=args.max_frames,
                            pictures=args.pictures, image_topic=args.image_topic, depth_topic=args.depth_topic,
                            pose_topic=args.pose_topic, device=args.device, fov_mask=args.fov_mask)
    paths = [args.model] if args.model else list(args.compare)
    try:
        corruptions = corruption_list(args.corruption) if args.corruption else []
    except ValueError as e:
        build_parser().error(str(e))
    try:
        models = [resolve_model(p, args.device) for p in paths]
        evaluations = [evaluate_model(m, args.bags, settings, name=str(p)) for m, p in zip(models, paths)]
    except (ModelFileError, BagError) as e:  # a model or bag that cannot be read: the file and the problem
        print(f"monopcc-evaluate: {e}", file=sys.stderr)
        return 2
    comparison = paired_test(*evaluations) if len(evaluations) == 2 else None
    document = write_report(args.report, evaluations, settings, comparison)
    print(summary_markdown(document["models"], comparison, settings), end="")
    if args.scale_from_odometry:
        for evaluation in evaluations:
            settled = [r["abs_rel"] for r in evaluation.rows if r["frame_index"] >= SETTLED_FRAMES]
            sources = sorted({r["scale_source"] for r in evaluation.rows if r["frame_index"] >= SETTLED_FRAMES})
            print(f"{evaluation.model}: metric Abs Rel from frame {SETTLED_FRAMES} on, at the scale from the "
                  f"recorded poses: {np.mean(settled):.4f} over {len(settled)} frames (scale: {', '.join(sources)})"
                  if settled else f"{evaluation.model}: no frame from {SETTLED_FRAMES} on")
    if corruptions:
        quiet = dataclasses.replace(settings, pictures=0)
        corrupted = [evaluate_corruptions(m, args.bags, quiet, corruptions, name=str(p))
                     for m, p in zip(models, paths)]
        robustness = corruption_document(evaluations, corrupted)
        (args.report / "corruption.json").write_text(json.dumps(robustness, indent=2) + "\n")
        (args.report / "corruption.md").write_text(corruption_markdown(robustness))
        plot_corruptions(robustness, args.report / "corruption.png")
        print(corruption_markdown(robustness), end="")
    print(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
