"""MonoPCC's claim, measured: follow-up recipes branched from one warm-up, scored on held-out scenes.

Every arm starts from the same warm-up (`--warmup RUN_DIR`, a finished or interrupted run, e.g. the
bundled model's; or, without it, a warm-up trained here per seed from the ImageNet encoder) and trains
`--followup-steps` follow-up steps (a warm-up trained here sees the same data) on the training bags with the MonoPCC brightness perturbation of
`--perturbation` applied to every training frame. The arms differ only in the follow-up objective:

| arm | follow-up |
|---|---|
| `baseline` | forward warping (the warm-up objective) with the same schedule |
| `abt` | the baseline with Endo-SfMLearner's affine brightness transform before L_pht |
| `paper` | cycle + STM + EMA, the paper's recipe, without L_pcp |
| `paper_pcp` | the paper's recipe with L_pcp (EMA-encoder features, `--pcp-distance`, `--pcp-weight`) |
| `release` | the authors' released follow-up trainer (`--recipe release`) |
| `release_pcp` | the release with L_pcp on frozen ImageNet EfficientNet-Lite0 features at `--pcp-weight` |
| `release_paper_rate` | the release at the paper's follow-up rate, 5e-5 (the release's 2e-5 alone against it) |

Each model is scored on the validation bags (choose settings there) and on the held-out test bags, clean
and under `--corruptions` (`monopcc.evaluation.scoring.corrupt`). Seeds change the follow-up's data order,
augmentation and perturbation draws. Per arm against the baseline: the ratio of Abs Rel and the paired
t-test over (seed, frame) pairs; the ratio of the degradations from clean to each corruption and the
paired test of the per-frame degradations. Written: OUT/ablation.json, OUT/ablation.md. Arms already
trained in OUT are kept, so a rerun continues, and `--train-only` lets several processes share the arms.

    .venv/bin/python -m benchmarks.pcc_ablation --warmup runs/bundled_warmup --data data/varied/data.yaml \\
        --test data/varied/test/seq_300* --out runs/pcc_ablation
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import torch

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monopcc.data.spec import DataSpec  # noqa: E402
from monopcc.evaluation.corruption import corruption_list  # noqa: E402
from monopcc.evaluation.scoring import (EvalSettings, degradation_test, evaluate_corruptions, evaluate_model,  # noqa: E402
                                        paired_test)
from monopcc.inference.model_file import resolve_model  # noqa: E402
from monopcc.method.steps import FLOW_FALLBACKS, FLOW_LENGTHS, MOTIONS, LossConfig  # noqa: E402
from monopcc.training.recipes import resolve  # noqa: E402
from monopcc.training.run import run_training  # noqa: E402
from monopcc.training.config import TrainConfig

ARMS = {  # arm → (recipe, loss settings, training settings)
    "baseline": ("paper", {"cycle": False}, {}),
    "abt": ("paper", {"cycle": False, "abt": True}, {}),
    "paper": ("paper", {"pcp_weight": 0.0}, {}),
    "paper_pcp": ("paper", {}, {}),
    "release": ("release", {}, {}),
    "release_pcp": ("release", {"pcp_features": "imagenet"}, {}),
    "release_paper_rate": ("release", {}, {"lr_followup": 5e-5}),
}
TABLE_METRICS = ("abs_rel", "rmse", "a1", "correlation")


def arm_config(arm: str, args) -> TrainConfig:
    """The follow-up TrainConfig of `arm`: its recipe, then the shared sizes and schedule, then its losses."""
    recipe, loss, training = ARMS[arm]
    if arm.endswith("_pcp"):
        loss = {**loss, "pcp_weight": args.pcp_weight, "pcp_distance": args.pcp_distance}
    loss = {**loss, "automask": args.automask, "motion": args.motion, "odometry_scale": args.odometry_scale,
            "flow_length": args.flow_length, "flow_fallback": args.flow_fallback, "shading_weight": args.shading_weight,
            "min_depth": args.min_depth, "max_depth": args.max_depth}
    shared = dict(height=args.height, width=args.width, batch_size=args.batch_size, depth_net=args.depth_net,
                  depth_net_kwargs=json.loads(args.depth_net_kwargs), pose_net_kwargs=json.loads(args.pose_net_kwargs),
                  warmup_steps=0, followup_steps=args.followup_steps, epoch_steps=args.epoch_steps,
                  ema_every=args.ema_every, validate_every=args.validate_every, validate_frames=args.validate_frames,
                  checkpoint_every=args.followup_steps, autocast_bf16=args.bf16, progress=False, **training)
    return resolve(recipe, shared, loss)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 1)[1],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="dataset YAML: training and validation bags")
    parser.add_argument("--test", type=Path, nargs="+", required=True, help="held-out test bags")
    parser.add_argument("--warmup", type=Path, help="the warm-up every arm starts from (run, model file)")
    parser.add_argument("--out", type=Path, default=Path("runs/pcc_ablation"))
    parser.add_argument("--arms", nargs="+", default=list(ARMS), help=f"of {', '.join(ARMS)}")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--perturbation", default="global+local", choices=("none", "global", "global+local"))
    parser.add_argument("--corruptions", nargs="+", default=["brightness", "global+local"])
    parser.add_argument("--followup-steps", type=int, default=100)
    parser.add_argument("--warmup-steps", type=int, default=300, help="without --warmup: warm-up steps per seed")
    parser.add_argument("--epoch-steps", type=int, default=50)
    parser.add_argument("--ema-every", type=int, default=20)
    parser.add_argument("--validate-every", type=int, default=25, help="validations (the release's EMA refresh)")
    parser.add_argument("--validate-frames", type=int, default=32)
    parser.add_argument("--pcp-weight", type=float, default=1e-3)
    parser.add_argument("--pcp-distance", default="cosine", choices=("cosine", "l1"))
    parser.add_argument("--height", type=int, default=128)
    parser.add_argument("--width", type=int, default=160)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--depth-net", default="efficientnet_lite0")
    parser.add_argument("--depth-net-kwargs", default="{}")
    parser.add_argument("--pose-net-kwargs", default='{"width": 16}')
    parser.add_argument("--frame-step", type=int, default=2, help="evaluate every N-th test and validation frame")
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=True)
    parser.add_argument("--automask", action=argparse.BooleanOptionalAction, default=True,
                        help="the auto-mask of forward warping (baseline, abt), as in the warm-up")
    parser.add_argument("--motion", default="posenet", choices=MOTIONS,
                        help="the warps' motion in every arm: the nets', the bags' odometry (the training "
                             "bags' /ground_truth/odom), which leaves the photometric objective alone to compare, "
                             "or the two-view motion of optical flow (no pose topic read)")
    parser.add_argument("--flow-length", default=LossConfig().flow_length, choices=FLOW_LENGTHS,
                        help="with --motion flow: the translation's length (monopcc.method.steps.LossConfig)")
    parser.add_argument("--flow-fallback", default=LossConfig().flow_fallback, choices=FLOW_FALLBACKS,
                        help="with --motion flow: what flagged pairs do (monopcc.method.steps.LossConfig)")
    parser.add_argument("--odometry-scale", type=float, default=0.01,
                        help="with --motion odometry: metres per depth unit, the warm-up's (its metric_scale)")
    parser.add_argument("--min-depth", type=float, default=LossConfig().min_depth,
                        help="the depth range in model units (a warm-up file of other limits is refitted to it)")
    parser.add_argument("--max-depth", type=float, default=LossConfig().max_depth)
    parser.add_argument("--shading-weight", type=float, default=0.0,
                        help="the light's shading loss in every arm (monopcc.method.light.shading_loss)")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--train-only", action="store_true",
                        help="train the arms (e.g. several processes, each some arms) and stop; a later run "
                             "without it finds the trained arms and only evaluates")
    return parser


def _train_arms(args, spec: DataSpec) -> dict:
    """{(arm, seed): model path}; finished arms (with model.pt) are kept, so a rerun continues."""
    models = {}
    for seed in args.seeds:
        start = args.warmup
        if start is None:
            start = args.out / f"warmup_seed{seed}"
            if not (start / "model.pt").is_file():
                warm = dataclasses.replace(arm_config("baseline", args), warmup_steps=args.warmup_steps,
                                           followup_steps=0, seed=seed, checkpoint_every=args.warmup_steps)
                imagenet = "imagenet" if args.depth_net == "efficientnet_lite0" else None
                run_training(warm, spec, start, init_depth_encoder_path=imagenet)
        for arm in args.arms:
            run_dir = args.out / f"{arm}_seed{seed}"
            if not (run_dir / "model.pt").is_file():
                started = time.perf_counter()
                config = dataclasses.replace(arm_config(arm, args), seed=seed)
                run_training(config, spec, run_dir, init_from_path=start)
                print(f"{arm} seed {seed}: {time.perf_counter() - started:.0f} s", flush=True)
            models[arm, seed] = run_dir / "model.pt"
    return models


def _pooled(evaluations: list):
    """One Evaluation whose rows are all seeds' rows (frames keyed by seed)."""
    pooled = evaluations[0].__class__(evaluations[0].model)
    for seed, evaluation in enumerate(evaluations):
        pooled.rows += [{**row, "bag": f"{seed}:{row['bag']}"} for row in evaluation.rows]
    return pooled


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    unknown = [arm for arm in args.arms if arm not in ARMS]
    if unknown:
        build_parser().error(f"unknown arm {unknown[0]!r}; choose from {', '.join(ARMS)}")
    if "baseline" not in args.arms and not args.train_only:
        args.arms = ["baseline"] + args.arms
    torch.set_num_threads(args.threads)
    spec = DataSpec.from_yaml(args.data)
    if not spec.val:
        build_parser().error(f"{args.data}: needs validation bags (the release's EMA refresh validates)")
    args.out.mkdir(parents=True, exist_ok=True)
    spec = dataclasses.replace(spec, perturbation=args.perturbation)
    started = time.perf_counter()
    models = _train_arms(args, spec)
    if args.train_only:
        return 0
    settings = EvalSettings(pictures=0, frame_step=args.frame_step)
    corruptions = corruption_list(args.corruptions)
    val_bags = [s.path for s in spec.val]
    scores = {}
    for arm in args.arms:
        loaded = [resolve_model(models[arm, seed]) for seed in args.seeds]
        corrupted = [evaluate_corruptions(m, args.test, settings, corruptions, arm) for m in loaded]
        scores[arm] = {
            "val": _pooled([evaluate_model(m, val_bags, settings, arm) for m in loaded]),
            "test": _pooled([evaluate_model(m, args.test, settings, arm) for m in loaded]),
            "corrupted": {key: _pooled([by_key[key] for by_key in corrupted]) for key in corruptions},
        }
    report = {"command": "python -m benchmarks.pcc_ablation " + " ".join(sys.argv[1:] if argv is None else argv),
              "machine": f"{platform.processor() or platform.machine()}, torch {torch.__version__}, "
                         f"{torch.get_num_threads()} threads",
              "minutes": round((time.perf_counter() - started) / 60, 1), "arms": {}}
    base = scores["baseline"]
    for arm, score in scores.items():
        row = {split: {k: score[split].summary()[k] for k in TABLE_METRICS + ("floor_abs_rel",)}
               for split in ("val", "test")}
        if arm != "baseline":
            test = paired_test(score["test"], base["test"])["abs_rel"]
            row["test_vs_baseline"] = {"ratio": test["a"] / test["b"], "p_value": test["p_value"], "n": test["n"]}
            row["val_vs_baseline"] = score["val"].summary()["abs_rel"] / base["val"].summary()["abs_rel"]
        row["corrupted"] = {f"{kind}{severity}": {
            "abs_rel": score["corrupted"][kind, severity].summary()["abs_rel"],
            **({"degradation_vs_baseline": degradation_test(score["test"], score["corrupted"][kind, severity],
                                                            base["test"], base["corrupted"][kind, severity])}
               if arm != "baseline" else {})} for kind, severity in corruptions}
        report["arms"][arm] = row
    (args.out / "ablation.json").write_text(json.dumps(report, indent=2) + "\n")
    (args.out / "ablation.md").write_text(markdown(report))
    print(markdown(report), end="")
    return 0


