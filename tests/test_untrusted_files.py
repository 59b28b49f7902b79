"""Files users hand us: training checkpoints, official weight files, bags and configuration.

Each damaged or hostile file is refused with an error naming the file (or the setting) and the problem,
or, for a damaged message inside a good bag, skipped, counted and named in a warning. No code in a file
ever runs: the pickles here would create a marker file if they were unpickled.
(Exported model files have the same cases in test_model_file.py.)
"""
import dataclasses
import os
import pickle
import warnings
from pathlib import Path

import numpy as np
import pytest
import rclpy
import torch
import yaml
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter
from rosbags.rosbag2 import Writer

from monopcc.training.checkpoint import (CheckpointError, capture_rng_state, check_run_dir, latest_checkpoint, load_checkpoint,
                                         save_checkpoint)
from monopcc.data.bag import (CAMERA_INFO_TOPIC, IMAGE_TOPIC, TYPESTORE, BagError, RecordingWriter,
                              camera_info_msg, image_msg)
from monopcc.data.dataset import BagTripletDataset
from monopcc.inference.model_file import ModelFileError, resolve_model
from monopcc.networks import PoseNet
from monopcc.networks.official import OfficialWeightsError, read_checkpoint, to_model_state
from monopcc.training.trainer import build_nets, build_optimizer, train
from monopcc.training.config import TrainConfig
from monopcc_ros.depth_node import DepthNode
from training import train as train_cli
from random_model import random_model_file

H = W = 64
K_PIXELS = np.array([[52.0, 0, 32], [0, 65, 32], [0, 0, 1]])
TINY = dict(height=H, width=W, batch_size=2, epoch_steps=2, progress=False)
T0, PERIOD = 10**18, 33_000_000


class CodeCarrier:
    """Unpickling this runs `touch marker`."""

    marker: Path

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _hostile_file(path: Path, marker: Path, entries: dict, protocol: int = pickle.HIGHEST_PROTOCOL) -> Path:
    CodeCarrier.marker = marker
    torch.save({**entries, "payload": CodeCarrier()}, path, pickle_protocol=protocol)
    return path


def _write_frames(path: Path, n: int, storage: str = "mcap") -> Path:
    rng = np.random.default_rng(0)
    with RecordingWriter(path, storage=storage) as writer:
        for i in range(n):
            writer.write_frame(T0 + i * PERIOD, rng.integers(0, 256, (H, W, 3), dtype=np.uint8), K_PIXELS)
    return path


# ------------------------------------------------------------------------------------ training checkpoints
@pytest.fixture(scope="module")
def checkpoint_state():
    torch.manual_seed(0)
    config = TrainConfig(**TINY)
    nets = build_nets(config)
    return config, {"step": 3, "config": config.to_json(), "nets": nets.state_dict(),
                    "optimizer": build_optimizer(nets, config).state_dict(), "ema": None, "rng": capture_rng_state()}


@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory):
    return BagTripletDataset(_write_frames(tmp_path_factory.mktemp("bag") / "tiny", 6), height=H, width=W)


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.5, 0.999])
def test_truncated_checkpoint_is_refused_naming_it(checkpoint_state, tmp_path, fraction):
    path = save_checkpoint(tmp_path, 3, checkpoint_state[1])
    path.write_bytes(path.read_bytes()[: int(fraction * path.stat().st_size)])
    with pytest.raises(CheckpointError, match="not a readable checkpoint") as error:
        load_checkpoint(path)
    assert str(path) in str(error.value)


def test_checkpoint_carrying_code_is_refused_and_the_code_never_runs(tmp_path):
    marker = tmp_path / "code-ran"
    path = _hostile_file(tmp_path / "step_00000001.pt", marker, {"step": 1})
    with pytest.raises(CheckpointError, match="not a readable checkpoint") as error:
        load_checkpoint(path)
    assert str(path) in str(error.value)
    assert not marker.exists()
    # the payload is real: unpickling it without weights_only would have run it
    torch.load(path, weights_only=False)
    assert marker.exists()


def _resume_error(state, tmp_path, config, train_set) -> str:
    run_dir = tmp_path / "run"
    path = save_checkpoint(run_dir, state["step"], state)
    with pytest.raises(CheckpointError) as error:
        train(config, train_set, run_dir, K_normalised=np.eye(3), resume=True)
    assert str(path) in str(error.value)
    return str(error.value)


