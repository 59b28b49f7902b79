"""How much slower does the network run inside depth_node than alone, under each thread policy?
Answer: benchmarks/RESULTS.md, "depth_node: the demo, and the network time in the node" and "OpenVINO's threads".

The network time inside the node against the same engine in a process of its own, per backend and policy,
side by side in alternating blocks.

    .venv/bin/python -m benchmarks.probes.threads                     # bundled model, 256×320, 30 Hz, 3 blocks
    .venv/bin/python -m benchmarks.probes.threads --backends openvino --policies spinning,passive --blocks 2
    .venv/bin/python -m benchmarks.probes.threads --pinning --busy 1    # OpenVINO threads pinned or floating
    .venv/bin/python -m benchmarks.probes.threads --demo --backends channels_last,auto --policies spinning,passive

A policy is the environment of the node's process and of the engine's own process:
- `spinning`: GOMP_SPINCOUNT=300000, which is what libgomp (torch's OpenMP) does when no wait policy is set:
  idle workers spin that long before they sleep. depth_node ran so before issue 27.
- `passive`: OMP_WAIT_POLICY=PASSIVE, idle workers sleep at once: depth_node's policy now
  (`monopcc.inference.threads`).
- `passive-1`: passive with one thread (OMP_NUM_THREADS=1; the runtimes take torch's thread count), which
  leaves the other core to the executor and the other processes.

In each block, each (backend, policy) in turn: (1) the engine alone in a fresh process, `--frames` frames of
the sample bag: median DepthNet + PoseNet forward ("own process"); (2) depth_node as its own process fed the
sample bag's frames at `--rate` Hz for `--seconds` (`benchmarks.common.run_rate`): output rate, drops,
receive→publish and the network time inside the node. The gap is (2)'s network time ÷ (1)'s. This process,
the publisher, shares the cores as a camera driver or a bag player would.

`--demo`: (2) is `python -m monopcc_ros.demo` instead (the sample bag played at 30 Hz by bag_play into
depth_node and bag_record, three processes, the model at its own input size): frames processed, receive→publish p95 and the network time in the node from its summary.json.

`--pinning`: the DepthNet and PoseNet heads on OpenVINO with its threads pinned to cores (its default) and
floating (the openvino backend's setting), each in a fresh process, alternating for `--blocks` blocks, while
`--busy` other processes each keep a core half busy in 5 ms bursts, as a player, a recorder and an executor do.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

POLICIES = {
    "spinning": {"GOMP_SPINCOUNT": "300000"},
    "passive": {"OMP_WAIT_POLICY": "PASSIVE"},
    "passive-1": {"OMP_WAIT_POLICY": "PASSIVE", "OMP_NUM_THREADS": "1"},
}
SET_BY_POLICIES = ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT", "OMP_NUM_THREADS")


def environment(policy: str) -> dict:
    """This process's environment with `policy`'s settings in place of any of SET_BY_POLICIES."""
    env = {name: value for name, value in os.environ.items() if name not in SET_BY_POLICIES}
    return {**env, **POLICIES[policy]}


def engine_alone(model: str, backend: str, input_size: str, frames: int) -> None:
    """Print {"network_ms": median forward} of the engine on the sample bag's frames: the "own process" time."""
    from benchmarks.common import SAMPLE_BAG, sample_frames
    from monopcc.inference.engine import Engine
    from monopcc.inference.model_file import resolve_model
    height, width = (int(v) for v in input_size.split("x"))
    engine = Engine.from_model(resolve_model(model), backend=backend, input_height=height, input_width=width)
    images = sample_frames(SAMPLE_BAG, 16)
    forwards = [engine.infer(images[i % len(images)]).forward for i in range(frames + 1)][1:]  # the first: no pose
    print(json.dumps({"network_ms": 1e3 * float(np.median(forwards)), "backend": engine.backend}))


