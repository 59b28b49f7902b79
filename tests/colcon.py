"""Packages built as a ROS 2 user builds them: `colcon build` in a workspace whose src/ holds them."""
import shutil
import subprocess
import sys
from pathlib import Path

COPY_IGNORES = shutil.ignore_patterns(".venv", ".git", "out", "build", "install", "log", "runs", "*.egg-info",
                                      "__pycache__")


def colcon_build(workspace: Path, sources: dict[str, Path], *cmake_args: str) -> Path:
    """Copy each source folder to `workspace`/src/NAME and run a plain `colcon build` (no --symlink-install)
    there, with `cmake_args` for CMake packages; the install folder. Fails the test with colcon's output."""
    colcon = shutil.which("colcon") or str(Path(sys.executable).with_name("colcon"))
    for name, source in sources.items():
        shutil.copytree(source, workspace / "src" / name, ignore=COPY_IGNORES)
    command = [colcon, "build", "--base-paths", "src"] + (["--cmake-args", *cmake_args] if cmake_args else [])
    done = subprocess.run(command, cwd=workspace, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr
    return workspace / "install"
