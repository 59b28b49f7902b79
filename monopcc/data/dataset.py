"""Frame triplets (t + offsets) from rosbag2 recordings for self-supervised depth training.

Bags are indexed once (header stamps read in place, no image decoded); items are then read on demand, and
each DataLoader worker opens its own readers (sqlite handles do not survive fork).
"""
from __future__ import annotations

import glob
import hashlib
import os
import struct
import warnings
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset, default_collate
from tqdm import tqdm

from ..geometry import scale_intrinsics
from .augment import ColourJitter, flip_intrinsics, flip_pose, random_field_of_view
from .synthetic import PERTURBATIONS, perturb_brightness
from ..messages import intrinsics_from_camera_info, pose_matrix
from .bag import (CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC, IMAGE_TOPIC, BagError, BagReader, MissingTopicError,
                  bag_digest, depth_from_msg, deserialize, header_stamp_ns, image_from_msg)
from .fov import recording_mask, resized_mask
from .sfm import SfmSettings, run_sfm, uncertainty_warning
from .two_view import TwoViewSettings, cached_sequence_motions, default_cache_dir, motion_cache_key, sequence_motions

IMAGE_TYPES = ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage")
POSE_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseStamped")


def expand_bags(bags) -> list[Path]:
    """Paths or glob patterns (one or a sequence) → bag paths, de-duplicated. A pattern keeps only the bags
    it matches (directories with a metadata.yaml), in name order; a pattern matching none is an error."""
    patterns = [bags] if isinstance(bags, (str, Path)) else list(bags)
    paths: list[Path] = []
    for pattern in map(str, patterns):
        if glob.has_magic(pattern):
            matches = [Path(m) for m in sorted(glob.glob(pattern)) if (Path(m) / "metadata.yaml").is_file()]
            if not matches:
                raise FileNotFoundError(f"no bag (directory with a metadata.yaml) matches {pattern!r}")
        else:
            matches = [Path(pattern)]
        paths += [m for m in matches if m not in paths]
    if not paths:
        raise ValueError("no bags given")
    return paths


@dataclass
class BagFrames:
    """The index of one bag: image messages sorted by header stamp, with what each frame needs."""

    path: Path
    image_topic: str
    times: np.ndarray            # (F,) int64 bag timestamps, to fetch the image
    stamps: np.ndarray           # (F,) int64 header stamps
    K_normalised: np.ndarray     # (F, 3, 3) or None when the dataset's K is used
    depth_topic: str | None
    depth_times: np.ndarray      # (F,) int64 bag timestamps of the matching depth, −1 where none
    poses: np.ndarray | None     # (F, 4, 4) odom_T_cam, NaN where none
    topics_types: dict           # topic → message type
    two_view: tuple | None = None  # from optical flow: T (F, S, 4, 4) unit-translation T_t→s, usable (F, S),
    #                                triangulated points (F, S, N, 3) as `sequence_motions` gives them
    sources: np.ndarray | None = None  # (F, S) each target's source frames (two-view: chosen by parallax)
    fov: np.ndarray | None = None  # (H, W) bool at the bag's own size: its field of view (`fov_mask`)


def _nearest(sorted_stamps: np.ndarray, stamps: np.ndarray) -> np.ndarray:
    """Index into `sorted_stamps` (non-empty) of the nearest value for each of `stamps`."""
    right = np.clip(np.searchsorted(sorted_stamps, stamps), 0, len(sorted_stamps) - 1)
    left = np.clip(right - 1, 0, None)
    return np.where(np.abs(sorted_stamps[left] - stamps) <= np.abs(sorted_stamps[right] - stamps), left, right)


