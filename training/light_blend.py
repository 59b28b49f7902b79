"""Blend a model's depth with the endoscope's light: the same networks, the depth's shape moved towards the falloff.

    monopcc-light-blend MODEL OUT [--weight 0.75]

OUT is MODEL with every DepthNet output blended in log inverse depth with the light's falloff, 1/d ∝ √(grey level
above the frame's black level), clipped pixels left to MODEL (`monopcc.networks.efficientnet.light_blended_disparities`;
weight 0 is MODEL's own depth, 1 the falloff's alone),
its scale still MODEL's. On real endoscope video, where the renders' cues transfer less than the light does, it is
the better depth; on renders it is the worse one (models/README.md has both figures). No training: seconds.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from monopcc.inference.model_file import (ModelFileError, bundled_model_path, depth_limits, read_model_file,
                                          with_depth_net_kwargs)

# chosen on a real validation clip: benchmarks/RESULTS.md, "The light's falloff blended into the bundled model"
DEFAULT_WEIGHT = 0.75


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="monopcc-light-blend", description=__doc__.splitlines()[0],
                                     epilog="\n".join(__doc__.splitlines()[2:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("model", type=Path, nargs="?", help="an EfficientNet-Lite0 model file (default: the bundled one)")
    parser.add_argument("out", type=Path, help="the model file to write")
    parser.add_argument("--weight", type=float, default=DEFAULT_WEIGHT,
                        help=f"the falloff's weight in [0, 1) (default {DEFAULT_WEIGHT})")
    args = parser.parse_args(argv)
    try:
        model = args.model or bundled_model_path()
        payload = read_model_file(model)
        if payload["depth_net"] != "efficientnet_lite0":
            raise ModelFileError(f"{model}: a {payload['depth_net']!r} DepthNet; the light's blend is an option of "
                                 "efficientnet_lite0 models")
        out = with_depth_net_kwargs(payload, model, args.out, {"light_blend": args.weight,
                                                               "depth_range": list(depth_limits(payload))},
                                    {"light_blend": f"{args.weight:g} (monopcc-light-blend of {Path(model).name})"})
    except (ModelFileError, FileNotFoundError, ValueError) as e:
        print(f"monopcc-light-blend: {e}", file=sys.stderr)
        return 2
    print(f"wrote {out}: {Path(model).name}'s networks, depth blended with the light's falloff at weight {args.weight:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
