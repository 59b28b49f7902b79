"""The dataset description of monopcc-train: a YAML of train/val bags and topics, checked key by key."""
import argparse
import dataclasses

import pytest
import torch
from torch.utils.data import ConcatDataset

from monopcc.data.bag import COMPRESSED_IMAGE_TOPIC
from monopcc.data.spec import DataSpec, build_dataset, dataset_K_normalised
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.training.config import TrainConfig
from training.train import build_parser


@pytest.fixture(scope="module")
def bags(tmp_path_factory):
    folder = tmp_path_factory.mktemp("bags")
    config = SyntheticConfig(width=64, height=64, frames=5, seed=2)
    return folder, [write_synthetic_bag(folder / name, config, compressed=name == "b") for name in ("a", "b")]


def test_yaml_lists_bags_relative_to_itself_with_per_bag_topics(bags):
    folder, (a, b) = bags
    path = folder / "data.yaml"
    path.write_text(f"topics: {{camera_info: /endoscope/camera_info}}\naugment: false\n"
                    f"train: [a, {{bag: b, topics: {{image: {COMPRESSED_IMAGE_TOPIC}}}}}]\nval: [a]\n")
    spec = DataSpec.from_yaml(path)
    assert [s.path for s in spec.train] == [str(a), str(b)] and spec.augment is False
    assert spec.train[1].topics == {"camera_info": "/endoscope/camera_info", "image": COMPRESSED_IMAGE_TOPIC}
    assert DataSpec.from_json(spec.to_json()) == spec
    config = TrainConfig(height=64, width=64)
    train_set = build_dataset(spec.train, config, augment=False)
    assert isinstance(train_set, ConcatDataset) and len(train_set) == 2 * 3  # triplets never straddle bags
    val = build_dataset(spec.val, config, augment=False, ground_truth=True)
    assert val[0]["depth_gt"].shape == (1, 64, 64)
    assert dataset_K_normalised(train_set)[0][0] == pytest.approx(0.82)


@pytest.mark.parametrize("text, message", [
    ("train: [a]\nepochs: 3\n", "unknown key"),
    ("train: [a]\ntopics: {imgae: /x}\n", "unknown topic key"),
    ("val: [a]\n", "no training bags"),
    ("train: [{path: a}]\n", "each train entry"),
])
def test_yaml_mistakes_are_refused_by_name(bags, text, message):
    folder, _ = bags
    path = folder / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message):
        DataSpec.from_yaml(path)


def test_command_line_bags_and_every_training_setting_as_a_flag(bags):
    _, (a, b) = bags
    args = build_parser().parse_args([str(a), "--val", str(b), "--image-topic", "/x", "--no-stm",
                                      "--batch-size", "3", "--frame-offsets", "-2", "2"])
    spec = DataSpec.from_args(args)
    assert spec.train[0].topics == {"image": "/x"} and [s.path for s in spec.val] == [str(b)]
    assert (args.stm, args.batch_size, args.frame_offsets, args.cycle) == (False, 3, [-2, 2], None)
    with pytest.raises(ValueError, match="no training bags"):
        DataSpec.from_args(argparse.Namespace(data=None, bags=[], val=[]))


def test_augment_and_perturbation_flags_apply_over_the_data_file(bags):
    folder, _ = bags
    path = folder / "perturbed.yaml"
    path.write_text("train: [a]\nperturbation: global\n")
    parser = build_parser()
    as_written = DataSpec.from_args(parser.parse_args(["--data", str(path)]))
    assert (as_written.augment, as_written.perturbation) == (True, "global")
    flagged = DataSpec.from_args(parser.parse_args(["--data", str(path), "--no-augment",
                                                    "--perturbation", "global+local"]))
    assert (flagged.augment, flagged.perturbation) == (False, "global+local")
    bare = DataSpec.from_args(parser.parse_args([str(folder / "a")]))
    assert (bare.augment, bare.perturbation) == (True, "none")


def with_renamed_odometry(bag, out):
    """A copy of `bag` at `out` whose odometry is on /robot/endoscope_pose instead."""
    from monopcc.data.bag import ODOM_GT_TOPIC, BagReader, BagWriter
    with BagReader(bag) as reader, BagWriter(out) as writer:
        for topic, _, msg in reader.messages(list(reader.topics)):
            writer.write("/robot/endoscope_pose" if topic == ODOM_GT_TOPIC else topic, msg)
    return out


def test_known_motion_reads_the_pose_topic_the_description_names(bags, tmp_path):
    """build_dataset(motion="odometry"): the recording layout's odometry by default, or the topic a bag's entry names."""
    from monopcc.data.bag import ODOM_GT_TOPIC, MissingTopicError
    folder, (a, _) = bags
    robot = with_renamed_odometry(a, tmp_path / "robot")
    (tmp_path / "data.yaml").write_text(f"train: [{a}, {{bag: {robot}, topics: {{pose: /robot/endoscope_pose}}}}]\n")
    spec = DataSpec.from_yaml(tmp_path / "data.yaml")
    both = build_dataset(spec.train, TrainConfig(height=64, width=64), augment=False, motion="odometry")
    assert torch.equal(both[0]["T_target_to_sources"], both[3]["T_target_to_sources"])
    assert torch.isfinite(both[0]["T_target_to_sources"]).all()
    with pytest.raises(MissingTopicError, match=f"{robot} has no topic '{ODOM_GT_TOPIC}'"):
        build_dataset([spec.train[0], dataclasses.replace(spec.train[1], topics={})], TrainConfig(height=64, width=64),
                      augment=False, motion="odometry")


def test_topic_flags_apply_over_the_data_file(bags, tmp_path):
    """`--data FILE --pose-topic T` trains with T (it was silently ignored): over the file's defaults and over a
    bag's own entry alike, for training and validation bags."""
    from monopcc.data.bag import ODOM_GT_TOPIC, MissingTopicError
    _, (a, _) = bags
    robot = with_renamed_odometry(a, tmp_path / "robot")
    path = tmp_path / "data.yaml"
    path.write_text(f"topics: {{image: /nowhere}}\ntrain: [{{bag: {robot}, topics: {{pose: {ODOM_GT_TOPIC}}}}}]\n"
                    f"val: [{robot}]\n")
    parser = build_parser()
    as_written = DataSpec.from_args(parser.parse_args(["--data", str(path)]))
    assert as_written.train[0].topics == {"image": "/nowhere", "pose": ODOM_GT_TOPIC}
    flagged = DataSpec.from_args(parser.parse_args(["--data", str(path), "--pose-topic", "/robot/endoscope_pose",
                                                    "--image-topic", "/endoscope/image_raw"]))
    assert flagged.train[0].topics == {"image": "/endoscope/image_raw", "pose": "/robot/endoscope_pose"}
    assert flagged.val[0].topics == {"image": "/endoscope/image_raw", "pose": "/robot/endoscope_pose"}
    config = TrainConfig(height=64, width=64)
    moved = build_dataset(flagged.train, config, augment=False, motion="odometry")
    assert torch.isfinite(moved[0]["T_target_to_sources"]).all()
    with pytest.raises(MissingTopicError):
        build_dataset(as_written.train, config, augment=False, motion="odometry")