def test_resume_refuses_a_checkpoint_with_wrong_keys(checkpoint_state, tmp_path, tiny_set):
    config, state = checkpoint_state
    without_optimizer = {k: v for k, v in state.items() if k != "optimizer"}
    assert "missing 'optimizer'" in _resume_error(without_optimizer, tmp_path / "a", config, tiny_set)
    renamed = dict(state, nets={("x" + k): v for k, v in state["nets"].items()})
    assert "does not fit" in _resume_error(renamed, tmp_path / "b", config, tiny_set)


def test_resume_refuses_a_checkpoint_with_wrong_shapes(checkpoint_state, tmp_path, tiny_set):
    config, state = checkpoint_state
    nets = dict(state["nets"])
    key = next(k for k in nets if k.endswith("conv1.weight"))
    nets[key] = torch.zeros(3, 3, 3, 3)
    message = _resume_error(dict(state, nets=nets), tmp_path, config, tiny_set)
    assert "does not fit" in message and key in message


def test_resume_refuses_changed_settings_naming_them_unless_overridden(checkpoint_state, tmp_path, tiny_set):
    config, state = checkpoint_state
    changed = dataclasses.replace(config, lr_followup=1e-3, loss=dataclasses.replace(config.loss, stm=False))
    message = _resume_error(state, tmp_path / "a", changed, tiny_set)
    assert "lr_followup (checkpoint 5e-05, given 0.001)" in message and "loss.stm" in message
    run_dir = tmp_path / "b" / "run"
    save_checkpoint(run_dir, state["step"], state)
    result = train(dataclasses.replace(changed, warmup_steps=3, followup_steps=1, epoch_steps=1), tiny_set, run_dir,
                   K_normalised=np.eye(3), resume=True, override=True)
    assert result.step == 4
    assert load_checkpoint(latest_checkpoint(run_dir))["config"]["lr_followup"] == 1e-3


def test_checkpoint_with_nan_weights_is_refused_naming_the_tensor(checkpoint_state, tmp_path):
    state = dict(checkpoint_state[1], nets=dict(checkpoint_state[1]["nets"]))
    key = next(k for k, v in state["nets"].items() if v.is_floating_point())
    state["nets"][key] = state["nets"][key].clone().fill_(float("nan"))
    path = save_checkpoint(tmp_path, 3, state)
    with pytest.raises(CheckpointError, match=f"nets.{key} holds NaN") as error:
        load_checkpoint(path)
    assert str(path) in str(error.value)


# ------------------------------------------------------------------------------------ official weight files
@pytest.fixture(scope="module")
def pose_decoder_state():
    return PoseNet().decoder.state_dict()


def test_truncated_official_file_is_refused_naming_it(pose_decoder_state, tmp_path):
    path = tmp_path / "pose.pth"
    torch.save(pose_decoder_state, path)
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 3])
    with pytest.raises(OfficialWeightsError, match=r"pose\.pth: not a readable torch checkpoint"):
        read_checkpoint(path)


def test_official_file_with_nan_weights_is_refused_naming_file_and_key(pose_decoder_state, tmp_path):
    decoder = PoseNet().decoder
    official = dict(pose_decoder_state)
    key = next(k for k, v in official.items() if v.is_floating_point())
    official[key] = official[key].clone()
    official[key].view(-1)[0] = float("inf")
    with pytest.raises(OfficialWeightsError, match=rf"pose\.pth: {key} holds NaN or infinite values"):
        to_model_state(official, decoder, tmp_path / "pose.pth")


@pytest.mark.parametrize("protocol, message", [
    (2, r"pose\.pth: not a readable torch checkpoint: refused, it needs arbitrary unpickling \(posix\.system\)"),  # torch.save's default
    (pickle.HIGHEST_PROTOCOL, r"pose\.pth: not a readable torch checkpoint"),
])
def test_official_file_carrying_code_never_runs_it(pose_decoder_state, tmp_path, protocol, message):
    marker = tmp_path / "code-ran"
    path = _hostile_file(tmp_path / "pose.pth", marker, dict(pose_decoder_state), protocol)
    with pytest.raises(OfficialWeightsError, match=message):
        read_checkpoint(path)
    assert not marker.exists()


# ---------------------------------------------------------------------------- files that are no torch files
NOT_TORCH_FILES = {"notes.txt": b"some notes\nline two\n",  # torch.load: IndexError: pop from empty list
                   "README.md": "# a heading\n\nProse – with UTF-8.\n".encode(),  # torch.load: its weights_only text
                   "model.pt": bytes(range(256)) * 4}


