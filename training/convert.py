"""Convert public endoscopy datasets, image folders and videos into bags in the recording layout.

    python -m training.convert scared   DATASET/keyframe_1  out/scared_d1k1  [--size 320 256]
    python -m training.convert hamlyn   rectified01         out/hamlyn01
    python -m training.convert simcol3d SyntheticColon_I/Frames_S1 out/simcol_s1
    python -m training.convert folder   frames_or_video.mp4 out/mine --intrinsics 0.82 1.02 0.5 0.5
    python -m training.convert colmap   colmap/sparse/0 colmap/images out/mine_sfm

Every bag gets /endoscope/image_raw (or .../compressed), /endoscope/camera_info and, where the dataset has
them, /ground_truth/depth (metres) and /ground_truth/odom; stamps at --fps from the first frame.

How each layout maps:
- SCARED keyframe: left frames from image_02/data/*.png|jpg (the layout of the depth-estimation ports of
  SCARED) or data/left_finalpass/*.png or data/left/*.png (extracted video frames); K = M1 of
  endoscope_calibration.yaml (at the frames' size); depth from data/scene_points/scene_pointsNNNNNN.tiff, NNNNNN
  the number in the frame's file name (x, y, z in millimetres, left view on top when the file stacks left over
  right) where present, else left_depth_map.tiff for the first frame. Millimetres → metres; z ≤ 0 or
  non-finite → NaN.
- Hamlyn rectified sequence: image01/*.jpg|png, depth01/*.png (16-bit millimetres, 0 invalid),
  intrinsics.txt (3×3 or 3×4, pixels).
- SimCol3D: Frames_XN/FrameBuffer_NNNN.png and Depth_NNNN.png (16-bit, value/(256·255) × 20 cm), K from
  cam.txt beside the folder, poses from SavedPosition_XN.txt (cm) and SavedRotationQuaternion_XN.txt
  (x y z w) in Unity's left-handed frame, made right-handed by mirroring y (T → S·T·S, S = diag(1, −1, 1, 1)).
- folder: images in name order, or the frames of a video file, with the given normalised K.
- colmap: a COLMAP model (cameras, images, points3D; .bin or .txt) and its image folder: structure-from-motion
  truth (`monopcc.data.sfm`). Every image of the folder becomes a frame; the registered ones get sparse
  /ground_truth/depth (each point the frame observes at its observed pixel, 0 elsewhere) and their pose on
  /ground_truth/odom, at SfM's own scale, which the bag's metadata states (such bags are scored median-scaled
  only). Frames of a camera with distortion are undistorted to a pinhole camera of the same size.
"""
from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from scipy.spatial.transform import Rotation
from tqdm import tqdm

from monopcc.data.bag import RecordingWriter
from monopcc.data.images import IMAGE_SUFFIXES, image_files, read_rgb
from monopcc.data.sfm import read_colmap, sfm_model, uncertainty_warning, write_sfm_bag


class Sequence:
    """Frames of one recording: `len()`, `image(i)` (H, W, 3) RGB, `depth(i)` metres or None,
    `pose(i)` odom_T_cam or None, and `K` pixel intrinsics for the frames' own size."""

    def __init__(self, images: list[Path], K: np.ndarray, depth: Callable[[int], np.ndarray | None] = lambda i: None,
                 poses: np.ndarray | None = None):
        if not images:
            raise ValueError("no frames found")
        self.images, self.K, self._depth, self.poses = images, np.asarray(K, dtype=np.float64), depth, poses

    def __len__(self) -> int:
        return len(self.images)

    def image(self, i: int) -> np.ndarray:
        return read_rgb(self.images[i])

    def depth(self, i: int) -> np.ndarray | None:
        return self._depth(i)

    def pose(self, i: int) -> np.ndarray | None:
        return None if self.poses is None else self.poses[i]


def read_unchanged(path: Path) -> np.ndarray:
    """A depth image file as stored (16-bit png, float tiff …)."""
    data = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if data is None:
        raise ValueError(f"{path}: not a readable depth image")
    return data


