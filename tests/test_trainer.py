"""The training loop on a tiny real bag: schedule, optimizer groups, a short run, signals, exact resume."""
import dataclasses
import json
import os
import shlex
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from monopcc.data.bag import DEPTH_GT_TOPIC
from monopcc.data.dataset import BagTripletDataset
from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.inference.model_file import load_model
from monopcc.training.checkpoint import latest_checkpoint
from monopcc.inference.backends import cpu_supports_bf16
from monopcc.geometry import disp_to_depth
from monopcc.method.steps import LossConfig
from monopcc.training.trainer import (FOLLOWUP, WARMUP, Schedule, bf16_autocast_warning, build_nets,
                                      build_optimizer, learning_rates, train)
from monopcc.training.config import TrainConfig
from random_model import NARROW_NETS
from readme import readme_commands
from training.train import _config_from_args, build_parser, main as train_main

REPO = Path(__file__).resolve().parents[1]
H, W = 64, 64
TINY = dict(height=H, width=W, batch_size=2, log_every=1, epoch_steps=2, ema_every=1, validate_every=0, progress=False,
            validate_frames=4, **NARROW_NETS)


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    """8 frames at 64×64 (6 triplets: 3 batches of 2 per epoch)."""
    return write_synthetic_bag(tmp_path_factory.mktemp("bag") / "tiny",
                               SyntheticConfig(width=W, height=H, frames=8, seed=3, speed=0.05))


def _dataset(bag, **kwargs):
    return BagTripletDataset([bag], height=H, width=W, **kwargs)


def test_schedule_phases_and_learning_rates():
    config = TrainConfig(warmup_epochs=2, followup_epochs=1)
    schedule = Schedule.from_config(config, batches_per_epoch=5)
    assert (schedule.warmup_steps, schedule.followup_steps, schedule.total_steps) == (10, 5, 15)
    assert [schedule.phase(s) for s in (0, 9, 10, 14)] == [WARMUP, WARMUP, FOLLOWUP, FOLLOWUP]
    assert learning_rates(config, schedule, 0) == (1e-4, 5e-5, 5e-5)
    assert learning_rates(config, schedule, 5) == pytest.approx((0.9e-4, 0.9 * 5e-5, 0.9 * 5e-5))
    assert learning_rates(config, schedule, 10) == (5e-5, 5e-5, 5e-5)  # follow-up restarts at its own rate
    own_pose_rate = dataclasses.replace(config, lr_pose=3e-4)
    assert learning_rates(own_pose_rate, schedule, 5) == pytest.approx((0.9e-4, 0.9 * 5e-5, 0.9 * 3e-4))
    assert learning_rates(own_pose_rate, schedule, 10) == (5e-5, 5e-5, 5e-5)
    capped = Schedule.from_config(TrainConfig(warmup_steps=10, followup_steps=10, max_steps=12), 5)
    assert (capped.warmup_steps, capped.followup_steps) == (10, 2)
    cooled = dataclasses.replace(config, lr_cooldown_steps=4)  # the run's steps 11-14 scale by 4/4 … 1/4
    assert learning_rates(cooled, schedule, 10) == learning_rates(config, schedule, 10)
    assert [learning_rates(cooled, schedule, s)[0] / learning_rates(config, schedule, s)[0]
            for s in (11, 12, 13, 14)] == pytest.approx([1.0, 0.75, 0.5, 0.25])
    with pytest.raises(ValueError, match="lr_cooldown_steps"):
        TrainConfig(lr_cooldown_steps=-1)


def test_every_readme_training_command_gives_valid_settings(monkeypatch, capsys):
    """Each monopcc-train command of README.md and docs/, as a user pastes it, parses and resolves into valid
    settings: a renamed flag or a value outside its limits fails here."""
    monkeypatch.chdir(REPO)  # the commands name the repository's models/
    refused = []
    for line in readme_commands("monopcc-train "):
        try:
            _config_from_args(build_parser().parse_args(shlex.split(line, comments=True)[1:]))
        except (SystemExit, ValueError) as error:
            said = capsys.readouterr().err.strip().splitlines()
            refused.append(f"{line}\n  → {said[-1] if said else error}")
    assert not refused, "\n".join(refused)


