"""How fast does the synthetic renderer make a recording, with 1 and with N worker processes?
Answer: benchmarks/RESULTS.md, "Current figures" (the synthetic renderer's row).

Renders the same frames (default 300 at 320×256) in one run with each worker count and prints the wall
time, frames/s, the CPU seconds used (this process and its workers) and the speed-up; then writes them as a
compressed mcap bag to time the whole command. On a shared machine the wall time grows with the load
average (printed); CPU seconds per frame do not, and CPU s / min(workers, free cores) is the wall time to
expect on an idle machine.

    .venv/bin/python -m benchmarks.probes.synthetic_speed                      # 300 frames, workers 1 and 2
    .venv/bin/python -m benchmarks.probes.synthetic_speed --frames 60 --workers 2
"""
from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from monopcc.data.synthetic import SyntheticConfig, make_scene, render_sequence, write_synthetic_bag


def cpu_seconds() -> float:
    """User + system CPU time of this process and of its finished children."""
    own, children = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--width", type=int, default=320)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--skip-bag", action="store_true", help="do not time the bag writing")
    args = parser.parse_args(argv)
    config = SyntheticConfig(width=args.width, height=args.height, frames=args.frames)
    print(f"synthetic renderer: {args.frames} frames at {args.width}×{args.height}, "
          f"{os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.1f} at start")

    start = time.perf_counter()
    make_scene(config)
    print(f"scene (tube, texture, path): {time.perf_counter() - start:.1f} s")
    seconds = {}
    for workers in args.workers:
        start, cpu_start = time.perf_counter(), cpu_seconds()
        count = sum(1 for _ in render_sequence(config, workers=workers))
        seconds[workers] = time.perf_counter() - start
        cpu = cpu_seconds() - cpu_start
        print(f"workers={workers}: {count} frames in {seconds[workers]:.1f} s = {count / seconds[workers]:.2f} "
              f"frames/s (scene included); CPU {cpu:.1f} s = {cpu / count:.3f} s/frame, load average now "
              f"{os.getloadavg()[0]:.1f}")
    base = min(seconds)
    for workers, value in seconds.items():
        if workers != base:
            print(f"speed-up workers={workers} vs workers={base}: {seconds[base] / value:.2f}×")
    if not args.skip_bag:
        workers = max(args.workers)
        with tempfile.TemporaryDirectory() as tmp:
            start, cpu_start = time.perf_counter(), cpu_seconds()
            write_synthetic_bag(Path(tmp) / "bag", config, compressed=True, workers=workers)
            elapsed, cpu = time.perf_counter() - start, cpu_seconds() - cpu_start
            size = sum(f.stat().st_size for f in (Path(tmp) / "bag").iterdir())
        print(f"compressed mcap bag with workers={workers}: {elapsed:.1f} s, CPU {cpu:.1f} s, {size / 1e6:.1f} MB "
              f"(target: 300 frames in under 120 s on 2 cores)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
