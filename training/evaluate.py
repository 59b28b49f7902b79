"""Evaluate a model on bags with ground truth: depth errors, pose ATE/RE, pictures, paired comparisons.

    monopcc-evaluate BAG [BAG ...] --model MODEL [--report DIR]
    monopcc-evaluate BAG [BAG ...] --compare MODEL_A MODEL_B [--report DIR]

MODEL is an exported model file, a run directory (its model.pt) or an official MonoPCC weights folder.
Depth (per frame, then averaged): the prediction is resized to the ground truth's resolution, the mask
keeps ground truth in (--gt-min-depth, cap), the prediction is median-scaled per frame (switch off with
--no-median-scaling for metric models) and clipped, as the official evaluation. Pose: ATE of 5-frame
snippets with one least-squares scale (SfMLearner convention) and RE. `--compare` evaluates both
models on the same frames and runs a paired t-test (scipy.stats.ttest_rel) per metric.

The report folder holds summary.json / summary.md, per_frame.json, error_maps/ (per-pixel Abs Rel, jet),
previews/ (input | prediction | ground truth) and trajectory.png (ground truth vs aligned prediction).
"""
from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_DEPTH_GT_TOPIC, COMPRESSED_IMAGE_TOPIC, DEPTH_GT_TOPIC,
                              IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader, deserialize, depth_from_msg,
                              header_stamp_ns, image_from_msg, pose_from_odometry)
from monopcc.evaluation import DIAGNOSTIC_NAMES, predict_disparity, predict_local_poses
from monopcc.metrics import DEPTH_ERROR_NAMES, collapse_diagnostics, evaluate_depth_image, evaluate_pose_snippets
from monopcc.model_file import LoadedModel, resolve_model
from monopcc.visualize import colorize_depth, colorize_error

# Ground-truth caps (metres) of the public datasets; bags hold metres.
DATASET_CAPS = {"scared": 0.150, "simcol3d": 0.200, "servct": 0.180, "hamlyn": 0.300}
POSE_METRICS = ("ate", "re")


@dataclass
class EvalSettings:
    median_scaling: bool = True
    gt_min_depth: float = 1e-3
    gt_max_depth: float = float("inf")
    frame_step: int = 1
    max_frames: int | None = None
    batch_size: int = 8
    pictures: int = 6
    image_topic: str | None = None
    depth_topic: str | None = None
    pose_topic: str | None = None
    device: str = "cpu"


@dataclass
class Evaluation:
    """Per-frame depth rows, per-snippet pose errors and what the pictures need."""

    model: str
    rows: list = field(default_factory=list)             # one dict per frame: bag, stamp_ns, errors, ratio
    snippets: dict = field(default_factory=lambda: {"ate": [], "re": []})
    trajectories: list = field(default_factory=list)     # per bag: (gt odom_T_cam (N,4,4), pred local (N−1,4,4))
    pictures: list = field(default_factory=list)         # (name, image, pred depth m, gt depth m)

    def summary(self) -> dict:
        out = {"model": self.model, "frames": len(self.rows)}
        for name in DEPTH_ERROR_NAMES + DIAGNOSTIC_NAMES:
            out[name] = float(np.mean([r[name] for r in self.rows])) if self.rows else None
        if self.rows:
            out["median_ratio"] = float(np.median([r["ratio"] for r in self.rows]))
        for name in POSE_METRICS:
            values = self.snippets[name]
            out[f"{name}_mean"] = float(np.mean(values)) if values else None
            out[f"{name}_std"] = float(np.std(values)) if values else None
        out["snippets"] = len(self.snippets["ate"])
        return out


def metres_per_model_unit(model: LoadedModel) -> float:
    return model.metric_scale * (1e-3 if model.depth_unit == "mm" else 1.0)


def _pick_topic(reader: BagReader, given: str | None, candidates: tuple, required: bool) -> str | None:
    if given is not None:
        reader.require(given)
        return given
    for topic in candidates:
        if topic in reader.topics:
            return topic
    if required:
        reader.require(candidates[0])  # raises, listing the bag's topics
    return None


@dataclass
class SequenceFrame:
    stamp_ns: int
    image: np.ndarray                # (H,W,3) uint8 RGB
    depth: np.ndarray | None         # (H,W) metres, NaN invalid
    odom_T_cam: np.ndarray | None    # (4,4)


