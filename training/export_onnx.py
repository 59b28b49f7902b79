"""Export a model's DepthNet and PoseNet to ONNX (dynamic height and width) for onnxruntime.

    python -m training.export_onnx --model run/model.pt --out out/onnx
    (needs the optional extra: pip install 'monopcc_ros[onnx]')

Writes OUT/depth.onnx (`image` (1,3,H,W) in [0,1] → `disp` (1,1,H,W) sigmoid disparity at full resolution)
and OUT/pose.onnx (`image` (1,6,H,W), earlier frame first → `axisangle`, `translation` (1,1,3)), for
onnxruntime or another ONNX runtime. (The inference engine's "onnx" backend exports its own, cached under
names keyed by the model's weights and the input size.)
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.inference.onnx import export_onnx


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="export_onnx", description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="model file or official weights folder (default: the bundled model)")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--height", type=int, help="height of the example input (default: the model's)")
    parser.add_argument("--width", type=int, help="width of the example input (default: the model's)")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset (default 17)")
    args = parser.parse_args(argv)
    try:
        model = resolve_model(args.model or bundled_model_path())
        depth_path, pose_path = export_onnx(model.depth_net, model.pose_net, args.out,
                                            args.height or model.input_height, args.width or model.input_width,
                                            opset=args.opset)
    except (ModuleNotFoundError, FileNotFoundError, ValueError) as error:
        print(f"export_onnx: {error}", file=sys.stderr)
        return 2
    print(f"wrote {depth_path} and {pose_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
