"""Did each training run hold its best validation, or collapse: its final validation Abs Rel against its best?
Answer: benchmarks/RESULTS.md, "Training without camera pose".

Reads each run directory's log.jsonl (the trainer's validations) and prints, per run, the validation Abs Rel
at every validation step, its best and final values with their ratio (a run "holds" when the final is at
most `--tolerance` × its best), the constant-depth floor and the per-frame correlation at the end. With
`--plot`, a PNG of the curves (Abs Rel against step, the floor dashed).

    .venv/bin/python -m benchmarks.probes.training_curves runs/flow_posenet runs/flow_triangulation --plot out/curves.png
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def validations(run_dir: Path) -> list[dict]:
    """The validation rows of a run's log.jsonl, by step (a resumed run's repeated steps keep the last)."""
    rows = {}
    for line in (run_dir / "log.jsonl").read_text().splitlines():
        row = json.loads(line)
        if row.get("phase") == "validation":
            rows[row["step"]] = row
    if not rows:
        raise ValueError(f"{run_dir}: its log.jsonl holds no validation (train with --val bags and --validate-every)")
    return [rows[step] for step in sorted(rows)]


def curve_summary(run_dir: Path, tolerance: float) -> dict:
    rows = validations(run_dir)
    best = min(rows, key=lambda r: r["val_abs_rel"])
    final = rows[-1]
    ratio = final["val_abs_rel"] / best["val_abs_rel"]
    return {"run": str(run_dir), "steps": [r["step"] for r in rows], "abs_rel": [r["val_abs_rel"] for r in rows],
            "best_step": best["step"], "best": best["val_abs_rel"], "final_step": final["step"],
            "final": final["val_abs_rel"], "final_over_best": ratio, "holds": ratio <= tolerance,
            "floor": final["val_floor_abs_rel"], "correlation": final["val_correlation"]}


def plot(summaries: list[dict], path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    figure, axes = plt.subplots(figsize=(7, 4))
    for summary in summaries:
        line, = axes.plot(summary["steps"], summary["abs_rel"], marker=".", label=Path(summary["run"]).name)
        axes.axhline(summary["floor"], color=line.get_color(), linestyle="--", linewidth=0.8)
    axes.set_xlabel("step")
    axes.set_ylabel("validation Abs Rel (median-scaled)")
    axes.set_title("validation curves (dashed: constant-depth floor)")
    axes.grid(alpha=0.3)
    axes.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)
    plt.close(figure)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__.split("\n\n", 2)[2],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", nargs="+", type=Path, help="run directories")
    parser.add_argument("--tolerance", type=float, default=1.05, help="final ÷ best at which a run still holds")
    parser.add_argument("--plot", type=Path, help="write the curves as a PNG here")
    parser.add_argument("--json", type=Path, help="also write the summaries here")
    args = parser.parse_args(argv)
    try:
        summaries = [curve_summary(run, args.tolerance) for run in args.runs]
    except (OSError, ValueError) as error:
        parser.error(str(error))
    for summary in summaries:
        curve = " / ".join(f"{v:.3f}" for v in summary["abs_rel"])
        print(f"{summary['run']}: steps {summary['steps'][0]}–{summary['steps'][-1]}: {curve}")
    print("\n| run | best (step) | final (step) | final ÷ best | holds | floor | correlation |")
    print("|---|---|---|---|---|---|---|")
    for s in summaries:
        print(f"| {Path(s['run']).name} | {s['best']:.4f} ({s['best_step']}) | {s['final']:.4f} ({s['final_step']}) | "
              f"{s['final_over_best']:.3f} | {'yes' if s['holds'] else 'no'} | {s['floor']:.4f} | {s['correlation']:.3f} |")
    if args.plot:
        plot(summaries, args.plot)
    if args.json:
        args.json.write_text(json.dumps(summaries, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