def millimetres_to_metres(depth_mm: np.ndarray) -> np.ndarray:
    """Depth in mm (0, negative or non-finite = invalid) → float32 metres with NaN invalid."""
    depth = depth_mm.astype(np.float32) * np.float32(1e-3)
    depth[~(np.isfinite(depth) & (depth > 0))] = np.nan
    return depth


def read_matrix(path: Path) -> np.ndarray:
    """Pixel K (3, 3) from a text file of 9 (3×3) or 12 (3×4) numbers."""
    try:
        numbers = np.array([float(x) for x in re.split(r"[\s,;\[\]]+", path.read_text()) if x])
    except (OSError, ValueError) as error:
        raise ValueError(f"{path}: cannot read intrinsics: {error}") from error
    if numbers.size not in (9, 12):
        raise ValueError(f"{path}: expected a 3×3 or 3×4 matrix, found {numbers.size} numbers")
    return numbers.reshape(3, -1)[:, :3]


# ------------------------------------------------------------------------------------------- datasets
def scared(keyframe: Path) -> Sequence:
    """A SCARED keyframe directory (see the module docstring for the layouts read)."""
    candidates = [keyframe / "image_02" / "data", keyframe / "data" / "left_finalpass", keyframe / "data" / "left"]
    folder = next((c for c in candidates if c.is_dir() and image_files(c)), None)
    if folder is None:
        raise ValueError(f"{keyframe}: no left frames in any of " + ", ".join(str(c) for c in candidates))
    images = image_files(folder)
    calibration = keyframe / "endoscope_calibration.yaml"
    storage = cv2.FileStorage(str(calibration), cv2.FILE_STORAGE_READ) if calibration.is_file() else None
    M1 = None if storage is None or not storage.isOpened() else storage.getNode("M1").mat()
    if M1 is None or M1.shape != (3, 3):
        raise ValueError(f"{calibration}: no 3×3 left camera matrix M1")
    scene_points = keyframe / "data" / "scene_points"
    height = read_rgb(images[0]).shape[0]

    def depth(i: int) -> np.ndarray | None:
        digits = re.findall(r"\d+", images[i].stem)
        path = scene_points / f"scene_points{int(digits[-1]) if digits else i:06d}.tiff"
        if not path.is_file():
            path = keyframe / "left_depth_map.tiff" if i == 0 else None
        if path is None or not path.is_file():
            return None
        xyz = read_unchanged(path)
        if xyz.ndim != 3 or xyz.shape[2] < 3:
            raise ValueError(f"{path}: expected a 3-channel x, y, z image")
        if xyz.shape[0] == 2 * height:
            xyz = xyz[:height]  # left view stacked over right
        return millimetres_to_metres(xyz[:, :, 0])  # OpenCV returns the channels as z, y, x

    return Sequence(images, M1, depth)


def hamlyn(sequence: Path) -> Sequence:
    """A Hamlyn rectified sequence directory (image01/, depth01/, intrinsics.txt)."""
    images = image_files(sequence / "image01")
    if not images:
        raise ValueError(f"{sequence}: no images in {sequence / 'image01'}")
    depth_files = {p.stem: p for p in image_files(sequence / "depth01")}

    def depth(i: int) -> np.ndarray | None:
        path = depth_files.get(images[i].stem)
        return None if path is None else millimetres_to_metres(read_unchanged(path))

    return Sequence(images, read_matrix(sequence / "intrinsics.txt"), depth)