@pytest.mark.parametrize("name", sorted(NOT_TORCH_FILES))
@pytest.mark.parametrize("load, error, kind", [
    (load_checkpoint, CheckpointError, "checkpoint"),
    (read_checkpoint, OfficialWeightsError, "torch checkpoint"),
    (resolve_model, ModelFileError, "model file"),
])
def test_a_file_that_is_no_torch_file_is_named_in_one_sentence(tmp_path, name, load, error, kind):
    path = tmp_path / name
    path.write_bytes(NOT_TORCH_FILES[name])
    with pytest.raises(error) as raised:
        load(path)
    holds = "it is text" if name != "model.pt" else "it is neither a zip archive nor a pickle"
    assert str(raised.value).startswith(f"{path}: not a readable {kind}: {holds}"), raised.value
    assert str(raised.value).endswith("not a file written by torch.save") and "weights_only" not in str(raised.value)


def test_installed_node_given_a_text_file_as_model_exits_naming_it(ros_domain, tmp_path):
    """`ros2 run monopcc_ros depth_node --ros-args -p model:=notes.txt`: one FATAL line about the file."""
    import subprocess
    from monopcc_ros.demo import executable
    command = executable("depth_node")
    assert len(command) == 1, command  # the installed executable (make install)
    (tmp_path / "notes.txt").write_bytes(NOT_TORCH_FILES["README.md"])
    done = subprocess.run(command + ["--ros-args", "-p", "model:=notes.txt"], cwd=tmp_path, capture_output=True,
                          text=True, timeout=120)
    output = done.stdout + done.stderr
    assert done.returncode == 2, output
    assert "[FATAL]" in output and "notes.txt: not a readable model file: it is text, not a file written by " \
                                   "torch.save" in output, output
    assert "weights_only" not in output and "Traceback" not in output, output


# ---------------------------------------------------------------------------------------------------- bags
@pytest.mark.parametrize("storage, suffix", [("mcap", ".mcap"), ("sqlite3", ".db3")])
@pytest.mark.parametrize("keep", [0.0, 0.3, 0.9])
def test_truncated_bag_is_a_clear_error_naming_it(tmp_path, storage, suffix, keep):
    bag = _write_frames(tmp_path / "bag", 12, storage)
    data = bag / f"bag{suffix}"
    data.write_bytes(data.read_bytes()[: int(keep * data.stat().st_size)])
    with pytest.raises(BagError, match=str(bag)):
        dataset = BagTripletDataset(bag, height=H, width=W)
        for i in range(len(dataset)):
            dataset[i]


def test_empty_bag_is_a_clear_error_naming_it(tmp_path):
    bag = tmp_path / "empty"
    with RecordingWriter(bag):
        pass
    with pytest.raises((BagError, ValueError)) as error:
        BagTripletDataset(bag, height=H, width=W)
    assert str(bag) in str(error.value) and IMAGE_TOPIC in str(error.value)


def test_bag_whose_metadata_lists_topics_it_does_not_contain(tmp_path):
    bag = tmp_path / "bag"
    with RecordingWriter(bag) as writer:
        writer.write(CAMERA_INFO_TOPIC, camera_info_msg(K_PIXELS, W, H, T0))
    metadata = yaml.safe_load((bag / "metadata.yaml").read_text())
    info = metadata["rosbag2_bagfile_information"]
    entry = dict(info["topics_with_message_count"][0])
    entry["topic_metadata"] = dict(entry["topic_metadata"], name=IMAGE_TOPIC, type="sensor_msgs/msg/Image")
    entry["message_count"] = 500
    info["topics_with_message_count"].append(entry)
    (bag / "metadata.yaml").write_text(yaml.safe_dump(metadata))
    with pytest.raises((BagError, ValueError)) as error:
        BagTripletDataset(bag, height=H, width=W)
    assert str(bag) in str(error.value), error.value


