"""Is a structure-from-motion failure a wrong minimum, or do the data not single out the truth?
Answer: benchmarks/RESULTS.md, "A wrong solution the covariance is sure of".

On a bag with exact truth (a render), `monopcc.data.sfm.run_sfm` as `monopcc-sfm` runs it, then bundle adjustment
of the same tracks from other starts, each with the mapper's loss (Cauchy's) and the intrinsics fixed:
- `mapper`: the mapper's own solution, as it is;
- `truth`: the true poses, every point re-triangulated from its track;
- `towards F`: the poses a fraction F of the way from the mapper's (brought to the truth's frame and path length)
  to the true ones;
- `two views`: `monopcc.data.sfm.two_view_restart`, what `run_sfm` tries where the direction is warned of: the poses
  the frames' two-view motions give alone;
- `forward`, `backward` (`--straight`): the mapper's rotations, the camera centres on a straight line along the
  mean viewing direction over the mapper's path length.
Per start: the mean and median reprojection error and the mean Cauchy loss over every observation of the
mapper's tracks (a point behind a camera counts as a 1000 px miss), and the result against the truth
(`monopcc.evaluation.scoring.sfm_agreement`). A start that ends nearer the truth at a lower cost shows a wrong
minimum; a wrong solution at a lower cost than the truth's shows a cost that does not single out the truth.

    .venv/bin/python -m benchmarks.probes.sfm_minimum out/sfm_slow_circle_2x/test/seq_3008 --towards 0.5 0.8
    .venv/bin/python -m benchmarks.probes.sfm_minimum out/sfm_tune_circle_2x/test/seq_5010 --straight
"""
from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from benchmarks.common import machine  # noqa: E402
from monopcc.data.fov import detect_mask  # noqa: E402
from monopcc.data.sfm import (SfmError, bundle_adjusted, read_colmap, retriangulated, run_sfm, sfm_model,  # noqa: E402
                              two_view_motions, two_view_restart, with_poses)
from monopcc.evaluation.scoring import EvalSettings, read_sequence, sfm_agreement  # noqa: E402
from monopcc.messages import K_pixels  # noqa: E402

BEHIND_PX = 1000.0


def reprojection_errors(reconstruction) -> np.ndarray:
    """(N,) px, every observation of every point; a point behind its camera counts as `BEHIND_PX`."""
    errors = []
    for image in reconstruction.images.values():
        observed = [p for p in image.points2D if p.has_point3D()] if image.has_pose else []
        if not observed:
            continue
        pose = image.cam_from_world().matrix()
        in_camera = np.array([reconstruction.point3D(p.point3D_id).xyz for p in observed]) @ pose[:, :3].T + pose[:, 3]
        error = np.full(len(observed), BEHIND_PX)
        front = in_camera[:, 2] > 0
        xy = np.array([p.xy for p in observed])[front]
        error[front] = np.linalg.norm(image.camera.img_from_cam(in_camera[front]) - xy, axis=1)
        errors.append(error)
    return np.concatenate(errors) if errors else np.zeros(0)


def inverted(world_T_cam: dict) -> dict:
    """{name: world_T_cam (4, 4)} → {name: cam_T_world}."""
    return {name: np.linalg.inv(pose) for name, pose in world_T_cam.items()}


