"""SIGKILL at many points of a short CPU training run, and run directories that cannot be written.

One run is killed five times at different points — inside a checkpoint write (the parent kills the moment
the checkpoint's temporary file appears), just after a checkpoint completed, between a step's log row and
its checkpoint, inside the last checkpoint write, and inside the model export — and resumed with
`--resume` after each kill. After every kill all complete checkpoints load and a resume continues from the
newest; at the end the weights, EMA copy and AdamW moments equal those of an uninterrupted run.
"""
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from monopcc.data.synthetic import SyntheticConfig, write_synthetic_bag
from monopcc.inference.model_file import read_model_file
from monopcc.training.checkpoint import checkpoint_path, latest_checkpoint, list_checkpoints, load_checkpoint

REPO = Path(__file__).resolve().parents[1]
H = W = 64
WARMUP_STEPS, FOLLOWUP_STEPS = 2, 3
TOTAL = WARMUP_STEPS + FOLLOWUP_STEPS


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    """8 frames at 64×64: 6 triplets, 3 batches of 2 per epoch (so the run crosses epochs mid-way)."""
    return write_synthetic_bag(tmp_path_factory.mktemp("bag") / "tiny",
                               SyntheticConfig(width=W, height=H, frames=8, seed=5, speed=0.05))


def _command(bag, run_dir):
    return [sys.executable, "-m", "training.train", str(bag), "--run-dir", str(run_dir), "--threads", "1",
            "--height", str(H), "--width", str(W), "--batch-size", "2", "--warmup-steps", str(WARMUP_STEPS),
            "--followup-steps", str(FOLLOWUP_STEPS), "--epoch-steps", "2", "--ema-every", "1",
            "--checkpoint-every", "1", "--keep-checkpoints", "2", "--log-every", "1", "--validate-every", "0",
            "--no-progress"]


def _resume_command(run_dir):
    return [sys.executable, "-m", "training.train", "--resume", str(run_dir), "--threads", "1"]


def _temporary(folder: Path, name: str) -> list[Path]:
    return list(folder.glob(f".{name}.*.tmp")) if folder.is_dir() else []


def _logged_steps(run_dir: Path) -> list[int]:
    path = run_dir / "log.jsonl"
    return [json.loads(line)["step"] for line in path.read_text().splitlines()] if path.is_file() else []


# name → (condition on the run dir that triggers the kill, whether it lands inside a file write)
KILL_POINTS = {
    "inside the write of checkpoint 2": (lambda run: _temporary(run / "checkpoints", checkpoint_path(run, 2).name), True),
    "just after checkpoint 3 completed": (lambda run: checkpoint_path(run, 3).is_file(), False),
    "between step 4's log row and its checkpoint": (lambda run: 4 in _logged_steps(run), False),
    "inside the write of the last checkpoint": (lambda run: _temporary(run / "checkpoints", checkpoint_path(run, TOTAL).name), True),
    "inside the model export": (lambda run: _temporary(run, "model.pt"), True),
}


def _run_until(command, run_dir: Path, condition) -> None:
    """Start `command` and SIGKILL it the moment `condition(run_dir)` holds (polled every millisecond)."""
    process = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 240
    while not condition(run_dir):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"the run ended before the kill point: {process.stderr.read().decode()[-2000:]}")
        time.sleep(0.001)
    process.send_signal(signal.SIGKILL)
    process.wait()
    process.stderr.close()
    assert process.returncode == -signal.SIGKILL


def test_sigkill_at_five_points_then_resume_equals_an_uninterrupted_run(tiny_bag, tmp_path):
    straight = tmp_path / "straight"  # the uninterrupted reference, run beside the killed one
    reference_run = subprocess.Popen(_command(tiny_bag, straight), cwd=REPO, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.PIPE, text=True)

    killed = tmp_path / "killed"
    command = _command(tiny_bag, killed)
    survived = []
    for name, (condition, inside_a_write) in KILL_POINTS.items():
        before = list_checkpoints(killed)
        _run_until(command, killed, condition)
        if inside_a_write:  # the kill landed inside the write: its temporary file is left behind
            assert _temporary(killed / "checkpoints", "step_*") or _temporary(killed, "model.pt"), name
        complete = list_checkpoints(killed)
        assert complete and complete[-1] >= (before[-1] if before else complete[-1]), name
        for path in complete:  # never half-written: every checkpoint under its final name loads whole
            assert load_checkpoint(path)["step"] == int(path.stem.split("_")[1]), (name, path)
        assert not (killed / "model.pt").exists(), name
        survived.append(name)
        command = _resume_command(killed)
    done = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    print(f"survived {len(survived)} kill points: {'; '.join(survived)}")
    assert len(survived) >= 5
    assert not _temporary(killed / "checkpoints", "step_*") and not _temporary(killed, "model.pt"), "stale temporary files"
    _, errors = reference_run.communicate(timeout=300)
    assert reference_run.returncode == 0, errors[-3000:]

    reference, resumed = (load_checkpoint(latest_checkpoint(run)) for run in (straight, killed))
    assert reference["step"] == resumed["step"] == TOTAL
    for key, value in reference["nets"].items():
        assert torch.equal(value, resumed["nets"][key]), key
    for key, value in reference["ema"]["module"].items():
        assert torch.equal(value, resumed["ema"]["module"][key]), key
    for index, state in reference["optimizer"]["state"].items():
        for moment in ("exp_avg", "exp_avg_sq"):
            assert torch.equal(state[moment], resumed["optimizer"]["state"][index][moment]), (index, moment)
    exported = [read_model_file(run / "model.pt") for run in (straight, killed)]
    for part in ("depth_state_dict", "pose_state_dict"):
        for key, value in exported[0][part].items():
            assert torch.equal(value, exported[1][part][key]), (part, key)


def test_unwritable_run_dir_is_reported_before_training_starts(tiny_bag, tmp_path):
    blocker = tmp_path / "not_a_directory"
    blocker.write_text("")
    run_dir = blocker / "run"
    done = subprocess.run(_command(tiny_bag, run_dir), cwd=REPO, capture_output=True, text=True, timeout=300)
    assert done.returncode == 2
    assert f"{run_dir / 'checkpoints'}: the run directory is not writable" in done.stderr, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