def test_damaged_message_deep_in_a_bag_is_skipped_counted_and_named(tmp_path):
    """Frame 40 of 60 carries a message cut short after its header (as a crashed recorder leaves one)."""
    bag, damaged = tmp_path / "bag", 40
    rng = np.random.default_rng(1)
    with Writer(bag, version=9) as writer:
        images = writer.add_connection(IMAGE_TOPIC, "sensor_msgs/msg/Image", typestore=TYPESTORE)
        infos = writer.add_connection(CAMERA_INFO_TOPIC, "sensor_msgs/msg/CameraInfo", typestore=TYPESTORE)
        for i in range(60):
            stamp = T0 + i * PERIOD
            raw = TYPESTORE.serialize_cdr(image_msg(rng.integers(0, 256, (H, W, 3), dtype=np.uint8), stamp),
                                          "sensor_msgs/msg/Image")
            writer.write(images, stamp, bytes(raw[:64]) if i == damaged else raw)
            writer.write(infos, stamp, TYPESTORE.serialize_cdr(camera_info_msg(K_PIXELS, W, H, stamp),
                                                              "sensor_msgs/msg/CameraInfo"))
    dataset = BagTripletDataset(bag, height=H, width=W)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        items = [dataset[i] for i in range(len(dataset))]
    assert len(items) == len(dataset) == 58 and dataset.skipped == 1
    named = [str(w.message) for w in caught if str(T0 + damaged * PERIOD) in str(w.message)]
    assert named and str(bag) in named[0], [str(w.message) for w in caught]


# --------------------------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("flag, setting", [
    (["--batch-size", "0"], "batch_size"), (["--height", "100"], "height"), (["--ema-alpha", "1.5"], "ema_alpha"),
    (["--lr-rest=-1e-4"], "lr_rest"), (["--max-depth", "0.01"], "min_depth"),
    (["--frame-offsets", "0", "1"], "frame_offsets"), (["--checkpoint-every", "0"], "checkpoint_every"),
    (["--source-reduction", "max"], "source_reduction"), (["--ema-refresh", "sometimes"], "ema_refresh"),
    (["--pcp-features", "vgg"], "pcp_features"),
])
def test_training_settings_out_of_range_are_rejected_naming_them(tmp_path, capsys, flag, setting):
    with pytest.raises(SystemExit) as exit_:
        train_cli.main([str(tmp_path / "nobag"), "--run-dir", str(tmp_path / "run"), *flag])
    assert exit_.value.code == 2
    assert f"setting {setting} must be" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


def test_training_yaml_and_saved_settings_with_unknown_keys_are_rejected_naming_them(tmp_path, capsys):
    data = tmp_path / "data.yaml"
    data.write_text("train: [a]\nvalidation: [b]\n")
    with pytest.raises(SystemExit):
        train_cli.main(["--data", str(data), "--run-dir", str(tmp_path / "run")])
    assert "unknown key(s) validation" in capsys.readouterr().err
    data.write_text("train: [{bag: a, topics: {imgae: /x}}]\n")
    with pytest.raises(SystemExit):
        train_cli.main(["--data", str(data), "--run-dir", str(tmp_path / "run")])
    assert "unknown topic key(s) imgae" in capsys.readouterr().err
    run = tmp_path / "old_run"
    run.mkdir()
    (run / "config.json").write_text('{"train": {"batch_size": 2}, "data": {}}')
    save_checkpoint(run, 1, {"step": 1, "config": {"batch_size": 2, "learning_rate": 1}})
    with pytest.raises(SystemExit):
        train_cli.main(["--resume", str(run)])
    assert "unknown training settings: learning_rate" in capsys.readouterr().err


def test_unwritable_or_full_run_dir_is_reported_before_training(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    with pytest.raises(CheckpointError, match="not writable") as error:
        check_run_dir(blocker / "run", 1)
    assert str(blocker) in str(error.value)
    with pytest.raises(CheckpointError, match="MiB free on its disk"):
        check_run_dir(tmp_path / "run", 2**62)


@pytest.fixture
def node_model(tmp_path):
    return random_model_file(tmp_path / "m.pt", input_width=64, K_normalised=[[0.8, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])


@pytest.mark.parametrize("name, value, error, words", [
    ("max_deph", 5.0, ValueError, "unknown parameter(s) max_deph"),
    ("input_width", 4000, ParameterException, "input_width"),
    ("pose_scale", -2.0, ParameterException, "pose_scale"),
    ("summary_period", 1e9, ParameterException, "summary_period"),
    ("backend", "fastest", ValueError, "backend must be one of"),
])
def test_node_parameters_unknown_or_out_of_range_are_rejected_naming_them(ros_domain, node_model, name, value,
                                                                           error, words):
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        overrides = [Parameter("model", value=str(node_model)), Parameter("backend", value="fp32"),
                     Parameter(name, value=value)]
        with pytest.raises(error) as raised:
            DepthNode(context=context, parameter_overrides=overrides)
        assert words in str(raised.value)
    finally:
        rclpy.try_shutdown(context=context)