def interpolated(a: np.ndarray, b: np.ndarray, fraction: float) -> np.ndarray:
    """The pose (4, 4) `fraction` of the way from a to b: rotation along the geodesic, centre on the line."""
    from scipy.spatial.transform import Rotation, Slerp

    out = np.eye(4)
    out[:3, :3] = Slerp([0.0, 1.0], Rotation.from_matrix([a[:3, :3], b[:3, :3]]))(fraction).as_matrix()
    out[:3, 3] = (1 - fraction) * a[:3, 3] + fraction * b[:3, 3]
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bag", help="a bag with exact truth (poses and dense depth)")
    parser.add_argument("--max-frames", type=int)
    parser.add_argument("--towards", type=float, nargs="*", default=[], help="fractions of the way to the truth")
    parser.add_argument("--straight", action="store_true", help="also the forward and backward straight-path starts")
    args = parser.parse_args(argv)
    print(machine())
    frames = read_sequence(args.bag, EvalSettings(max_frames=args.max_frames))
    images = [f.image for f in frames]
    height, width = images[0].shape[:2]
    mask = detect_mask(images)
    names = [f"{i:06d}.png" for i in range(len(frames))]
    truth = dict(zip(names, (f.odom_T_cam for f in frames)))
    with tempfile.TemporaryDirectory(prefix="sfm_minimum_") as work:
        run_sfm(images, K_pixels(frames[0].K_normalised, height, width), None if mask.all() else mask,
                workdir=work)
        mapper = max((read_colmap(p) for p in (Path(work) / "sparse").iterdir()), key=lambda r: r.num_reg_images())
        motions = two_view_motions(Path(work) / "database.db", mapper, names)
    found = {image.name: np.linalg.inv(np.vstack([image.cam_from_world().matrix(), [0, 0, 0, 1]]))
             for image in mapper.images.values() if image.has_pose}  # world_T_cam
    first = next(name for name in names if name in found)  # the mapper's poses in the truth's frame and path length
    align = truth[first] @ np.linalg.inv(found[first])
    in_truth = {name: align @ pose for name, pose in found.items()}
    ordered = [name for name in names if name in found]

    def path(poses: dict) -> float:
        return sum(np.linalg.norm(poses[b][:3, 3] - poses[a][:3, 3]) for a, b in zip(ordered, ordered[1:]))

    scale = path({name: truth[name] for name in ordered}) / path(in_truth)
    for pose in in_truth.values():
        pose[:3, 3] = truth[first][:3, 3] + scale * (pose[:3, 3] - truth[first][:3, 3])
    starts = [("mapper", lambda: mapper), ("truth", lambda: bundle_adjusted(with_poses(mapper, inverted(truth)), False))]
    starts += [(f"towards {f:g}", lambda f=f: bundle_adjusted(with_poses(mapper, inverted({
        n: interpolated(in_truth[n], truth[n], f) for n in ordered})), False)) for f in args.towards]
    starts.append(("two views", lambda: two_view_restart(mapper, motions, names, False)))
    if args.straight:
        axis = np.mean([found[n][:3, 2] for n in ordered], axis=0)
        axis /= np.linalg.norm(axis)
        for label, sign in (("forward", 1.0), ("backward", -1.0)):
            def straight(sign=sign):
                line = {}
                for index, name in enumerate(ordered):
                    line[name] = found[name].copy()
                    line[name][:3, 3] = found[first][:3, 3] + sign * axis * path(found) * index / (len(ordered) - 1)
                return bundle_adjusted(retriangulated(bundle_adjusted(with_poses(mapper, inverted(line)), False)), False)
            starts.append((label, straight))
    print(f"{args.bag}: {len(ordered)} of {len(names)} frames registered, {width}×{height}")
    print(f"{'start':<14} {'mean px':>8} {'median px':>10} {'Cauchy/obs':>11} {'rotation error °':>17} "
          f"{'direction error °':>18} {'depth Abs Rel':>14}")
    for label, make in starts:
        reconstruction = make()
        errors = reprojection_errors(reconstruction)
        if not errors.size:
            print(f"{label:<14} no observation left: the start went nowhere")
            continue
        try:
            agreement = sfm_agreement(sfm_model(reconstruction, names), [f.odom_T_cam for f in frames],
                                      [f.depth for f in frames])
        except SfmError as error:  # every point behind its cameras: a start that went nowhere
            print(f"{label:<14} {errors.mean():8.3f} {np.median(errors):10.3f}  {error}")
            continue
        print(f"{label:<14} {errors.mean():8.3f} {np.median(errors):10.3f} {np.log1p(errors ** 2).mean():11.4f} "
              f"{agreement['rotation_error_deg']:17.3f} {agreement['direction_error_deg']:18.2f} "
              f"{agreement['depth_abs_rel']:14.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
