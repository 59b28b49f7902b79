"""Which bags a run trains and validates on, with their topics: from the command line or a YAML file.

YAML (unknown keys are refused with their name):

    topics: {image: ..., camera_info: ..., depth: ..., pose: ...}   # defaults for every bag (optional)
    augment: true                                                    # colour jitter and flips (optional)
    perturbation: global+local                                       # MonoPCC brightness perturbation of
                                                                     # the training frames (optional)
    train: [path, {bag: path, topics: {...}}, ...]
    val: [...]                                                       # optional

Relative bag paths in a YAML file are taken relative to the file. Bags with the same topics share one
`BagTripletDataset`; triplets never straddle bags.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import yaml
from torch.utils.data import ConcatDataset, Dataset

from monopcc.data.bag import DEPTH_GT_TOPIC, ODOM_GT_TOPIC
from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import PERTURBATIONS
from monopcc.data.sfm import SfmSettings
from monopcc.data.two_view import TwoViewSettings

TOPIC_KEYS = ("image", "camera_info", "depth", "pose")
_TOP_KEYS = ("topics", "augment", "perturbation", "train", "val")


@dataclass(frozen=True)
class BagSource:
    path: str
    topics: dict = field(default_factory=dict)


@dataclass
class DataSpec:
    train: list
    val: list = field(default_factory=list)
    augment: bool = True
    perturbation: str = "none"

    @classmethod
    def from_args(cls, args) -> "DataSpec":
        """The bags of the command line or of `--data`. The command line's topic flags (`--image-topic`,
        `--pose-topic`, …), `--no-augment` and `--perturbation`, when given, apply over the file's topics (its
        defaults and each bag's own), `augment` and `perturbation`."""
        if args.data is None and not args.bags:
            raise ValueError("no training bags: give BAG ... or --data FILE")
        topics = _check_topics({key: getattr(args, f"{key}_topic") for key in TOPIC_KEYS
                                if getattr(args, f"{key}_topic")}, "command line")
        if args.data is not None:
            if args.bags or args.val:
                raise ValueError("give bags either on the command line or in --data, not both")
            spec = cls.from_yaml(args.data)
            spec = replace(spec, train=[BagSource(s.path, s.topics | topics) for s in spec.train],
                           val=[BagSource(s.path, s.topics | topics) for s in spec.val])
        else:
            spec = cls([BagSource(str(b), topics) for b in args.bags], [BagSource(str(b), topics) for b in args.val])
        if args.no_augment:
            spec = replace(spec, augment=False)
        if args.perturbation is not None:
            spec = replace(spec, perturbation=args.perturbation)
        return spec

    @classmethod
    def from_yaml(cls, path: str | Path) -> "DataSpec":
        path = Path(path)
        try:
            data = yaml.safe_load(path.read_text())
        except (OSError, yaml.YAMLError) as e:
            raise ValueError(f"{path}: cannot read the dataset description: {e}") from e
        if not isinstance(data, dict):
            raise ValueError(f"{path}: expected a mapping with 'train' (and 'val', 'topics', 'augment')")
        unknown = sorted(set(data) - set(_TOP_KEYS))
        if unknown:
            raise ValueError(f"{path}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(_TOP_KEYS)}")
        defaults = _check_topics(data.get("topics") or {}, f"{path}: topics")
        if not isinstance(data.get("augment", True), bool):
            raise ValueError(f"{path}: augment must be true or false")

        def sources(key: str) -> list:
            entries = data.get(key) or []
            if not isinstance(entries, list):
                raise ValueError(f"{path}: {key} must be a list of bags")
            out = []
            for entry in entries:
                if isinstance(entry, str):
                    entry = {"bag": entry}
                if not isinstance(entry, dict) or "bag" not in entry or set(entry) - {"bag", "topics"}:
                    raise ValueError(f"{path}: each {key} entry is a path or {{bag: path, topics: {{...}}}}, "
                                     f"got {entry!r}")
                bag = Path(entry["bag"])
                topics = {**defaults, **_check_topics(entry.get("topics") or {}, f"{path}: {entry['bag']}")}
                out.append(BagSource(str(bag if bag.is_absolute() else path.parent / bag), topics))
            return out

        perturbation = data.get("perturbation", "none")
        if perturbation not in PERTURBATIONS:
            raise ValueError(f"{path}: perturbation must be one of {', '.join(PERTURBATIONS)}")
        spec = cls(sources("train"), sources("val"), augment=data.get("augment", True), perturbation=perturbation)
        if not spec.train:
            raise ValueError(f"{path}: no training bags listed under 'train'")
        return spec

    def to_json(self) -> dict:
        return {"train": [vars(s) for s in self.train], "val": [vars(s) for s in self.val], "augment": self.augment,
                "perturbation": self.perturbation}

    @classmethod
    def from_json(cls, data: dict) -> "DataSpec":
        return cls([BagSource(**s) for s in data["train"]], [BagSource(**s) for s in data["val"]], data["augment"],
                   data.get("perturbation", "none"))