def openvino_alone(model: str, input_size: str, frames: int, pinned: bool) -> None:
    """Print {"network_ms": median depth + pose forward} of the two heads on OpenVINO, threads `pinned` or not."""
    import tempfile
    import time

    import torch

    from monopcc.inference.heads import DepthHead, PoseHead
    from monopcc.inference.model_file import resolve_model
    from monopcc.inference.onnx import openvino_runner
    height, width = (int(v) for v in input_size.split("x"))
    loaded = resolve_model(model)
    with tempfile.TemporaryDirectory() as cache:
        runs = [(openvino_runner(head, x, Path(cache), torch.get_num_threads(), pinned), x)
                for head, x in ((DepthHead(loaded.depth_net), torch.rand(1, 3, height, width)),
                                (PoseHead(loaded.pose_net), torch.rand(1, 6, height, width)))]
        times = []
        for _ in range(frames + 1):
            begun = time.perf_counter()
            for run, x in runs:
                run(x)
            times.append(time.perf_counter() - begun)
    print(json.dumps({"network_ms": 1e3 * float(np.median(times[1:]))}))


def pinning(args, model: str) -> None:
    """OpenVINO pinned and floating, each in a process of its own, alternating for `args.blocks` blocks, while
    `args.busy` other processes each keep a core half busy."""
    burst = "import time\nwhile True:\n t = time.perf_counter()\n while time.perf_counter() - t < 0.005: pass\n time.sleep(0.005)"
    others = [subprocess.Popen([sys.executable, "-c", burst]) for _ in range(args.busy)]
    results = {True: [], False: []}
    try:
        for block in range(args.blocks):
            for pinned in results:
                run = subprocess.run([sys.executable, "-m", "benchmarks.probes.threads", "--openvino-alone", str(int(pinned)),
                                      "--model", model, "--input-size", args.input_size, "--frames", str(args.frames)],
                                     capture_output=True, text=True, cwd=REPO, env=environment("passive"), check=True)
                results[pinned].append(json.loads(run.stdout.strip().splitlines()[-1])["network_ms"])
                print(f"{block:5d} {'pinned' if pinned else 'floating':>9s} {results[pinned][-1]:7.1f} ms", flush=True)
    finally:
        for other in others:
            other.kill()
    pinned, floating = (float(np.median(results[p])) for p in (True, False))
    print(f"OpenVINO at {args.input_size}, passive waits, {args.busy} half-busy processes beside: median depth + pose "
          f"forward pinned {pinned:.1f} ms, floating {floating:.1f} ms, floating ÷ pinned {floating / pinned:.2f}")


def own_process(model: str, backend: str, input_size: str, frames: int, env: dict) -> dict:
    """(1): {"network_ms", "backend"} of the engine alone in a fresh process with `env`."""
    alone = subprocess.run([sys.executable, "-m", "benchmarks.probes.threads", "--engine-alone", "--model", model,
                            "--backends", backend, "--input-size", input_size, "--frames", str(frames)],
                           capture_output=True, text=True, cwd=REPO, env=env, check=True)
    return json.loads(alone.stdout.strip().splitlines()[-1])