def test_optimizer_groups_cover_every_trainable_parameter_once():
    nets = build_nets(TrainConfig())
    optimizer = build_optimizer(nets, TrainConfig(lr_pose=3e-4))
    encoder, decoder, pose = (group["params"] for group in optimizer.param_groups)
    assert {id(p) for p in encoder} == {id(p) for p in nets.depth.encoder.parameters() if p.requires_grad}
    assert {id(p) for p in pose} == {id(p) for p in nets.pose.parameters() if p.requires_grad}
    trainable = {id(p) for p in nets.parameters() if p.requires_grad}
    assert {id(p) for p in encoder} | {id(p) for p in decoder} | {id(p) for p in pose} == trainable
    assert len(encoder) + len(decoder) + len(pose) == len(trainable)
    assert [g["lr"] for g in optimizer.param_groups] == [1e-4, 5e-5, 3e-4]


def test_short_run_trains_both_phases_and_exports_a_loadable_model(tiny_bag, tmp_path):
    torch.set_num_threads(2)
    config = TrainConfig(warmup_steps=2, followup_steps=2, checkpoint_every=100, **(TINY | {"epoch_steps": 1}))
    val = _dataset(tiny_bag, depth_topic=DEPTH_GT_TOPIC)
    nets = build_nets(config)
    initial = {k: v.clone() for k, v in nets.state_dict().items()}
    result = train(config, _dataset(tiny_bag, augment=True), tmp_path, K_normalised=val.bags[0].K_normalised[0],
                   val_set=val, provenance={"command": "test"}, nets=nets)
    assert result.step == 4 and result.interrupted is None
    rows = [json.loads(line) for line in (tmp_path / "log.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r["phase"] in (WARMUP, FOLLOWUP)]
    assert [r["phase"] for r in steps] == [WARMUP, WARMUP, FOLLOWUP, FOLLOWUP]
    assert [r["lr_depth_encoder"] for r in steps] == pytest.approx([1e-4, 0.9e-4, 5e-5, 0.9 * 5e-5])
    assert all(r["frames_per_s"] > 0 and torch.isfinite(torch.tensor(r["loss"])) for r in steps)
    assert "pcp" in steps[-1] and "pcp" not in steps[0]
    final = [r for r in rows if r["phase"] == "final"][0]
    assert 0 < final["val_abs_rel"] < 1 and final["val_frames"] == 4
    trained = result.nets.state_dict()
    assert any(not torch.equal(initial[k], trained[k]) for k in initial if k.startswith("depth.encoder"))
    assert any(not torch.equal(initial[k], trained[k]) for k in initial if k.startswith("pose.decoder"))
    ema = result.ema.module.state_dict()
    assert any(not torch.equal(ema[k], trained[k]) for k in trained if trained[k].is_floating_point())

    model = load_model(result.model_path)
    assert (model.input_height, model.input_width) == (H, W)
    assert model.metric_scale == pytest.approx(final["val_median_ratio"])
    image = torch.rand(1, 3, H, W)
    with torch.no_grad():
        assert torch.equal(model.depth_net(image)[0], result.nets.depth.eval()(image)[0])
    config_json = json.loads((tmp_path / "config.json").read_text())
    assert config_json["resolved"]["world_size"] == 1 and config_json["train"]["batch_size"] == 2


@pytest.mark.parametrize("hold", [False, True])
def test_a_held_pose_net_keeps_its_weights_and_batch_norm_statistics_while_the_depth_trains(tiny_bag, tmp_path, hold):
    """--hold-pose-net over both phases, against the same run without it: the PoseNet's whole state (weights,
    running means and variances) comes out bit for bit as it went in, the DepthNet's does not."""
    torch.set_num_threads(2)
    config = TrainConfig(warmup_steps=2, followup_steps=1, checkpoint_every=100, hold_pose_net=hold,
                         **(TINY | {"epoch_steps": 1}))
    nets = build_nets(config)
    initial = {k: v.clone() for k, v in nets.state_dict().items()}
    val = _dataset(tiny_bag, depth_topic=DEPTH_GT_TOPIC)
    result = train(config, _dataset(tiny_bag, augment=True), tmp_path, K_normalised=val.bags[0].K_normalised[0],
                   nets=nets)
    trained = result.nets.state_dict()
    pose_moved = [k for k in initial if k.startswith("pose.") and not torch.equal(initial[k], trained[k])]
    assert bool(pose_moved) is not hold, pose_moved
    if not hold:
        assert any("running_mean" in k for k in pose_moved)  # batch norm moves the PoseNet's translations too
    assert any(not torch.equal(initial[k], trained[k]) for k in initial if k.startswith("depth.encoder"))
    assert result.nets.training and result.nets.depth.training and result.nets.pose.training is not hold
    exported = load_model(result.model_path).pose_net.state_dict()
    assert all(torch.equal(exported[k], initial["pose." + k]) for k in exported) is hold


def test_a_held_pose_net_must_come_from_a_model_file(tiny_bag, tmp_path, capsys):
    """--hold-pose-net without --init-from or --init-pose-from would hold a random PoseNet: refused before any work."""
    with pytest.raises(SystemExit):
        train_main([str(tiny_bag), "--run-dir", str(tmp_path / "run"), "--hold-pose-net", "--max-steps", "1"])
    assert "--hold-pose-net holds the PoseNet that --init-from or --init-pose-from gives" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


class _SignalOnItem(torch.utils.data.Dataset):
    """Fault injection: the real dataset, plus SIGTERM to this process when item number `n` is loaded."""

    def __init__(self, dataset, n):
        self.dataset, self.n, self.loaded = dataset, n, 0

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, index):
        self.loaded += 1
        if self.loaded == self.n:
            os.kill(os.getpid(), signal.SIGTERM)
        return self.dataset[index]


def test_sigterm_checkpoints_and_stops_then_resume_finishes(tiny_bag, tmp_path, capsys):
    from training.evaluate import main as evaluate_main
    config = TrainConfig(warmup_steps=3, followup_steps=0, checkpoint_every=100, **TINY)
    dataset = _dataset(tiny_bag)
    K = dataset.bags[0].K_normalised[0]
    result = train(config, _SignalOnItem(dataset, n=3), tmp_path, K_normalised=K)  # during the 2nd batch
    assert result.interrupted == "SIGTERM" and result.step == 2 and result.model_path is None
    assert latest_checkpoint(tmp_path).name == "step_00000002.pt"
    assert evaluate_main([str(tiny_bag), "--model", str(tmp_path), "--report", str(tmp_path / "eval")]) == 2
    assert f"has not finished: its model.pt is written at its last step; continue it with `monopcc-train " \
           f"--resume {tmp_path}`" in capsys.readouterr().err  # the unfinished run, said so; no traceback
    resumed = train(config, dataset, tmp_path, K_normalised=K, resume=True)
    assert resumed.step == 3 and resumed.model_path.is_file()


def _run(command):
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def test_release_recipe_from_the_command_line_is_printed_stored_and_refreshes_ema_on_validation(tiny_bag, tmp_path,
                                                                                                 capsys):
    from training import train as train_cli
    run = tmp_path / "release"
    argv = [str(tiny_bag), "--val", str(tiny_bag), "--run-dir", str(run), "--recipe", "release",
            "--source-reduction", "min", "--height", "64", "--width", "64", "--batch-size", "2",
            "--warmup-steps", "1", "--followup-steps", "2", "--epoch-steps", "2", "--validate-every", "1",
            "--validate-frames", "2", "--checkpoint-every", "100", "--no-progress", "--threads", "1"]
    assert train_cli.main(argv) == 0
    printed = capsys.readouterr().err
    assert "recipe release" in printed and "stm_amplitude_mix=0.5" in printed and "source_reduction=min" in printed
    stored = json.loads((run / "config.json").read_text())["train"]
    assert stored["recipe"] == "release" and stored["lr_followup"] == 2e-5 and stored["ema_refresh"] == "validation"
    assert stored["loss"]["stm_all_axes"] and stored["loss"]["source_reduction"] == "min"  # the flag wins
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    refreshes = [row["step"] for row in log if row["phase"] == "ema_refresh"]
    assert refreshes and refreshes[0] == 2  # the first follow-up validation always improves on none


def test_bf16_autocast_warns_exactly_on_cpus_that_emulate_bf16():
    """On this machine's CPU: a warning naming the missing instructions where bf16 is emulated, none where
    it is native; a GPU is never warned about."""
    warning = bf16_autocast_warning("cpu")
    assert (warning is None) == cpu_supports_bf16()
    if warning is not None:
        assert "avx512_bf16 or AMX" in warning and "--autocast-bf16" in warning
    assert bf16_autocast_warning("cuda") is None


@pytest.mark.parametrize("depth_net", ["lite", "efficientnet_lite0", "monovit"])
def test_initial_depth_sets_the_untrained_depth_net_s_prediction(depth_net):
    loss = LossConfig(min_depth=0.01, max_depth=100.0)
    default = build_nets(TrainConfig(depth_net=depth_net, loss=loss, height=64, width=64)).depth.eval()
    nets = build_nets(TrainConfig(depth_net=depth_net, loss=loss, height=64, width=64, initial_depth=0.2)).depth.eval()
    image = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        depths = [disp_to_depth(net(image)[0], 0.01, 100.0)[1].median().item() for net in (default, nets)]
    assert depths[0] < 0.03  # sigmoid 0.5: about 2 × min_depth
    assert depths[1] == pytest.approx(0.2, rel=0.1)


def test_initial_depth_outside_the_depth_range_is_refused():
    with pytest.raises(ValueError, match="initial_depth must lie between loss.min_depth"):
        TrainConfig(initial_depth=200.0)


def _source_model(path, bag, **settings):
    """A model file of width-8 lite nets (seeded) for `--init-from` tests; `settings` go to export_model."""
    from monopcc.inference.model_file import export_model
    from monopcc.networks import build_depth_net
    from monopcc.networks.pose import PoseNet
    torch.manual_seed(1)
    return export_model(path, build_depth_net("lite", width=8), PoseNet(width=8), depth_net_name="lite",
                        depth_net_kwargs={"width": 8}, pose_net_kwargs={"width": 8}, input_height=H, input_width=W,
                        K_normalised=_dataset(bag).bags[0].K_normalised[0],
                        **{"min_depth": 0.1, "max_depth": 100.0, **settings})


def test_a_fine_tune_keeps_the_source_file_s_depth_limits_and_odometry_scale_unless_given(tiny_bag, tmp_path):
    """`--init-from` a file of limits 0.02–30 at 0.05 m per unit: without the flags the run takes them (and, with
    --motion odometry, that scale), printing so; a flag given wins."""
    source = _source_model(tmp_path / "source.pt", tiny_bag, min_depth=0.02, max_depth=30.0, metric_scale=0.05)
    base = [sys.executable, "-m", "training.train", str(tiny_bag), "--threads", "1", "--height", str(H), "--width",
            str(W), "--depth-net", "lite", "--depth-net-kwargs", '{"width": 8}', "--pose-net-kwargs", '{"width": 8}',
            "--batch-size", "2", "--warmup-steps", "0", "--followup-steps", "0", "--no-progress", "--init-from",
            str(source)]
    done = subprocess.run(base + ["--run-dir", str(tmp_path / "kept"), "--motion", "odometry"], cwd=REPO,
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "min_depth 0.02, max_depth 30, odometry_scale 0.05 (the file's" in done.stderr
    assert "depth range 1 mm – 1.5 m (limits × odometry_scale)" in done.stderr
    loss = json.loads((tmp_path / "kept" / "config.json").read_text())["train"]["loss"]
    assert (loss["min_depth"], loss["max_depth"], loss["odometry_scale"]) == pytest.approx((0.02, 30.0, 0.05))
    assert "refitted" not in done.stdout
    _run(base + ["--run-dir", str(tmp_path / "given"), "--max-depth", "50"])
    loss = json.loads((tmp_path / "given" / "config.json").read_text())["train"]["loss"]
    assert (loss["min_depth"], loss["max_depth"]) == pytest.approx((0.02, 50.0))


def test_init_depth_from_takes_the_depth_net_alone(tiny_bag, tmp_path):
    """`--init-depth-from` over a 0-step run: the exported DepthNet is the source's, the PoseNet is not."""
    source = _source_model(tmp_path / "source.pt", tiny_bag)
    _run([sys.executable, "-m", "training.train", str(tiny_bag), "--run-dir", str(tmp_path / "run"), "--threads",
          "1", "--height", str(H), "--width", str(W), "--depth-net", "lite", "--depth-net-kwargs", '{"width": 8}',
          "--pose-net-kwargs", '{"width": 8}', "--batch-size", "2", "--warmup-steps", "0", "--followup-steps", "0",
          "--no-progress", "--init-depth-from", str(source)])
    stored, trained = (torch.load(p, weights_only=True) for p in (source, tmp_path / "run" / "model.pt"))
    assert all(torch.equal(v, stored["depth_state_dict"][k]) for k, v in trained["depth_state_dict"].items())
    assert not all(torch.equal(v, stored["pose_state_dict"][k]) for k, v in trained["pose_state_dict"].items())


def test_a_depth_net_from_a_file_of_other_depth_limits_is_refitted_to_the_run_s(tiny_bag, tmp_path):
    """`--init-depth-from` a file stating 0.1–100 m with `--min-depth 0.01 --max-depth 20` (model units, the
    source's): the refit is printed and the exported DepthNet gives the source's depths under the new limits,
    where the source's weights unchanged would give other depths."""
    source = _source_model(tmp_path / "source.pt", tiny_bag)
    out = _run([sys.executable, "-m", "training.train", str(tiny_bag), "--run-dir", str(tmp_path / "run"),
                "--threads", "1", "--height", str(H), "--width", str(W), "--depth-net", "lite", "--depth-net-kwargs",
                '{"width": 8}', "--pose-net-kwargs", '{"width": 8}', "--batch-size", "2", "--warmup-steps", "0",
                "--followup-steps", "0", "--no-progress", "--init-depth-from", str(source), "--min-depth", "0.01",
                "--max-depth", "20"])
    assert "DepthNet refitted from its file's depth range 0.1–100 m to this run's 0.01–20 m" in out
    before, after = load_model(source), load_model(tmp_path / "run" / "model.pt")
    assert after.depth_range_m == pytest.approx((0.01, 20.0))
    image = _dataset(tiny_bag)[3]["frames"][:1]
    with torch.no_grad():
        wanted = disp_to_depth(before.depth_net(image)[0], 0.1, 100.0)[1]
        refitted = disp_to_depth(after.depth_net(image)[0], 0.01, 20.0)[1]
        unchanged = disp_to_depth(before.depth_net(image)[0], 0.01, 20.0)[1]
    assert (refitted / wanted).log().abs().median() < 0.05 < (unchanged / wanted).log().abs().median()


def test_training_with_the_bags_odometry_as_the_motion(tiny_bag, tmp_path):
    """`--motion odometry` through the real CLI: the regression term is logged in both phases, the exported
    metric scale is the odometry's; bags without the pose topic are refused, naming the problem."""
    from monopcc.data.bag import CAMERA_INFO_TOPIC, IMAGE_TOPIC, ODOM_GT_TOPIC, BagReader, BagWriter
    base = [sys.executable, "-m", "training.train", "--threads", "1", "--height", str(H), "--width", str(W),
            "--depth-net", "lite", "--depth-net-kwargs", '{"width": 8}', "--pose-net-kwargs", '{"width": 8}',
            "--batch-size", "2", "--warmup-steps", "2", "--no-progress", "--motion", "odometry",
            "--odometry-scale", "0.05"]
    _run(base + [str(tiny_bag), "--val", str(tiny_bag), "--followup-steps", "1", "--log-every", "1",
                 "--run-dir", str(tmp_path / "run")])
    rows = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r["phase"] in (WARMUP, FOLLOWUP)]
    assert [r["phase"] for r in steps] == [WARMUP, WARMUP, FOLLOWUP] and all(r["pose"] > 0 for r in steps)
    final = [r for r in rows if r["phase"] == "final"][0]
    assert load_model(tmp_path / "run" / "model.pt").metric_scale == 0.05 != pytest.approx(final["val_median_ratio"])

    unposed = tmp_path / "unposed"
    with BagReader(tiny_bag) as reader, BagWriter(unposed) as writer:
        for topic, _, msg in reader.messages([IMAGE_TOPIC, CAMERA_INFO_TOPIC]):
            writer.write(topic, msg)
    missing = subprocess.run(base + [str(unposed), "--followup-steps", "0", "--run-dir", str(tmp_path / "missing")],
                             cwd=REPO, capture_output=True, text=True, timeout=120)
    assert missing.returncode == 2 and "Traceback" not in missing.stderr
    assert f"bag {unposed} has no topic '{ODOM_GT_TOPIC}'" in missing.stderr


def test_resume_keeps_the_run_s_threads_unless_told(tiny_bag, tmp_path):
    """config.json records the threads a run used; `--resume` takes them again (not the process default, here
    OMP_NUM_THREADS=2), and `--threads` beside it wins."""
    run = tmp_path / "run"
    env = {**os.environ, "OMP_NUM_THREADS": "2"}

    def train_cli(*argv):
        done = subprocess.run([sys.executable, "-m", "training.train", *argv], cwd=REPO, capture_output=True,
                              text=True, timeout=300, env=env)
        assert done.returncode == 0, done.stderr[-3000:]
        return json.loads((run / "config.json").read_text())["resolved"]["threads"]

    common = ["--height", str(H), "--width", str(W), "--depth-net", "lite", "--depth-net-kwargs", '{"width": 8}',
              "--pose-net-kwargs", '{"width": 8}', "--batch-size", "2", "--followup-steps", "0", "--no-progress"]
    assert train_cli(str(tiny_bag), "--run-dir", str(run), "--threads", "1", "--warmup-steps", "1", *common) == 1
    assert train_cli("--resume", str(run), "--override", "--warmup-steps", "2") == 1
    assert train_cli("--resume", str(run), "--override", "--warmup-steps", "3", "--threads", "2") == 2