def _check_topics(topics: dict, where: str) -> dict:
    if not isinstance(topics, dict):
        raise ValueError(f"{where}: topics must be a mapping of {', '.join(TOPIC_KEYS)}")
    unknown = sorted(set(topics) - set(TOPIC_KEYS))
    if unknown:
        raise ValueError(f"{where}: unknown topic key(s) {', '.join(unknown)}; allowed: {', '.join(TOPIC_KEYS)}")
    return dict(topics)


def build_dataset(sources: list, config, augment: bool, ground_truth: bool = False,
                  perturbation: str = "none", motion: str | None = None) -> Dataset:
    """One BagTripletDataset per group of bags with the same topics (concatenated). With `ground_truth`
    (validation) the depth topic defaults to the recording layout's. With `motion` "odometry" every item
    carries the camera motion from the bags' pose topic (default: the recording layout's odometry), and only
    triplets with a pose on every frame are items; with "flow", the two-view motion of optical flow (no pose
    topic is read), without the flagged pairs' triplets when `config.loss.flow_fallback` is "skip"; with "sfm"
    likewise from structure from motion of each bag."""
    groups: dict = {}
    for source in sources:
        topics = ({"depth": DEPTH_GT_TOPIC} if ground_truth else {}) \
            | ({"pose": ODOM_GT_TOPIC} if motion == "odometry" else {}) | source.topics
        if motion in ("flow", "sfm"):
            topics.pop("pose", None)
        groups.setdefault(tuple(sorted(topics.items())), []).append(source.path)
    flow = motion in ("flow", "sfm")
    two_view = TwoViewSettings() if motion == "flow" else SfmSettings() if motion == "sfm" else None
    datasets = [BagTripletDataset(paths, frame_offsets=tuple(config.loss.frame_offsets), height=config.height,
                                  width=config.width, augment=augment, perturbation=perturbation,
                                  require_poses=motion == "odometry", two_view=two_view,
                                  require_motion=flow and config.loss.flow_fallback == "skip", jitter=config.jitter,
                                  fov_mask=None if config.fov_mask == "none" else config.fov_mask,
                                  fov_augment=config.fov_augment if augment else 0.0,
                                  progress=config.progress, **{f"{key}_topic": topic for key, topic in topics})
                for topics, paths in groups.items()]
    return datasets[0] if len(datasets) == 1 else ConcatDataset(datasets)


def dataset_K_normalised(dataset: Dataset):
    """The normalised intrinsics (3×3) of the first frame of the first bag: what the exported model records."""
    first = dataset.datasets[0] if isinstance(dataset, ConcatDataset) else dataset
    return first.K if first.K is not None else first.bags[0].K_normalised[0]


def motion_flags(dataset: Dataset) -> dict:
    """How many of the training pairs' two-view (or SfM) motions were usable (key "usable") and how many were
    flagged, by flag, over every bag of the dataset; empty without two-view motion."""
    parts = dataset.datasets if isinstance(dataset, ConcatDataset) else [dataset]
    total: dict = {}
    for part in parts:
        for flag, count in getattr(part, "two_view_flags", {}).items():
            key = "usable" if flag is None else str(flag)
            total[key] = total.get(key, 0) + int(count)
    return total
