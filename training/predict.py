"""Depth maps for an image folder, a video file or a bag's image topic, with a model file or official folder.

    monopcc-predict --input frames/ --out out/predict                  # bundled model
    monopcc-predict --input clip.mp4 --out out/clip --model run/model.pt --format npy
    monopcc-predict --input bags/synthetic_colon --out out/bag --output-size 256x320

Writes OUT/depth/<name>.png (16-bit, millimetres, 0 = invalid) and/or OUT/depth/<name>.npy (float32
metres, NaN invalid), and OUT/preview/<name>.png colour previews. <name> is the image's file stem, the
video frame number or the bag message's header stamp in nanoseconds.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
from tqdm import tqdm

from monopcc.data.bag import COMPRESSED_IMAGE_TOPIC, IMAGE_TOPIC, BagReader, image_from_msg
from monopcc.evaluation.visualize import colorize_depth
from monopcc.inference.backends import BACKENDS
from monopcc.inference.engine import Engine, NonFiniteOutput
from monopcc.inference.model_file import bundled_model_path, resolve_model
from monopcc.data.images import IMAGE_SUFFIXES, image_files, read_rgb
from monopcc.messages import stamp_to_ns

VIDEO_SUFFIXES = {".mp4", ".avi", ".mov", ".mkv", ".mpg", ".mpeg", ".webm"}


def is_bag(path: Path) -> bool:
    return (path.is_dir() and (path / "metadata.yaml").is_file()) or path.suffix in (".mcap", ".db3")


def read_folder(folder: Path) -> Iterator[tuple[str, np.ndarray]]:
    """(file stem, uint8 RGB) for every image in `folder`, in name order."""
    files = image_files(folder)
    if not files:
        raise FileNotFoundError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    for path in files:
        yield path.stem, read_rgb(path)


def read_video(path: Path) -> Iterator[tuple[str, np.ndarray]]:
    """(frame number, uint8 RGB) for every frame of a video file."""
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise ValueError(f"{path}: OpenCV cannot open this video")
    index = 0
    try:
        while True:
            ok, bgr = capture.read()
            if not ok:
                break
            yield f"{index:06d}", cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            index += 1
    finally:
        capture.release()
    if index == 0:
        raise ValueError(f"{path}: no frames could be decoded")


def read_bag(path: Path, topic: str | None) -> Iterator[tuple[str, np.ndarray]]:
    """(header stamp ns, uint8 RGB) for every message of the bag's image topic."""
    with BagReader(path) as reader:
        if topic is None:
            topic = next((t for t in (IMAGE_TOPIC, COMPRESSED_IMAGE_TOPIC) if t in reader.topics), None)
            if topic is None:
                topic = next((t for t, kind in sorted(reader.topics.items())
                              if kind in ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")), None)
        if topic is None:
            raise ValueError(f"{path}: no image topic; give one with --topic")
        for _, _, msg in reader.messages([topic]):
            yield str(stamp_to_ns(msg.header.stamp)), image_from_msg(msg)


def read_input(path: Path, topic: str | None) -> Iterator[tuple[str, np.ndarray]]:
    if not path.exists():
        raise FileNotFoundError(f"{path}: no such file or folder")
    if is_bag(path):
        return read_bag(path, topic)
    if path.is_dir():
        return read_folder(path)
    if path.suffix.lower() in VIDEO_SUFFIXES:
        return read_video(path)
    raise ValueError(f"{path}: not an image folder, a video ({', '.join(sorted(VIDEO_SUFFIXES))}) or a bag")


def depth_png_mm(depth: np.ndarray) -> np.ndarray:
    """(H, W) metres, NaN invalid → uint16 millimetres, 0 invalid (values clipped to 1…65535 mm)."""
    millimetres = np.nan_to_num(depth * 1000.0, nan=0.0)
    out = np.clip(np.rint(millimetres), 1, 65535).astype(np.uint16)
    out[~np.isfinite(depth)] = 0
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="monopcc-predict", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--input", required=True, type=Path, help="image folder, video file or bag")
    parser.add_argument("--out", required=True, type=Path, help="output folder")
    parser.add_argument("--model", help="model file or official weights folder (default: the bundled model)")
    parser.add_argument("--topic", help="bag image topic (default: the recording layout's, else the first image topic)")
    parser.add_argument("--format", choices=("png", "npy", "both"), default="both",
                        help="16-bit PNG in mm, .npy in metres, or both (default)")
    parser.add_argument("--no-preview", action="store_true", help="do not write colour previews")
    parser.add_argument("--output-size", help="HxW of the depth maps (default: each input's size)")
    parser.add_argument("--backend", choices=BACKENDS, default="auto", help="inference backend (default auto)")
    parser.add_argument("--device", default="cpu", help="cpu or cuda[:N] (default cpu)")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        size = None
        if args.output_size:
            height, _, width = args.output_size.lower().partition("x")
            size = (int(height), int(width))
        frames = read_input(args.input, args.topic)
        model = resolve_model(args.model or bundled_model_path())
        engine = Engine.from_model(model, backend=args.backend, device=args.device)
    except (FileNotFoundError, ValueError, RuntimeError) as error:
        print(f"monopcc-predict: {error}", file=sys.stderr)
        return 2
    depth_dir, preview_dir = args.out / "depth", args.out / "preview"
    depth_dir.mkdir(parents=True, exist_ok=True)
    if not args.no_preview:
        preview_dir.mkdir(parents=True, exist_ok=True)
    written = failed = 0
    try:
        for name, rgb in tqdm(frames, desc="depth", unit="frame"):
            try:
                depth = engine.infer(rgb, output_size=size, pose=False).depth
            except NonFiniteOutput as error:
                print(f"monopcc-predict: {name}: {error}", file=sys.stderr)
                failed += 1
                continue
            if args.format in ("png", "both"):
                cv2.imwrite(str(depth_dir / f"{name}.png"), depth_png_mm(depth))
            if args.format in ("npy", "both"):
                np.save(depth_dir / f"{name}.npy", depth)
            if not args.no_preview:
                cv2.imwrite(str(preview_dir / f"{name}.png"), colorize_depth(depth))
            written += 1
    except (FileNotFoundError, ValueError, RuntimeError) as error:
        print(f"monopcc-predict: {error}", file=sys.stderr)
        return 2
    print(f"wrote {written} depth maps to {depth_dir}" + (f" ({failed} frames gave NaN and were skipped)" if failed else ""))
    return 0 if written else 1


if __name__ == "__main__":
    raise SystemExit(main())
