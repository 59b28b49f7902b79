"""Structure from motion of a recording: the geometric truth and camera motion of real video, as a bag.

    monopcc-sfm RECORDING OUT [--mask auto] [--intrinsics FX FY CX CY] [--frame-step N] [--max-frames N]

RECORDING is a bag (its frames and, unless --intrinsics is given, the intrinsics of its CameraInfo) or a folder of
images (the intrinsics then from --intrinsics, else found by COLMAP with a lens distortion, --camera-model, and the
frames undistorted). pycolmap runs SIFT features, sequential matching and global mapping (or --mapper incremental); the
bag OUT holds every frame, sparse depth (each point a frame observes, at its observed pixel, 0 elsewhere) and the
camera poses, at SfM's own scale: `monopcc-evaluate` scores such a bag median-scaled only. Frames keep the
recording's stamps (a folder's get --fps). It prints the reconstruction's own uncertainty of the rotation between
neighbouring frames, and warns where that is too large for the bag to be truth.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from monopcc.data.bag import BagError
from monopcc.data.fov import FieldOfViewError, detect_mask, read_mask, write_mask
from monopcc.data.images import image_files, read_rgb
from monopcc.data.sfm import (FOUND_CAMERA_MODELS, MAPPERS, SfmError, SfmSettings, colmap_option_pairs,
                              restart_summary, run_sfm, uncertainty_warning, write_sfm_bag)
from monopcc.evaluation.scoring import EvalSettings, read_sequence


def read_recording(path: Path, frame_step: int, max_frames: int | None, fps: float
                   ) -> tuple[list[np.ndarray], list[int], np.ndarray | None]:
    """(frames (H, W, 3) uint8 RGB, stamps ns, pixel K (3, 3) from the bag's CameraInfo or None) of a bag or an
    image folder, every `frame_step`-th up to `max_frames`."""
    if (path / "metadata.yaml").is_file() or path.suffix in (".mcap", ".db3"):
        frames = read_sequence(path, EvalSettings(frame_step=frame_step, max_frames=max_frames))
        if not frames:
            raise SfmError(f"{path}: no image messages")
        height, width = frames[0].image.shape[:2]
        K = None if frames[0].K_normalised is None else np.diag([width, height, 1.0]) @ frames[0].K_normalised
        return [f.image for f in frames], [f.stamp_ns for f in frames], K
    files = image_files(path)[::frame_step][:max_frames]
    if not files:
        raise SfmError(f"{path}: neither a bag (metadata.yaml) nor a folder of images")
    return [read_rgb(p) for p in files], [1_700_000_000_000_000_000 + int(round(i * 1e9 / fps)) for i in
                                          range(len(files))], None


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="monopcc-sfm", description=__doc__.splitlines()[0],
                                     epilog="\n".join(__doc__.splitlines()[2:]),
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recording", type=Path, help="a bag or a folder of images")
    parser.add_argument("output", type=Path, help="bag directory to create (must not exist)")
    parser.add_argument("--intrinsics", type=float, nargs=4, metavar=("FX", "FY", "CX", "CY"),
                        help="normalised by image size (fx/W, fy/H, cx/W, cy/H); default: the bag's CameraInfo, "
                             "or found by COLMAP for a folder")
    parser.add_argument("--mask", default="auto", help="field of view: auto (the dark frame every image shares), "
                                                       "none, or a mask image (non-zero inside)")
    parser.add_argument("--frame-step", type=int, default=1, help="every N-th frame")
    parser.add_argument("--max-frames", type=int, help="at most this many frames")
    parser.add_argument("--fps", type=float, default=30.0, help="stamps of a folder's frames")
    parser.add_argument("--overlap", type=int, default=SfmSettings.overlap,
                        help="each frame is matched with the frames 2^k after it, k < OVERLAP")
    parser.add_argument("--max-features", type=int, default=SfmSettings.max_features, help="SIFT features per frame")
    parser.add_argument("--mapper", choices=MAPPERS, default=SfmSettings.mapper,
                        help="COLMAP's global mapper (GLOMAP: rotation averaging, then positions) or its "
                             "incremental one")
    parser.add_argument("--max-point-error", type=float, default=SfmSettings.max_point_error,
                        help="px: points of a larger mean reprojection error are not kept as truth")
    parser.add_argument("--no-restart", dest="restart", action="store_false",
                        help="keep the mapper's model where its direction of travel disagrees with the two views "
                             "(default: start again from the poses the two views give, keep that where they agree)")
    parser.add_argument("--colmap", nargs="+", default=[], metavar="STAGE.NAME=VALUE",
                        help="further COLMAP options, STAGE one of extraction, matching, verification, mapping "
                             "(e.g. mapping.mapper.bundle_adjustment.ceres.loss_function_type=CAUCHY)")
    parser.add_argument("--camera-model", choices=FOUND_CAMERA_MODELS, default=SfmSettings.camera_model,
                        help="without known intrinsics: the COLMAP camera model to find (focal length, principal "
                             "point and 1, 2 or 4 distortion terms)")
    parser.add_argument("--refine-intrinsics", action="store_true", help="let bundle adjustment refine known "
                                                                          "intrinsics")
    parser.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
    args = parser.parse_args(argv)
    if args.frame_step < 1 or (args.max_frames is not None and args.max_frames < 1):
        parser.error("--frame-step and --max-frames must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    try:
        if args.output.exists():
            raise FileExistsError(f"{args.output} already exists")
        frames, stamps, K = read_recording(args.recording, args.frame_step, args.max_frames, args.fps)
        height, width = frames[0].shape[:2]
        if args.intrinsics:
            fx, fy, cx, cy = args.intrinsics
            K = np.array([[fx * width, 0, cx * width], [0, fy * height, cy * height], [0, 0, 1.0]])
        mask = None if args.mask == "none" else detect_mask(frames) if args.mask == "auto" else \
            read_mask(args.mask, (width, height))
        settings = SfmSettings(overlap=args.overlap, max_features=args.max_features,
                               refine_intrinsics=args.refine_intrinsics, camera_model=args.camera_model,
                               mapper=args.mapper, restart=args.restart,
                               max_point_error=args.max_point_error, colmap=colmap_option_pairs(args.colmap))
        bars = {}

        def progress(stage: str, done: int, total: int) -> None:
            bar = bars.get(stage) or bars.setdefault(stage, tqdm(total=total, unit="frame", desc=stage,
                                                                 dynamic_ncols=True))
            bar.update(done - bar.n)

        model = run_sfm(frames, K, mask, settings, progress)
        for bar in bars.values():
            bar.close()
        with tqdm(total=len(frames), unit="frame", desc="writing") as bar:
            write_sfm_bag(model, frames, stamps, args.output, args.storage, lambda done: bar.update(done - bar.n))
        if mask is not None and not mask.all():
            write_mask(args.output / "fov_mask.png", mask)
    except (SfmError, FieldOfViewError, BagError, FileNotFoundError, FileExistsError) as error:
        print(f"monopcc-sfm: {error}", file=sys.stderr)
        return 2
    s = model.stats
    print(f"wrote {args.output}: {s['registered']} of {s['frames']} frames registered, {s['points']} points "
          f"({s['observations_per_frame']:.0f} per frame), mean track length {s['mean_track_length']:.1f}, "
          f"reprojection error {s['reprojection_error_px']:.2f} px, camera {s['camera_model']}"
          + ("" if K is not None else " (found by COLMAP; frames undistorted)")
          + (f"; field of view {mask.mean():.0%} of the frame" if mask is not None and not mask.all() else "")
          + ("" if s["rotation_sd_deg"] is None else f"; rotation 1σ {s['rotation_sd_deg']:.3f}° per frame")
          + ("" if s["two_view_direction_deg"] is None
             else f"; direction of travel {s['two_view_direction_deg']:.1f}° from the two views'")
          + ("" if restart_summary(s.get("two_view_restart")) is None
             else f"; {restart_summary(s['two_view_restart'])}"))
    warning = uncertainty_warning(s)
    if warning:
        print(f"monopcc-sfm: warning: {warning}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