def read_sequence(bag: str | Path, settings: EvalSettings) -> list[SequenceFrame]:
    """Every `frame_step`-th image of a bag (up to `max_frames`) with the ground truth of the same stamp."""
    with BagReader(bag) as reader:
        image_topic = _pick_topic(reader, settings.image_topic, (IMAGE_TOPIC, COMPRESSED_IMAGE_TOPIC), True)
        depth_topic = _pick_topic(reader, settings.depth_topic, (DEPTH_GT_TOPIC, COMPRESSED_DEPTH_GT_TOPIC), False)
        pose_topic = _pick_topic(reader, settings.pose_topic, (ODOM_GT_TOPIC,), False)
        images, depths, poses = [], {}, {}
        for topic, _, raw in reader.raw_messages([t for t in (image_topic, depth_topic, pose_topic) if t]):
            stamp = header_stamp_ns(raw)
            if topic == image_topic:
                images.append((stamp, raw))
            elif topic == depth_topic:
                depths[stamp] = raw
            else:
                poses[stamp] = pose_from_odometry(deserialize(raw, reader.topics[topic]))
        images = sorted(images, key=lambda item: item[0])[::settings.frame_step][:settings.max_frames]
        return [SequenceFrame(stamp, image_from_msg(deserialize(raw, reader.topics[image_topic])),
                              depth_from_msg(deserialize(depths[stamp], reader.topics[depth_topic]))
                              if stamp in depths else None, poses.get(stamp))
                for stamp, raw in images]


def _network_input(frames: list[SequenceFrame], model: LoadedModel, device) -> torch.Tensor:
    size = (model.input_width, model.input_height)
    batch = np.stack([cv2.resize(f.image, size, interpolation=cv2.INTER_AREA) for f in frames])
    return torch.from_numpy(batch).permute(0, 3, 1, 2).float().div(255.0).to(device)


def evaluate_model(model: LoadedModel, bags: list, settings: EvalSettings, name: str | None = None) -> Evaluation:
    """Depth errors per frame and pose errors per snippet over all bags."""
    result = Evaluation(name or str(model.path))
    to_metres = metres_per_model_unit(model)
    for bag in bags:
        frames = read_sequence(bag, settings)
        picture_at = set(np.linspace(0, len(frames) - 1, settings.pictures).round().astype(int).tolist()) \
            if settings.pictures and frames else set()
        inputs = []
        for start in range(0, len(frames), settings.batch_size):
            chunk = frames[start:start + settings.batch_size]
            images = _network_input(chunk, model, settings.device)
            inputs.append(images.cpu())
            disparities = predict_disparity(model.depth_net, images, model.min_depth, model.max_depth)
            for offset, (frame, disp) in enumerate(zip(chunk, disparities)):
                if frame.depth is None:
                    continue
                errors, ratio = evaluate_depth_image(frame.depth, disp, settings.gt_min_depth, settings.gt_max_depth,
                                                     settings.median_scaling,
                                                     1.0 if settings.median_scaling else to_metres)
                result.rows.append({"bag": str(bag), "stamp_ns": frame.stamp_ns, **errors, "ratio": ratio,
                                    **collapse_diagnostics(frame.depth, disp, settings.gt_min_depth,
                                                           settings.gt_max_depth)})
                if start + offset in picture_at:
                    pred = cv2.resize(1.0 / disp, frame.depth.shape[::-1])
                    pred = pred * (ratio if settings.median_scaling else to_metres)
                    result.pictures.append((f"{Path(bag).name}_{start + offset:05d}", frame.image, pred, frame.depth))
        posed = [f.odom_T_cam is not None for f in frames]
        if len(frames) >= 2 and all(posed):
            images = torch.cat(inputs)
            pred_local = np.concatenate([predict_local_poses(model.pose_net, images[i:i + settings.batch_size + 1]
                                                             .to(settings.device))
                                         for i in range(0, len(images) - 1, settings.batch_size)])
            gt = np.stack([f.odom_T_cam for f in frames])
            gt_local = np.linalg.inv(gt[:-1]) @ gt[1:]
            ates, res = evaluate_pose_snippets(gt_local, pred_local)
            result.snippets["ate"] += ates.tolist()
            result.snippets["re"] += res.tolist()
            result.trajectories.append((str(bag), gt, pred_local))
    if not result.rows and not result.snippets["ate"]:
        raise ValueError(f"no ground truth (depth or pose) in {', '.join(map(str, bags))}")
    return result


def paired_test(a: Evaluation, b: Evaluation) -> dict:
    """Per metric: means of both and the paired t-test p-value over the same frames (or snippets)."""
    from scipy.stats import ttest_rel

    keys_a = [(r["bag"], r["stamp_ns"]) for r in a.rows]
    if keys_a != [(r["bag"], r["stamp_ns"]) for r in b.rows]:
        raise ValueError("the two evaluations cover different frames")
    out = {}
    pairs = [(name, [r[name] for r in a.rows], [r[name] for r in b.rows])
             for name in DEPTH_ERROR_NAMES + ("correlation",)]
    pairs += [(name, a.snippets[name], b.snippets[name]) for name in POSE_METRICS if a.snippets[name]]
    for name, values_a, values_b in pairs:
        if not values_a:
            continue
        test = ttest_rel(values_a, values_b)
        out[name] = {"a": float(np.mean(values_a)), "b": float(np.mean(values_b)),
                     "p_value": float(test.pvalue) if np.isfinite(test.pvalue) else None, "n": len(values_a)}
    return out