class BagTripletDataset(Dataset):
    """Items `(t, t + o for o in frame_offsets)` from one or many bags, never across a time gap or a bag.

    Item dict: `frames (N, 3, H, W)` float32 in [0, 1], target first, then the sources in `frame_offsets`
    order; `frames_aug` (colour-jittered, equal to `frames` without augmentation); `K`, `inv_K` (4, 4) at
    (H, W); `depth_gt (1, H, W)` metres, NaN invalid, when `depth_topic` is given; `pose_gt (4, 4)`
    odom_T_cam of the target when `pose_topic` is given (NaN when the bag has no pose near that stamp), and
    then `T_target_to_sources (S, 4, 4)`, the camera motion T_t→s = inv(odom_T_cam_s)·odom_T_cam_t per source
    in metres (NaN likewise). With `require_poses` only targets whose frames all have a pose are items.
    With `two_view` (a `TwoViewSettings`) and no pose topic, `T_target_to_sources` is instead the two-view
    motion of optical flow (`monopcc.data.two_view`, unit translation: the direction only) with
    `motion_usable (S,)`, False for flagged pairs, and `two_view_points (S, N, 3)`, triangulated inliers
    (x, y in [0, 1] of the image, depth for the unit translation; NaN rows pad); it is computed once per bag at the bag's own image size, on
    the frames as `perturbation` changes them, and cached in `two_view_cache` (default
    `monopcc.data.two_view.default_cache_dir()`) under the bag's content, the offsets, the size and the
    settings. Each source of a two-view item is the nearest frame on its offset's side, from the offset out to
    `max_gap` − 1 frames further, whose pair is usable (`sequence_motions`; slow motion has too little parallax at
    the offset itself). With `require_motion` only targets whose every pair is usable are items. `two_view` may instead be
    an `SfmSettings`: the same items from structure from motion of the bag (`monopcc.data.sfm.SfmModel.
    pair_motions`: the reconstruction's rotation and direction, and the target's sparse points, whose z holds the
    pair's length), with the bag's field-of-view mask; pairs with a frame SfM did not register are not usable.

    `image_topic` defaults to `/endoscope/image_raw`, or its `/compressed` when only that exists.
    Intrinsics come from the CameraInfo with the nearest stamp, or from `K` (normalised: fx/W, fy/H, cx/W,
    cy/H), which is required for bags without CameraInfo and overrides it otherwise. `max_gap` (seconds)
    splits a bag where consecutive frames are further apart; by default 2.5 × the bag's median interval.
    A `depth_topic` that is missing falls back to its `/compressedDepth`. With `augment`, each item gets one
    colour jitter (on `frames_aug`) and, with probability `flip_probability`, a horizontal flip of everything;
    with probability `fov_augment` also a drawn field of view (`monopcc.data.augment.random_field_of_view`): the
    networks' inputs (`frames_aug`) go black outside it and the item's `fov_mask` keeps the losses inside it.
    `perturbation` ("global", "global+local") changes each frame's brightness independently with MonoPCC's
    perturbations (`monopcc.data.synthetic.perturb_brightness`), as if recorded that way: on `frames` and
    `frames_aug` alike, drawn from NumPy's global generator (which `SeededItems` seeds per item).
    `fov_mask` ("auto": the bag folder's mask file, else the dark frame its images share, `monopcc.data.fov.
    recording_mask`; or a mask image; None: none) gives each item `fov_mask (1, H, W)` float32, 1 inside the field
    of view (all 1 for a bag without a border), which the losses and the two-view geometry respect.
    Messages that fail to decode are skipped (the next decodable item is returned) and counted in `skipped`,
    with a warning.
    """

    def __init__(self, bags, frame_offsets=(-1, 1), height: int = 256, width: int = 320, *,
                 image_topic: str | None = None, camera_info_topic: str = CAMERA_INFO_TOPIC,
                 depth_topic: str | None = None, pose_topic: str | None = None, K=None,
                 max_gap: float | None = None, sync_tolerance: float = 0.005, augment: bool = False,
                 flip_probability: float = 0.5, jitter: dict | None = None, perturbation: str = "none",
                 require_poses: bool = False, two_view: TwoViewSettings | SfmSettings | None = None, two_view_cache=None,
                 require_motion: bool = False, fov_mask: str | None = None, fov_augment: float = 0.0,
                 progress: bool = True):
        self.frame_offsets = tuple(int(o) for o in frame_offsets)
        if 0 in self.frame_offsets:
            raise ValueError(f"frame_offsets must not contain 0 (the target is always included): {frame_offsets}")
        self.height, self.width = int(height), int(width)
        self.K = None if K is None else np.asarray(K, dtype=np.float64).reshape(3, 3)
        self.augment, self.flip_probability = augment, flip_probability
        if not 0.0 <= fov_augment <= 1.0:
            raise ValueError(f"fov_augment is a probability in [0, 1], got {fov_augment}")
        self.fov_augment = float(fov_augment)
        if perturbation not in PERTURBATIONS:
            raise ValueError(f"perturbation must be one of {PERTURBATIONS}, got {perturbation!r}")
        self.perturbation = perturbation
        self.jitter = dict(brightness=0.2, contrast=0.2, saturation=0.2, hue=0.1) | (jitter or {})
        self.max_gap, self.sync_tolerance = max_gap, sync_tolerance
        if require_poses and pose_topic is None:
            raise ValueError("require_poses needs a pose_topic")
        if two_view is not None and pose_topic is not None:
            raise ValueError("the camera motion comes from a pose topic or from two-view geometry, not both")
        if require_motion and two_view is None:
            raise ValueError("require_motion needs two_view")
        self.skipped = 0
        self._bad: set = set()
        self._readers: dict[int, BagReader] = {}
        self._pid = os.getpid()
        self.bags = [self._index(path, image_topic, camera_info_topic, depth_topic, pose_topic)
                     for path in expand_bags(bags)]
        self.fov_mask = fov_mask
        if fov_mask is not None:
            for bag, index in enumerate(self.bags):
                index.fov = recording_mask(index.path, self._sample_frames(bag), fov_mask)
        if two_view is not None:
            self._add_two_view_motions(two_view, Path(two_view_cache or default_cache_dir()), progress)
        self.samples = np.concatenate([self._valid_targets(i, require_poses, require_motion)
                                       for i in range(len(self.bags))]) if self.bags else np.zeros((0, 2), np.int64)
        if len(self.samples) == 0:
            needs = f" and a {pose_topic} pose on each" if require_poses else \
                " and a usable two-view motion to each source" if require_motion else ""
            raise ValueError(f"no frame has all of the offsets {self.frame_offsets} within one bag without a gap"
                             f"{needs}: " + ", ".join(f"{b.path} ({len(b.stamps)} frames)" for b in self.bags))

    # ---------------------------------------------------------------------------------------- indexing
    def _index(self, path: Path, image_topic, camera_info_topic, depth_topic, pose_topic) -> BagFrames:
        with BagReader(path) as reader:
            image_topic = image_topic or (COMPRESSED_IMAGE_TOPIC if COMPRESSED_IMAGE_TOPIC in reader.topics
                                          and IMAGE_TOPIC not in reader.topics else IMAGE_TOPIC)
            if reader.require(image_topic) not in IMAGE_TYPES:
                raise BagError(f"bag {reader.path}: {image_topic} is {reader.topics[image_topic]}, not an image")
            times, stamps = self._stamps(reader, image_topic)
            order = np.argsort(stamps, kind="stable")
            times, stamps = times[order], stamps[order]
            K = None if self.K is not None else self._intrinsics(reader, camera_info_topic, stamps)
            depth_times = np.full(len(stamps), -1, np.int64)
            if depth_topic is not None:
                if depth_topic not in reader.topics and depth_topic + "/compressedDepth" in reader.topics:
                    depth_topic += "/compressedDepth"
                reader.require(depth_topic)
                d_times, d_stamps = self._stamps(reader, depth_topic)
                if len(d_stamps):
                    d_order = np.argsort(d_stamps)
                    match = self._match(d_stamps[d_order], stamps)
                    depth_times = np.where(match >= 0, d_times[d_order][match], -1)
            poses = None if pose_topic is None else self._poses(reader, pose_topic, stamps)
            topics_types = dict(reader.topics)
        return BagFrames(Path(path), image_topic, times, stamps, K, depth_topic, depth_times, poses, topics_types)

    def _stamps(self, reader: BagReader, topic: str) -> tuple[np.ndarray, np.ndarray]:
        """(bag timestamps, header stamps) of every message on `topic`; unreadable headers are skipped."""
        times, stamps, bad = [], [], 0
        for _, timestamp, rawdata in reader.raw_messages([topic]):
            try:
                stamps.append(header_stamp_ns(rawdata))
                times.append(timestamp)
            except ValueError:
                bad += 1
        if bad:
            warnings.warn(f"{reader.path}: skipped {bad} message(s) on {topic} with no readable header")
        return np.array(times, np.int64), np.array(stamps, np.int64)

    def _match(self, sorted_stamps: np.ndarray, stamps: np.ndarray) -> np.ndarray:
        """Index of the message within `sync_tolerance` of each stamp, −1 where none."""
        if len(sorted_stamps) == 0:
            return np.full(len(stamps), -1, np.int64)
        nearest = _nearest(sorted_stamps, stamps)
        close = np.abs(sorted_stamps[nearest] - stamps) <= self.sync_tolerance * 1e9
        return np.where(close, nearest, -1)

    def _intrinsics(self, reader: BagReader, topic: str, stamps: np.ndarray) -> np.ndarray:
        """(F, 3, 3) normalised K from the CameraInfo nearest to each frame."""
        if topic not in reader.topics:
            listing = ", ".join(sorted(reader.topics))
            raise MissingTopicError(f"bag {reader.path} has no camera info topic {topic!r} and no K was given "
                                    f"(pass K=normalised 3×3 intrinsics); its topics: {listing}")
        info_stamps, Ks = [], []
        for _, _, msg in reader.messages([topic]):
            K, width, height = intrinsics_from_camera_info(msg)
            if width <= 0 or height <= 0 or K[0, 0] <= 0:
                continue
            Ks.append(np.diag([1.0 / width, 1.0 / height, 1.0]) @ K)
            info_stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        if not Ks:
            raise BagError(f"bag {reader.path}: no usable CameraInfo on {topic} (zero size or fx); pass K")
        order = np.argsort(info_stamps)
        return np.stack(Ks)[order][_nearest(np.array(info_stamps, np.int64)[order], stamps)]

    def _poses(self, reader: BagReader, topic: str, stamps: np.ndarray) -> np.ndarray:
        """(F, 4, 4) odom_T_cam from the pose message matching each frame, NaN where none."""
        if reader.require(topic) not in POSE_TYPES:
            raise BagError(f"bag {reader.path}: {topic} is {reader.topics[topic]}; poses must be one of {POSE_TYPES}")
        pose_stamps, poses = [], []
        for _, _, msg in reader.messages([topic]):
            poses.append(pose_matrix(msg.pose if msg.__msgtype__ == "geometry_msgs/msg/PoseStamped" else msg.pose.pose))
            pose_stamps.append(msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec)
        out = np.full((len(stamps), 4, 4), np.nan)
        if poses:
            order = np.argsort(pose_stamps)
            match = self._match(np.array(pose_stamps, np.int64)[order], stamps)
            out[match >= 0] = np.stack(poses)[order][match[match >= 0]]
        return out

    def _add_two_view_motions(self, settings: TwoViewSettings | SfmSettings, cache_dir: Path, progress: bool) -> None:
        """Every bag's two-view motions (`BagFrames.two_view`), from the cache or computed with a progress bar;
        `two_view_flags` counts the flags over all bags."""
        gaps = {abs(o) for o in self.frame_offsets}
        pairs = [sum(len(index.stamps) - gap for gap in gaps) for index in self.bags]
        self.two_view_flags = {}
        sfm = isinstance(settings, SfmSettings)
        with tqdm(total=sum(pairs), unit="pair", desc="structure from motion" if sfm else "two-view motion",
                  disable=not progress, dynamic_ncols=True) as bar:
            for bag, index in enumerate(self.bags):
                content = bag_digest(index.path) + ("" if index.fov is None else
                                                    hashlib.sha256(np.packbits(index.fov).tobytes()).hexdigest())
                key = motion_cache_key(content, self.frame_offsets, self._native_size(bag), self.perturbation, settings)
                start = bar.n
                T, usable, points, flags, sources = cached_sequence_motions(cache_dir, key, lambda: self._compute_two_view(
                    bag, settings, lambda done: bar.update(start + done - bar.n)))
                bar.update(start + pairs[bag] - bar.n)
                index.two_view, index.sources = (T, usable, points), sources
                for flag, count in flags.items():
                    self.two_view_flags[flag] = self.two_view_flags.get(flag, 0) + int(count)

    def _sample_frames(self, bag: int, count: int = 32) -> list[np.ndarray]:
        """Up to `count` of the bag's frames, evenly spaced, at their own size: what its field of view is found in."""
        index = self.bags[bag]
        chosen = np.unique(np.linspace(0, len(index.stamps) - 1, min(count, len(index.stamps))).round().astype(int))
        keys = [(index.image_topic, int(index.times[i]), int(index.stamps[i])) for i in chosen]
        return [self._decode(bag, key, raw, image_from_msg) for key, raw in zip(keys, self._messages(bag, keys))]

    def _native_size(self, bag: int) -> tuple[int, int]:
        """(width, height) of the bag's first image."""
        index = self.bags[bag]
        key = (index.image_topic, int(index.times[0]), int(index.stamps[0]))
        image = self._decode(bag, key, self._messages(bag, [key])[0], image_from_msg)
        return image.shape[1], image.shape[0]

    def _compute_two_view(self, bag: int, settings: TwoViewSettings | SfmSettings, progress) -> tuple:
        """`sequence_motions` of one bag's frames at their own size (after `perturbation`, seeded per frame), or
        with `SfmSettings` the pair motions of their reconstruction."""
        index = self.bags[bag]
        reader = self._reader(bag)
        frames = []
        for topic, _, raw in reader.raw_messages([index.image_topic]):
            frames.append((header_stamp_ns(raw), image_from_msg(deserialize(raw, index.topics_types[topic]))))
        by_stamp = dict(frames)
        images = [by_stamp[int(stamp)] for stamp in index.stamps]
        if self.perturbation != "none":
            images = [perturb_brightness(image, self.perturbation, np.random.default_rng([int(stamp), 11]))
                      for image, stamp in zip(images, index.stamps)]
        height, width = images[0].shape[:2]
        K_normalised = np.broadcast_to(self.K, (len(images), 3, 3)) if self.K is not None else index.K_normalised
        K = np.diag([width, height, 1.0]) @ K_normalised
        if isinstance(settings, SfmSettings):
            pairs = sum(len(images) - abs(gap) for gap in {abs(o) for o in self.frame_offsets})
            try:
                model = run_sfm(images, K[0], index.fov, settings,
                                lambda stage, done, total: progress(int(pairs * done / total)) if stage == "mapping"
                                else None)
            except ValueError as error:  # SfmError, FieldOfViewError
                raise BagError(f"bag {index.path}: structure from motion: {error}") from error
            warning = uncertainty_warning(model.stats)
            if warning:
                warnings.warn(f"bag {index.path}: structure from motion: {warning}; its motion may be wrong")
            return model.pair_motions(self.frame_offsets)
        return sequence_motions(images, K, self.frame_offsets, settings, progress, index.fov)

    def source_frames(self, bag: int) -> np.ndarray:
        """(F, S) the frame of each target's sources: the two-view motion's choice (by parallax) where there is one,
        else target + offset (possibly outside the bag)."""
        index = self.bags[bag]
        if index.sources is not None:
            return index.sources
        return np.arange(len(index.stamps))[:, None] + np.array(self.frame_offsets)[None]

    def _valid_targets(self, bag: int, require_poses: bool = False, require_motion: bool = False) -> np.ndarray:
        """(n, 2) [bag, frame] for every frame whose sources (`source_frames`) all lie in the same gap-free segment
        (and, with `require_poses`, whose frames all have a pose; with `require_motion`, whose two-view motions are
        all usable)."""
        stamps = self.bags[bag].stamps
        if len(stamps) < 2:
            return np.zeros((0, 2), np.int64)
        intervals = np.diff(stamps)
        max_gap = 2.5 * np.median(intervals) if self.max_gap is None else self.max_gap * 1e9
        segment = np.concatenate([[0], np.cumsum(intervals > max_gap)])
        frames = np.arange(len(stamps))
        valid = np.ones(len(stamps), bool)
        for source in self.source_frames(bag).T:
            inside = (source >= 0) & (source < len(stamps))
            valid &= inside & (segment[np.clip(source, 0, len(stamps) - 1)] == segment)
        if require_poses:
            posed = np.isfinite(self.bags[bag].poses).all(axis=(1, 2))
            for offset in (0,) + self.frame_offsets:
                valid &= posed[np.clip(frames + offset, 0, len(stamps) - 1)]
        if require_motion:
            valid &= self.bags[bag].two_view[1].all(axis=1)
        return np.stack([np.full(valid.sum(), bag), frames[valid]], axis=1)

    def keep_span(self, start: float, stop: float) -> "BagTripletDataset":
        """Keep only the items whose target and sources all lie in the fraction [start, stop) of their bag's frames
        (in time order): two spans that do not overlap share no frame. Returns self; ValueError if none is left."""
        kept = []
        for bag, frame in self.samples:
            count = len(self.bags[bag].stamps)
            frames = np.concatenate([[frame], self.source_frames(bag)[frame]])
            kept.append(bool(((frames >= start * count) & (frames < stop * count)).all()))
        if not any(kept):
            raise ValueError(f"no item lies within the fraction [{start:g}, {stop:g}) of its bag: "
                             + ", ".join(f"{b.path} ({len(b.stamps)} frames)" for b in self.bags))
        self.samples = self.samples[np.array(kept)]
        return self

    # ------------------------------------------------------------------------------------------ reading
    def __len__(self) -> int:
        return len(self.samples)

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_readers"] = {}
        return state

    def close(self) -> None:
        """Close the readers this process opened (they reopen on demand)."""
        if getattr(self, "_pid", None) == os.getpid():  # a failed __init__ has no readers
            for reader in self._readers.values():
                reader.close()
        self._readers = {}

    def __del__(self):
        self.close()

    def _reader(self, bag: int) -> BagReader:
        """This process's reader for bag `bag` (reopened after a fork)."""
        if self._pid != os.getpid():
            self._readers, self._pid = {}, os.getpid()
        if bag not in self._readers:
            self._readers[bag] = BagReader(self.bags[bag].path)
        return self._readers[bag]

    def _messages(self, bag: int, wanted: list[tuple[str, int, int]]) -> list:
        """Serialised messages for `wanted` [(topic, bag time, header stamp)], in that order.

        Frames close together in time are read with one query, so that each storage chunk is read and
        decompressed once per item; far-apart ones with a query each.
        """
        reader = self._reader(bag)
        times = [time for _, time, _ in wanted]
        topics = sorted({topic for topic, _, _ in wanted})
        all_times = self.bags[bag].times
        frames_in_span = np.count_nonzero((all_times >= min(times)) & (all_times <= max(times)))
        windows = [(min(times), max(times) + 1)] if frames_in_span <= 2 * len(wanted) else \
            [(time, time + 1) for time in sorted(set(times))]
        found = {}
        for start, stop in windows:
            for topic, time, rawdata in reader.raw_messages(topics, start=start, stop=stop):
                found.setdefault((topic, time, header_stamp_ns(rawdata)), rawdata)
        missing = [key for key in wanted if key not in found]
        if missing:
            raise BagError(f"bag {self.bags[bag].path}: no message on {missing[0][0]} at {missing[0][1]} "
                           "(changed since indexing?)")
        return [found[key] for key in wanted]

    def _decode(self, bag: int, key: tuple[str, int, int], rawdata, decode):
        """`decode(deserialised message)`, or `_Undecodable` naming the message."""
        try:
            return decode(deserialize(rawdata, self.bags[bag].topics_types[key[0]]))
        except (ValueError, KeyError, IndexError, struct.error) as error:
            raise _Undecodable(bag, key, error) from error

    def _image(self, msg) -> np.ndarray:
        """Image message → `(height, width, 3)` uint8 RGB (area-averaged when shrinking)."""
        image = image_from_msg(msg)
        if image.shape[:2] != (self.height, self.width):
            shrink = image.shape[0] > self.height and image.shape[1] > self.width
            image = cv2.resize(image, (self.width, self.height),
                               interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        return image

    def _depth(self, msg) -> np.ndarray:
        """Depth message → `(height, width)` metres (nearest-neighbour resize), NaN invalid."""
        return cv2.resize(depth_from_msg(msg), (self.width, self.height), interpolation=cv2.INTER_NEAREST)

    def _item(self, sample: int) -> dict:
        bag, target = (int(v) for v in self.samples[sample])
        index = self.bags[bag]
        frames = [target] + [int(source) for source in self.source_frames(bag)[target]]
        wanted = [(index.image_topic, int(index.times[f]), int(index.stamps[f])) for f in frames]
        with_depth = index.depth_topic is not None and index.depth_times[target] >= 0
        if with_depth:
            wanted.append((index.depth_topic, int(index.depth_times[target]), int(index.stamps[target])))
        if self._bad & {(bag, key) for key in wanted}:
            raise _Undecodable(bag, None, None)
        messages = self._messages(bag, wanted)
        images = np.empty((len(frames), 3, self.height, self.width), np.float32)  # (N, 3, H, W) in [0, 1]
        rng = np.random.default_rng(np.random.randint(2 ** 31)) if self.perturbation != "none" else None
        for k, (key, raw) in enumerate(zip(wanted[:len(frames)], messages)):
            image = self._decode(bag, key, raw, self._image)
            if rng is not None:
                image = perturb_brightness(image, self.perturbation, rng)
            np.multiply(image.transpose(2, 0, 1), np.float32(1 / 255), out=images[k])
        K_normalised = self.K if index.K_normalised is None else index.K_normalised[target]
        K = scale_intrinsics(torch.as_tensor(K_normalised, dtype=torch.float32), self.height, self.width)[0]
        item = {}
        if index.depth_topic is not None:
            depth = self._decode(bag, wanted[-1], messages[-1], self._depth) if with_depth else \
                np.full((self.height, self.width), np.nan, np.float32)
            item["depth_gt"] = torch.from_numpy(depth)[None]
        if index.poses is not None:
            item["pose_gt"] = torch.as_tensor(index.poses[target], dtype=torch.float32)
            item["T_target_to_sources"] = torch.as_tensor(
                np.stack([np.linalg.inv(index.poses[target + o]) @ index.poses[target] for o in self.frame_offsets]),
                dtype=torch.float32)
        if index.two_view is not None:
            item["T_target_to_sources"] = torch.as_tensor(index.two_view[0][target], dtype=torch.float32)
            item["motion_usable"] = torch.as_tensor(index.two_view[1][target])
            item["two_view_points"] = torch.as_tensor(index.two_view[2][target], dtype=torch.float32)
        jittered, flipped = images, False
        if self.augment:
            jitter = ColourJitter.draw(**self.jitter)
            jittered = np.stack([jitter(image.transpose(1, 2, 0)).transpose(2, 0, 1) for image in images])
            if torch.rand(1).item() < self.flip_probability:
                flipped = True
                images, jittered = images[..., ::-1], jittered[..., ::-1]
                K = flip_intrinsics(K, self.width)
                if "depth_gt" in item:
                    item["depth_gt"] = item["depth_gt"].flip(-1)
                if "pose_gt" in item:
                    item["pose_gt"] = flip_pose(item["pose_gt"])
                if "T_target_to_sources" in item:
                    item["T_target_to_sources"] = flip_pose(item["T_target_to_sources"])
                if "two_view_points" in item:
                    item["two_view_points"][..., 0] = 1 - item["two_view_points"][..., 0]
        drawn = None
        if self.augment and self.fov_augment and torch.rand(1).item() < self.fov_augment:
            drawn = random_field_of_view(self.height, self.width)
            jittered = jittered * drawn.astype(np.float32)
            if "two_view_points" in item:
                item["two_view_points"] = points_inside(item["two_view_points"], drawn)
        item["frames"] = torch.from_numpy(np.ascontiguousarray(images))
        item["frames_aug"] = item["frames"] if jittered is images else torch.from_numpy(np.ascontiguousarray(jittered))
        item["K"], item["inv_K"] = K, torch.linalg.inv(K)
        if self.fov_mask is not None or (self.augment and self.fov_augment):
            mask = np.ones((self.height, self.width), np.float32) if index.fov is None else \
                resized_mask(index.fov, self.height, self.width).astype(np.float32)
            mask = mask[:, ::-1] if flipped else mask
            item["fov_mask"] = torch.from_numpy(np.ascontiguousarray(mask if drawn is None else mask * drawn))[None]
        return item

    def __getitem__(self, sample: int) -> dict:
        """Item `sample`, or the next one whose messages all decode (undecodable messages are counted once)."""
        for attempt in range(len(self.samples)):
            try:
                return self._item((sample + attempt) % len(self.samples))
            except _Undecodable as failure:
                if failure.key is None:
                    continue  # holds a message already known to be undecodable
                self._bad.add((failure.bag, failure.key))
                self.skipped = len(self._bad)
                warnings.warn(f"BagTripletDataset: skipped {self.skipped} undecodable message(s) so far in this "
                              f"process; latest {self.bags[failure.bag].path} {failure.key[0]} at stamp "
                              f"{failure.key[2]}: {failure.error}", RuntimeWarning)
        raise BagError("no item of the dataset could be decoded: " + ", ".join(str(b.path) for b in self.bags))


def points_inside(points: torch.Tensor, mask: np.ndarray) -> torch.Tensor:
    """points (…, N, 3) rows (x, y in [0, 1] of the image, pixel centres at 0 and 1; z), NaN rows pad → the same
    with the rows outside `mask` (H, W) bool set to NaN."""
    height, width = mask.shape
    x = (points[..., 0] * (width - 1)).round().nan_to_num(-1).long()
    y = (points[..., 1] * (height - 1)).round().nan_to_num(-1).long()
    inside = (x >= 0) & (x < width) & (y >= 0) & (y < height)
    inside[inside.clone()] = torch.from_numpy(mask)[y[inside], x[inside]]
    return points.masked_fill(~inside[..., None], float("nan"))


def collate_triplets(items: list[dict]) -> dict:
    """`default_collate` for BagTripletDataset items that stacks `frames` once when `frames_aug` is the same
    tensor (no augmentation), so that batches cost half the copying and inter-process traffic."""
    shared = all(item["frames_aug"] is item["frames"] for item in items)
    batch = default_collate([{k: v for k, v in item.items() if not (shared and k == "frames_aug")} for item in items])
    if shared:
        batch["frames_aug"] = batch["frames"]
    return batch


class _Undecodable(Exception):
    """A message of an item failed to deserialise or decode (`key` None: one known before)."""

    def __init__(self, bag: int, key, error):
        super().__init__(f"{key}: {error}")
        self.bag, self.key, self.error = bag, key, error