def simcol3d(frames: Path) -> Sequence:
    """A SimCol3D `Frames_XN` directory; cam.txt and the pose files sit beside it."""
    images = image_files(frames, "FrameBuffer_*")
    if not images:
        raise ValueError(f"{frames}: no FrameBuffer_*.png")
    name = frames.name.removeprefix("Frames_")
    positions_file = frames.parent / f"SavedPosition_{name}.txt"
    rotations_file = frames.parent / f"SavedRotationQuaternion_{name}.txt"
    poses = None
    if positions_file.is_file() and rotations_file.is_file():
        positions = np.loadtxt(positions_file, ndmin=2) * 0.01
        quaternions = np.loadtxt(rotations_file, ndmin=2)
        if len(positions) < len(images) or len(quaternions) < len(images):
            raise ValueError(f"{frames}: {len(images)} frames but {len(positions)} positions and "
                             f"{len(quaternions)} rotations")
        left_handed = np.tile(np.eye(4), (len(images), 1, 1))
        left_handed[:, :3, :3] = Rotation.from_quat(quaternions[:len(images)]).as_matrix()
        left_handed[:, :3, 3] = positions[:len(images)]
        mirror = np.diag([1.0, -1.0, 1.0, 1.0])
        poses = mirror @ left_handed @ mirror
        poses = np.linalg.inv(poses[0]) @ poses  # odom = the first camera pose

    def depth(i: int) -> np.ndarray | None:
        path = frames / images[i].name.replace("FrameBuffer_", "Depth_")
        if not path.is_file():
            return None
        depth_m = read_unchanged(path).astype(np.float32) / np.float32(256 * 255) * np.float32(0.20)
        if depth_m.ndim == 3:
            depth_m = depth_m[:, :, 0]
        depth_m[depth_m <= 0] = np.nan
        return depth_m

    return Sequence(images, read_matrix(frames.parent / "cam.txt"), depth, poses)


def folder(path: Path, K_normalised: np.ndarray, video_frames: Path | None = None) -> Sequence:
    """Images of a folder in name order, or the frames of a video file (extracted to `video_frames`)."""
    if path.is_file():
        if video_frames is None:
            raise ValueError("a video needs a folder to extract its frames to")
        path = extract_video(path, video_frames)
    images = image_files(path)
    if not images:
        raise ValueError(f"{path}: no images ({', '.join(IMAGE_SUFFIXES)})")
    height, width = read_rgb(images[0]).shape[:2]
    return Sequence(images, np.diag([width, height, 1.0]) @ K_normalised)


def extract_video(video: Path, out: Path) -> Path:
    """Every frame of `video` as out/NNNNNN.png."""
    capture = cv2.VideoCapture(str(video))
    if not capture.isOpened():
        raise ValueError(f"{video}: OpenCV cannot open this video")
    out.mkdir(parents=True, exist_ok=True)
    count = 0
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        cv2.imwrite(str(out / f"{count:06d}.png"), frame)
        count += 1
    capture.release()
    if count == 0:
        raise ValueError(f"{video}: no frames could be read")
    return out


# --------------------------------------------------------------------------------------------- output
def resized(sequence: Sequence, i: int, size: tuple[int, int] | None):
    """Frame i (image, depth, K) at `size` = (width, height), or at its own size."""
    image, depth, K = sequence.image(i), sequence.depth(i), sequence.K.copy()
    if size is not None and (image.shape[1], image.shape[0]) != tuple(size):
        width, height = size
        K[0] *= width / image.shape[1]
        K[1] *= height / image.shape[0]
        image = cv2.resize(image, (width, height), interpolation=cv2.INTER_AREA)
    if depth is not None and depth.shape != image.shape[:2]:
        depth = cv2.resize(depth, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
    return image, depth, K


def write_bag(sequence: Sequence, output: Path, fps: float = 30.0, storage: str = "mcap", compressed: bool = False,
              size: tuple[int, int] | None = None, start_stamp_ns: int = 1_700_000_000_000_000_000,
              progress: Callable[[int], None] | None = None) -> Path:
    """Write every frame of `sequence` into a new bag at `output`."""
    with RecordingWriter(output, storage, compressed_images=compressed, compress=compressed) as writer:
        for i in range(len(sequence)):
            image, depth, K = resized(sequence, i, size)
            writer.write_frame(start_stamp_ns + int(round(i * 1e9 / fps)), image, K, depth, sequence.pose(i))
            if progress is not None:
                progress(i + 1)
    return output


def convert_colmap(sparse_dir: Path, images_dir: Path, output: Path, fps: float, storage: str,
                   start_stamp_ns: int = 1_700_000_000_000_000_000) -> dict:
    """A COLMAP model and its images → an SfM bag (`monopcc.data.sfm.write_sfm_bag`); returns the model's stats."""
    reconstruction = read_colmap(sparse_dir)
    files = image_files(images_dir, "**/*") if images_dir.is_dir() else []
    if not files:
        raise ValueError(f"{images_dir}: no images ({', '.join(IMAGE_SUFFIXES)})")
    model = sfm_model(reconstruction, [p.relative_to(images_dir).as_posix() for p in files])
    stamps = [start_stamp_ns + int(round(i * 1e9 / fps)) for i in range(len(files))]
    with tqdm(total=len(files), unit="frame", desc="writing the SfM bag") as bar:
        write_sfm_bag(model, [read_rgb(p) for p in files], stamps, output, storage,
                      progress=lambda done: bar.update(done - bar.n))
    return model.stats


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="dataset", required=True)
    for name, help_text in (("scared", "a SCARED keyframe directory"), ("hamlyn", "a Hamlyn rectified sequence"),
                            ("simcol3d", "a SimCol3D Frames_* directory"),
                            ("folder", "a folder of images or a video file"),
                            ("colmap", "a COLMAP model (SPARSE_DIR) and its images (IMAGES_DIR): SfM truth")):
        command = sub.add_parser(name, help=help_text)
        command.add_argument("input", type=Path, metavar="SPARSE_DIR" if name == "colmap" else "input")
        if name == "colmap":
            command.add_argument("images", type=Path, metavar="IMAGES_DIR")
        command.add_argument("output", type=Path, help="bag directory to create (must not exist)")
        command.add_argument("--fps", type=float, default=30.0, help="frame rate of the stamps")
        command.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap")
        if name == "colmap":
            continue
        command.add_argument("--compressed", action="store_true", help="jpeg images and zstd storage compression")
        command.add_argument("--size", type=int, nargs=2, metavar=("WIDTH", "HEIGHT"), help="resize the frames")
        if name == "folder":
            command.add_argument("--intrinsics", type=float, nargs=4, required=True, metavar=("FX", "FY", "CX", "CY"),
                                 help="normalised by image size: fx/W, fy/H, cx/W, cy/H")
            command.add_argument("--frames-dir", type=Path, help="where to extract a video's frames "
                                                                  "(default: OUTPUT_frames beside the bag)")
    return parser.parse_args(argv)


