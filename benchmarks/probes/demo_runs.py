"""How often does the demo meet its targets, with the pre-roll and without, and what does a miss look like?
Answer: benchmarks/RESULTS.md, "The pre-roll: every first contact before the first frame".

`python -m monopcc_ros.demo` run again and again, the pre-roll alternating run by run.

    .venv/bin/python -m benchmarks.probes.demo_runs --runs 20 --prerolls 3,0

Each run is `python -m monopcc_ros.demo --out OUT/NNN --preroll P` (the command `make demo` runs, with the
pre-roll set) in a process of its own. Per run: both targets met or not, frames processed, receive→publish p95,
how late bag_play's latest message was against the bag's timeline (its log), the longest gap between input
frames beside the node, frames that never reached the node, and depth images the node published that the
recording lacks. A run counts as stalled where the player ran over 100 ms late, an input gap passed 100 ms,
more than two frames never reached the node, or the recording lacks an image the node published: the signs of
Fast DDS's first-contact stall (benchmarks/RESULTS.md). Prints one row per run, one per pre-roll, and Fisher's
exact test of each pre-roll's misses against the first one's.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
from pathlib import Path

from scipy.stats import fisher_exact

from benchmarks.common import machine
from monopcc_ros.demo import targets_met

STALL_MS = 100.0  # the frame period is 33 ms; the stall lasts about 333 ms
LATE = re.compile(r"at most ([0-9.]+) ms late")


def read_run(out: Path) -> dict:
    """What a finished demo run left in `out` (summary.json, bag_play's log): targets met, and the signs of a stall."""
    summary = json.loads((out / "summary.json").read_text())
    late = LATE.findall((out / "logs" / "bag_play.log").read_text(errors="replace"))
    published = summary["frames_in"] - summary["dropped"] - summary["errors"]
    row = {"preroll": summary["preroll_s"],
           "met": all(targets_met(summary).values()),
           "processed": summary["processed_share"], "p95_ms": summary["latency_ms_p95"],
           "player_late_ms": float(late[-1]) if late else None, "input_gap_max_ms": summary["input_gap_ms_max"],
           "never_reached_node": summary["frames_in_bag"] - summary["frames_in"],
           "recording_lacks": max(published - summary["frames_out"], 0)}
    row["stalled"] = bool((row["player_late_ms"] or 0) > STALL_MS or (row["input_gap_max_ms"] or 0) > STALL_MS
                          or row["never_reached_node"] > 2 or row["recording_lacks"] > 0)
    return row


def one_run(out: Path, preroll: float, timeout: float, demo_args: list[str]) -> dict:
    """One demo run into `out`, in a process of its own: `read_run`'s row, or the failure's last output."""
    result = subprocess.run([sys.executable, "-m", "monopcc_ros.demo", "--out", str(out), "--preroll", str(preroll),
                             *demo_args], capture_output=True, text=True, timeout=timeout)
    if result.returncode != 0:
        return {"preroll": preroll, "failed": (result.stdout + result.stderr)[-2000:]}
    return read_run(out)


def table(rows: list[dict], prerolls: list[float]) -> str:
    """One markdown row per pre-roll: runs, targets met, stalls, failures, and Fisher's exact test of its misses
    and its stalls against the first pre-roll's."""
    lines = ["| pre-roll | runs | met both targets | stalled | failed | p95 median (ms) | Fisher p against "
             f"{prerolls[0]:g} s: misses / stalls |", "|---|---|---|---|---|---|---|"]
    finished = {p: [r for r in rows if r["preroll"] == p and "failed" not in r] for p in prerolls}
    counts = {p: (sum(not r["met"] for r in done), sum(r["stalled"] for r in done), len(done))
              for p, done in finished.items()}
    first = counts[prerolls[0]]
    for preroll, (missed, stalled, n) in counts.items():
        p95 = sorted(r["p95_ms"] for r in finished[preroll])
        p_missed, p_stalled = (fisher_exact([[k, n - k], [first[i], first[2] - first[i]]])[1]
                               for i, k in enumerate((missed, stalled)))
        lines.append(f"| {preroll:g} s | {n} | {n - missed} | {stalled} | "
                     f"{sum(r['preroll'] == preroll for r in rows) - n} | {p95[len(p95) // 2] if p95 else '-'} | "
                     f"{p_missed:.3g} / {p_stalled:.3g} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=20, help="runs per pre-roll (default 20)")
    parser.add_argument("--prerolls", default="3,0", help="pre-roll lengths in seconds, alternating (default 3,0)")
    parser.add_argument("--out", type=Path, default=Path("out/demo_runs"), help="where the runs go")
    parser.add_argument("--timeout", type=float, default=600.0, help="seconds one run may take (default 600)")
    parser.add_argument("--model", default="", help="the demo's --model (default: the bundled model)")
    parser.add_argument("--backend", default="auto", help="the demo's --backend (default auto)")
    args = parser.parse_args(argv)
    demo_args = [*(["--model", args.model] if args.model else []), "--backend", args.backend]
    prerolls = [float(p) for p in args.prerolls.split(",")]
    print(f"# {machine()}; {args.runs} runs per pre-roll, alternating {prerolls}; demo {' '.join(demo_args)}",
          flush=True)
    rows = []
    for i in range(args.runs * len(prerolls)):
        row = one_run(args.out / f"{i:03d}", prerolls[i % len(prerolls)], args.timeout, demo_args)
        rows.append(row)
        print(json.dumps(row), flush=True)
    (args.out / "runs.json").write_text(json.dumps(rows, indent=1) + "\n")
    print("\n" + table(rows, prerolls))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