# ---------------------------------------------------------------------------------------------- report
def align_trajectory(gt_xyz: np.ndarray, pred_xyz: np.ndarray) -> np.ndarray:
    """Similarity (Umeyama: scale, rotation, translation) that best maps pred (N,3) onto gt (N,3)."""
    mu_gt, mu_pred = gt_xyz.mean(0), pred_xyz.mean(0)
    g, p = gt_xyz - mu_gt, pred_xyz - mu_pred
    U, S, Vt = np.linalg.svd(g.T @ p / len(g))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt)) or 1.0
    R = U @ D @ Vt
    variance = (p ** 2).sum() / len(p)
    scale = np.trace(np.diag(S) @ D) / variance if variance > 0 else 1.0
    return (scale * (R @ p.T)).T + mu_gt


def chain(local_poses: np.ndarray) -> np.ndarray:
    """Positions (N+1,3) of chained local motions from the origin."""
    pose, xyz = np.eye(4), [np.zeros(3)]
    for local in local_poses:
        pose = pose @ local
        xyz.append(pose[:3, 3].copy())
    return np.array(xyz)


def plot_trajectories(evaluation: Evaluation, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.5))
    for bag, gt, pred_local in evaluation.trajectories:
        gt_xyz = (np.linalg.inv(gt[0]) @ gt)[:, :3, 3]
        pred_xyz = align_trajectory(gt_xyz, chain(pred_local))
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
        abs_rel = np.where(valid, np.abs(pred - gt) / np.where(valid, gt, 1.0), np.nan)
        cv2.imwrite(str(report / "error_maps" / f"{name}.png"), colorize_error(abs_rel, 0.5))
        panel = np.concatenate([cv2.cvtColor(image, cv2.COLOR_RGB2BGR), colorize_depth(pred, low, high),
                                colorize_depth(gt, low, high)], axis=1)
        cv2.imwrite(str(report / "previews" / f"{name}.png"), panel)


def _fmt(value) -> str:
    return "–" if value is None else f"{value:.4f}"


def summary_markdown(summaries: list[dict], comparison: dict | None, settings: EvalSettings) -> str:
    columns = list(DEPTH_ERROR_NAMES) + ["ate_mean", "re_mean"] + list(DIAGNOSTIC_NAMES)
    lines = [f"Median scaling: {'per frame' if settings.median_scaling else 'off (metric)'}; "
             f"ground truth in ({settings.gt_min_depth}, {settings.gt_max_depth}) m. floor_abs_rel: a constant "
             f"depth per frame, median-scaled; correlation: Pearson's r of predicted and true depth per frame.", "",
             "| model | frames | " + " | ".join(columns) + " |", "|---|---|" + "---|" * len(columns)]
    for s in summaries:
        lines.append(f"| {s['model']} | {s['frames']} | " + " | ".join(_fmt(s.get(c)) for c in columns) + " |")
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
    parser.add_argument("--dataset", choices=sorted(DATASET_CAPS), help="use that dataset's ground-truth cap")
    parser.add_argument("--gt-max-depth", type=float, help="ground-truth cap in metres (overrides --dataset)")
    parser.add_argument("--gt-min-depth", type=float, default=1e-3, help="ground-truth minimum in metres")
    parser.add_argument("--frame-step", type=int, default=1, help="evaluate every N-th frame")
    parser.add_argument("--max-frames", type=int, help="at most this many frames per bag")
    parser.add_argument("--pictures", type=int, default=6, help="frames per bag with error map and preview")
    parser.add_argument("--image-topic")
    parser.add_argument("--depth-topic")
    parser.add_argument("--pose-topic")
    parser.add_argument("--device", default="cpu")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    cap = args.gt_max_depth if args.gt_max_depth is not None else DATASET_CAPS.get(args.dataset, float("inf"))
    settings = EvalSettings(median_scaling=not args.no_median_scaling, gt_min_depth=args.gt_min_depth,
                            gt_max_depth=cap, frame_step=args.frame_step, max_frames=args.max_frames,
                            pictures=args.pictures, image_topic=args.image_topic, depth_topic=args.depth_topic,
                            pose_topic=args.pose_topic, device=args.device)
    paths = [args.model] if args.model else list(args.compare)
    evaluations = [evaluate_model(resolve_model(p, args.device), args.bags, settings, name=str(p)) for p in paths]
    comparison = paired_test(*evaluations) if len(evaluations) == 2 else None
    document = write_report(args.report, evaluations, settings, comparison)
    print(summary_markdown(document["models"], comparison, settings), end="")
    print(f"report: {args.report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