def sequence_from_args(args: argparse.Namespace) -> Sequence:
    if not args.input.exists():
        raise FileNotFoundError(f"{args.input} does not exist")
    if args.dataset == "scared":
        return scared(args.input)
    if args.dataset == "hamlyn":
        return hamlyn(args.input)
    if args.dataset == "simcol3d":
        return simcol3d(args.input)
    fx, fy, cx, cy = args.intrinsics
    frames_dir = args.frames_dir or args.output.with_name(args.output.name + "_frames")
    return folder(args.input, np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]]), frames_dir)


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.dataset == "colmap":
        try:
            stats = convert_colmap(args.input, args.images, args.output, args.fps, args.storage)
        except (ValueError, FileExistsError) as error:  # an SfmError is a ValueError
            print(f"convert colmap: {error}", file=sys.stderr)
            return 2
        print(f"wrote {stats['frames']} frames to {args.output}: {stats['registered']} registered, "
              f"{stats['observations_per_frame']:.0f} points per frame, camera {stats['camera_model']}"
              + (" (frames undistorted to a pinhole camera)" if stats["camera_model"] not in ("PINHOLE", "SIMPLE_PINHOLE")
                 else "") + "; scale: SfM's own (scored median-scaled only)")
        warning = uncertainty_warning(stats)
        if warning:
            print(f"convert colmap: warning: {warning}", file=sys.stderr)
        return 0
    try:
        sequence = sequence_from_args(args)
    except (ValueError, FileNotFoundError) as error:
        print(f"convert {args.dataset}: {error}", file=sys.stderr)
        return 2
    try:
        with tqdm(total=len(sequence), unit="frame", desc=f"converting {args.dataset}") as bar:
            write_bag(sequence, args.output, args.fps, args.storage, args.compressed,
                      tuple(args.size) if args.size else None, progress=lambda done: bar.update(done - bar.n))
    except FileExistsError as error:
        print(f"convert {args.dataset}: {error}", file=sys.stderr)
        return 2
    except ValueError as error:
        print(f"convert {args.dataset}: {error} (the bag at {args.output} is incomplete)", file=sys.stderr)
        return 2
    print(f"wrote {len(sequence)} frames to {args.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