def demo(args, model: str) -> None:
    """`--demo`: the engine alone against depth_node between bag_play and bag_record, per backend and policy."""
    import tempfile
    from monopcc.inference.model_file import resolve_model
    loaded = resolve_model(model)
    size = f"{loaded.input_height}x{loaded.input_width}"  # the demo runs the model at its own size
    print(f"model {model} at its input size {size}; the sample bag through `python -m monopcc_ros.demo`")
    print(f"{'block':>5s} {'backend':>14s} {'policy':>10s} {'processed':>10s} {'receive→publish p95':>20s} "
          f"{'network in node':>16s} {'own process':>12s} {'gap':>6s}")
    for block in range(args.blocks):
        for backend in args.backends.split(","):
            for policy in args.policies.split(","):
                env = environment(policy)
                own = own_process(model, backend, size, args.frames, env)
                with tempfile.TemporaryDirectory() as out:
                    subprocess.run([sys.executable, "-m", "monopcc_ros.demo", "--out", out, "--model", model,
                                    "--backend", backend], cwd=REPO, env=env, check=True, capture_output=True)
                    summary = json.loads((Path(out) / "summary.json").read_text())
                network = summary["network_ms_median"]
                print(f"{block:5d} {backend + '→' + summary['backend']:>14s} {policy:>10s} "
                      f"{summary['processed_share']:10.0%} {summary['latency_ms_p95']:20.1f} {network:16.1f} "
                      f"{own['network_ms']:12.1f} {network / own['network_ms']:6.2f}", flush=True)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="model file (default: the bundled model)")
    parser.add_argument("--backends", default="openvino,channels_last")
    parser.add_argument("--policies", default="spinning,passive,passive-1", help=", ".join(POLICIES))
    parser.add_argument("--input-size", default="256x320", help="network input HxW")
    parser.add_argument("--rate", type=float, default=30.0, help="input rate, Hz")
    parser.add_argument("--seconds", type=float, default=8.0, help="measured seconds per node run")
    parser.add_argument("--frames", type=int, default=40, help="frames of the engine alone")
    parser.add_argument("--blocks", type=int, default=3, help="alternating blocks of every (backend, policy)")
    parser.add_argument("--demo", action="store_true", help="run the node as `make demo` does (player, recorder)")
    parser.add_argument("--pinning", action="store_true", help="OpenVINO's threads pinned or floating instead")
    parser.add_argument("--busy", type=int, default=1, help="half-busy processes beside --pinning's runs")
    parser.add_argument("--engine-alone", action="store_true", help=argparse.SUPPRESS)  # (1), in its own process
    parser.add_argument("--openvino-alone", type=int, choices=(0, 1), help=argparse.SUPPRESS)  # pinned or not
    args = parser.parse_args(argv)
    from monopcc.inference.model_file import bundled_model_path
    model = str(args.model or bundled_model_path())
    if args.engine_alone:
        engine_alone(model, args.backends, args.input_size, args.frames)
        return 0
    if args.openvino_alone is not None:
        openvino_alone(model, args.input_size, args.frames, bool(args.openvino_alone))
        return 0
    if args.pinning:
        pinning(args, model)
        return 0
    if args.demo:
        demo(args, model)
        return 0
    os.environ.setdefault("ROS_DOMAIN_ID", str(100 + os.getpid() % 100))
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    from benchmarks.common import SAMPLE_BAG, machine, run_rate, sample_frames
    frames = sample_frames(SAMPLE_BAG, 16)
    print(f"machine: {machine()}; load average {os.getloadavg()[0]:.2f}")
    print(f"model {model}, network input {args.input_size}, {args.rate:g} Hz in for {args.seconds:g} s per run")
    print(f"{'block':>5s} {'backend':>14s} {'policy':>10s} {'out Hz':>7s} {'dropped':>9s} {'receive→publish':>16s} "
          f"{'network in node':>16s} {'own process':>12s} {'gap':>6s}")
    gaps = {}
    for block in range(args.blocks):
        for backend in args.backends.split(","):
            for policy in args.policies.split(","):
                env = environment(policy)
                own = own_process(model, backend, args.input_size, args.frames, env)["network_ms"]
                options = argparse.Namespace(backend=backend, device="cpu", input_size=args.input_size)
                r = run_rate(Path(model), args.rate, args.seconds, frames, options, env=env)
                gap = r["network"][0] / own
                gaps.setdefault((backend, policy), []).append((gap, r["depth_hz"], r["receive_to_publish"][1]))
                print(f"{block:5d} {backend:>14s} {policy:>10s} {r['depth_hz']:7.1f} {r['dropped']:>4d}/{r['node_in']:<4d} "
                      f"{r['receive_to_publish'][0]:7.1f}/{r['receive_to_publish'][1]:<7.1f} "
                      f"{r['network'][0]:7.1f}/{r['network'][1]:<7.1f} {own:12.1f} {gap:6.2f}", flush=True)
    print("\nmedian over blocks: backend, policy: gap (network in node ÷ own process), output Hz, receive→publish p95 ms")
    for (backend, policy), values in gaps.items():
        gap, hz, p95 = np.median(np.asarray(values), axis=0)
        print(f"  {backend:>14s} {policy:>10s}: gap {gap:.2f}, {hz:.1f} Hz, p95 {p95:.1f} ms")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
