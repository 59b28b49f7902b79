"""How fast BagTripletDataset feeds training: decoded, resized frames per second through a DataLoader.

The sample bag's 100 frames (320×256) are written into three bags — jpeg CompressedImage in zstd mcap (the
sample bag itself), raw rgb8 Image in mcap, raw rgb8 in sqlite3 — and each is read as (t−1, t, t+1)
triplets at two training resolutions with `--workers` DataLoader workers, for `--epochs` passes. frames/s
counts every decoded frame (3 per item); the first batch (worker start-up) is timed separately. Each case
runs with torch's default_collate and with `collate_triplets` (which stacks `frames` once when
`frames_aug` is the same tensor), side by side; then the frames decoded per CPU second in one process,
a figure that does not depend on how busy a shared machine is.

    .venv/bin/python -m benchmarks.dataset_throughput            # target ≥ 300 frames/s with 2 workers
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from monopcc.data.bag import (CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, BagReader, RecordingWriter,
                              image_from_msg)
from monopcc.data.dataset import BagTripletDataset, collate_triplets
from monopcc.messages import intrinsics_from_camera_info

SAMPLE = Path(__file__).resolve().parents[1] / "bags" / "synthetic_colon"


def raw_copy(source: Path, target: Path, storage: str) -> Path:
    """The sample bag's frames and camera info as raw rgb8 Images in a new bag."""
    with BagReader(source) as reader, RecordingWriter(target, storage) as writer:
        infos = [m for _, _, m in reader.messages([CAMERA_INFO_TOPIC])]
        for info, (_, stamp, msg) in zip(infos, reader.messages([COMPRESSED_IMAGE_TOPIC])):
            writer.write_frame(stamp, image_from_msg(msg), intrinsics_from_camera_info(info)[0])
    return target


def throughput(bag: Path, height: int, width: int, workers: int, epochs: int, batch_size: int, collate=None):
    dataset = BagTripletDataset(bag, frame_offsets=(-1, 1), height=height, width=width)
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=workers,
                        persistent_workers=workers > 0, collate_fn=collate)
    start = time.perf_counter()
    items, first = 0, None
    for _ in range(epochs):
        for batch in loader:
            items += batch["frames"].shape[0]
            if first is None:
                first, items, steady_start = time.perf_counter() - start, 0, time.perf_counter()
    steady = time.perf_counter() - steady_start
    return first, items * 3 / steady


def cpu_cost(bag: Path, height: int, width: int) -> float:
    """Decoded frames per CPU second in this process (no DataLoader): what one idle core delivers, whatever
    the machine's load."""
    dataset = BagTripletDataset(bag, frame_offsets=(-1, 1), height=height, width=width)
    dataset[0]
    start = time.process_time()
    for i in range(len(dataset)):
        dataset[i]
    return len(dataset) * 3 / (time.process_time() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"BagTripletDataset throughput: {args.workers} workers, batch {args.batch_size}, {args.epochs} epochs "
          f"of 98 triplets; {os.cpu_count()} CPUs visible, load average {os.getloadavg()[0]:.1f} at start")
    with tempfile.TemporaryDirectory() as tmp:
        bags = {"jpeg CompressedImage, mcap zstd (sample bag)": SAMPLE,
                "rgb8 Image, mcap": raw_copy(SAMPLE, Path(tmp) / "mcap", "mcap"),
                "rgb8 Image, sqlite3": raw_copy(SAMPLE, Path(tmp) / "sqlite3", "sqlite3")}
        for name, bag in bags.items():
            for height, width in ((128, 160), (256, 320)):
                fps = {}
                for collate_name, collate in (("default_collate", None), ("collate_triplets", collate_triplets)):
                    first, fps[collate_name] = throughput(bag, height, width, args.workers, args.epochs,
                                                          args.batch_size, collate)
                    print(f"{name:46s} → {height}×{width}, {collate_name:16s}: {fps[collate_name]:6.0f} frames/s "
                          f"({fps[collate_name] / 3:4.0f} triplets/s), first batch {first:.2f} s")
                print(f"{'':46s}   collate_triplets / default_collate: "
                      f"{fps['collate_triplets'] / fps['default_collate']:.2f}×; one process: "
                      f"{cpu_cost(bag, height, width):.0f} frames per CPU second")
    return 0


if __name__ == "__main__":
    sys.exit(main())