def markdown(report: dict) -> str:
    lines = [f"{report['command']}  ({report['minutes']} min; {report['machine']})", "",
             "| arm | val Abs Rel (×baseline) | test Abs Rel | ×baseline (p) | δ<1.25 | correlation | floor |",
             "|---|---|---|---|---|---|---|"]
    for arm, row in report["arms"].items():
        versus = row.get("test_vs_baseline")
        ratio = f"{versus['ratio']:.3f} ({versus['p_value']:.2g})" if versus and versus["p_value"] is not None else "–"
        val_ratio = f" ({row['val_vs_baseline']:.3f})" if "val_vs_baseline" in row else ""
        lines.append(f"| {arm} | {row['val']['abs_rel']:.4f}{val_ratio} | {row['test']['abs_rel']:.4f} | {ratio} | "
                     f"{row['test']['a1']:.3f} | {row['test']['correlation']:.3f} | {row['test']['floor_abs_rel']:.4f} |")
    keys = list(next(iter(report["arms"].values()))["corrupted"])
    lines += ["", "Test Abs Rel under corruption; for each arm, its degradation from clean ÷ the baseline's (p):", "",
              "| arm | " + " | ".join(keys) + " |", "|---|" + "---|" * len(keys)]
    for arm, row in report["arms"].items():
        cells = []
        for key in keys:
            cell = f"{row['corrupted'][key]['abs_rel']:.4f}"
            test = row["corrupted"][key].get("degradation_vs_baseline")
            if test and test["ratio"] is not None:
                cell += f" ({test['ratio']:.2f}, p {test['p_value']:.2g})"
            cells.append(cell)
        lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
