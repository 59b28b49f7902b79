"""The repository is one ament_python package: `colcon build` and `pip install` both give `ros2 run` targets.

`ros2 run PKG EXE` asks the ament index for PKG's prefix and runs `<prefix>/lib/PKG/EXE`;
these tests do exactly that lookup instead of assuming paths.
"""
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory

from colcon import colcon_build
from monopcc.inference.backends import race_candidates
from readme import guides_text, readme_command

REPO = Path(__file__).resolve().parents[1]
ROS_EXECUTABLES = sorted(p.name for p in (REPO / "scripts").iterdir())


def run_help(executable: Path, env=None) -> str:
    assert executable.is_file() and os.access(executable, os.X_OK), f"{executable} is not an executable file"
    done = subprocess.run([str(executable), "--help"], capture_output=True, text=True, timeout=60, env=env)
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_package_manifest_declares_ament_python():
    manifest = (REPO / "package.xml").read_text()
    assert '<package format="3">' in manifest
    assert "<build_type>ament_python</build_type>" in manifest
    for dep in ("rclpy", "sensor_msgs", "nav_msgs", "geometry_msgs", "std_msgs"):
        assert f"<exec_depend>{dep}</exec_depend>" in manifest


@pytest.mark.parametrize("name", ROS_EXECUTABLES)
def test_pip_installed_executables_found_like_ros2_run(name):
    prefix = Path(get_package_prefix("monopcc_ros"))
    assert "usage" in run_help(prefix / "lib" / "monopcc_ros" / name).lower()


def test_pip_install_ships_launch_and_config():
    share = Path(get_package_share_directory("monopcc_ros"))
    assert (share / "package.xml").is_file()
    assert list((share / "launch").glob("*.launch.py"))
    assert (share / "config" / "depth_node.yaml").is_file()


@pytest.fixture(scope="module")
def colcon_workspace(tmp_path_factory) -> Path:
    """A workspace with this repository in src/, built by a plain `colcon build` (no --symlink-install)."""
    workspace = tmp_path_factory.mktemp("ws")
    colcon_build(workspace, {"monopcc_ros": REPO})
    return workspace


def workspace_env(workspace: Path) -> dict:
    """A shell environment like a user's: no AMENT_PREFIX_PATH or PYTHONPATH of ours (install/setup.bash
    sets them), this interpreter's bin/ on PATH for rclpy, and a `ros2` that does what `ros2 run` does: ask
    the ament index for the package's prefix and run `<prefix>/lib/<package>/<executable>`."""
    bin_dir = workspace / "bin"
    bin_dir.mkdir(exist_ok=True)
    ros2 = bin_dir / "ros2"
    ros2.write_text(f"#!{sys.executable}\n" + '''import os, sys
from ament_index_python.packages import get_package_prefix
if len(sys.argv) < 4 or sys.argv[1] != "run":
    sys.exit("this ros2 knows only: ros2 run PACKAGE EXECUTABLE [ARGS]")
package, name = sys.argv[2], sys.argv[3]
path = os.path.join(get_package_prefix(package), "lib", package, name)
os.execv(path, [path, *sys.argv[4:]])
''')
    ros2.chmod(0o755)
    env = {k: v for k, v in os.environ.items() if k not in ("AMENT_PREFIX_PATH", "PYTHONPATH", "COLCON_PREFIX_PATH")}
    env["PATH"] = os.pathsep.join([str(bin_dir), str(Path(sys.executable).parent), "/usr/bin", "/bin"])
    return env


def in_workspace(workspace: Path, command: str, log: Path, env: dict) -> subprocess.Popen:
    """`command` as typed after `source install/setup.bash` in the workspace's root."""
    return subprocess.Popen(["bash", "-c", f"source install/setup.bash && exec {command}"], cwd=workspace, env=env,
                            stdout=open(log, "w"), stderr=subprocess.STDOUT, start_new_session=True)


def test_colcon_build_workspace(colcon_workspace):
    install = colcon_workspace / "install"
    env = dict(os.environ, AMENT_PREFIX_PATH=f"{install / 'monopcc_ros'}")
    lookup = subprocess.run(
        [sys.executable, "-c", "from ament_index_python.packages import get_package_prefix as g; print(g('monopcc_ros'))"],
        capture_output=True, text=True, env=env, check=True,
    )
    prefix = Path(lookup.stdout.strip())
    assert prefix == install / "monopcc_ros"
    # colcon installs the Python packages under the workspace; the executables must import from there.
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env["PYTHONPATH"] = f"{site}{os.pathsep}{env.get('PYTHONPATH', '')}"
    env["PATH"] = f"{Path(sys.executable).parent}{os.pathsep}{env['PATH']}"
    for name in ROS_EXECUTABLES:
        assert "usage" in run_help(prefix / "lib" / "monopcc_ros" / name, env=env).lower()
    assert (prefix / "share" / "monopcc_ros" / "models").glob("*.pt")


def test_readme_ros2_run_pair_gives_depth_in_a_colcon_workspace(colcon_workspace, ros_domain, tmp_path):
    """The README's `ros2 run` lines for the node and the player, as written, in a colcon workspace: the
    node finds the bundled model in the workspace's share directory, depth arrives with the bag's stamps,
    the stamp age is a real figure under sim time, and both stop with status 0 on SIGINT."""
    import rclpy
    from rcl_interfaces.srv import GetParameters
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import Image
    node_line = readme_command("ros2 run monopcc_ros depth_node ")
    player_line = readme_command("ros2 run monopcc_ros bag_play ")
    env = workspace_env(colcon_workspace)
    context = rclpy.Context()
    rclpy.init(context=context)
    processes = {}
    listener = rclpy.create_node("listener", context=context)
    try:
        stamps = []
        listener.create_subscription(Image, "/depth/image_rect", lambda m: stamps.append(m.header.stamp.sec), 10)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(listener)
        processes["node"] = in_workspace(colcon_workspace, node_line, tmp_path / "node.log", env)
        processes["player"] = in_workspace(colcon_workspace, player_line, tmp_path / "player.log", env)
        deadline = time.monotonic() + 150
        while len(stamps) < 10 and time.monotonic() < deadline and all(p.poll() is None for p in processes.values()):
            executor.spin_once(timeout_sec=0.1)
        # what `ros2 param get /depth_node backend` and `… resolved_backend` answer
        parameters = {}
        get = listener.create_client(GetParameters, "/depth_node/get_parameters")
        if stamps and get.wait_for_service(timeout_sec=10.0):
            future = get.call_async(GetParameters.Request(names=["backend", "resolved_backend", "resolved_device"]))
            executor.spin_until_future_complete(future, timeout_sec=10.0)
            if future.done():
                parameters = dict(zip(("backend", "resolved_backend", "resolved_device"),
                                      (v.string_value for v in future.result().values)))
        for process in processes.values():
            if process.poll() is None:
                process.send_signal(signal.SIGINT)
        status = {name: process.wait(timeout=30) for name, process in processes.items()}
    finally:
        for process in processes.values():
            if process.poll() is None:
                process.kill()
        listener.destroy_node()
        rclpy.try_shutdown(context=context)
    node_log, player_log = (tmp_path / "node.log").read_text(), (tmp_path / "player.log").read_text()
    assert len(stamps) >= 10, f"{len(stamps)} depth messages\n--- node:\n{node_log[-3000:]}\n--- player:\n{player_log}"
    assert all(1_700_000_000 <= s < 1_700_000_100 for s in stamps)  # the bag's header stamps
    share = colcon_workspace / "install" / "monopcc_ros" / "share" / "monopcc_ros" / "models"
    assert f"using the bundled model {share}/" in node_log, node_log[-3000:]
    assert "Warning" not in node_log and "warn(" not in node_log, node_log[-3000:]  # nothing a ROS user cannot act on
    assert status == {"node": 0, "player": 0}, f"{status}\n--- node:\n{node_log[-3000:]}\n--- player:\n{player_log}"
    assert "[ERROR]" not in player_log and "Failed to publish" not in player_log, player_log
    assert parameters.get("backend") == "auto" and parameters.get("resolved_device") == "cpu", parameters
    assert parameters["resolved_backend"] in race_candidates("cpu") + ("fp32",)  # what `auto` chose
    assert f"backend {parameters['resolved_backend']} on cpu" in node_log
    assert f"auto chose {parameters['resolved_backend']} (" in node_log  # with the race's timings
    age = re.findall(r"stamp age ([^,;]+)", node_log)[-1]
    assert re.fullmatch(r"-?[\d.]+/-?[\d.]+ ms", age), age  # not "n/a": the node follows the bag's /clock


def test_training_tools_run_as_the_readme_says_under_colcon(colcon_workspace, tmp_path):
    command = re.search(r"`(ros2 run monopcc_ros monopcc-train --help)`", guides_text())
    assert command, "neither README.md nor docs/ says how to run the training tools in a colcon workspace"
    process = in_workspace(colcon_workspace, command.group(1), tmp_path / "train.log", workspace_env(colcon_workspace))
    assert process.wait(timeout=120) == 0, (tmp_path / "train.log").read_text()
    assert "usage: monopcc-train" in (tmp_path / "train.log").read_text()


def test_training_tools_are_on_path_after_pip_install():
    assert ("After `pip install .` (and in the `.venv` that `make` creates, once `source .venv/bin/activate`) the "
            "`monopcc-*` commands are on PATH" in guides_text())
    bin_dir = Path(sys.prefix) / "bin"
    scripts = re.findall(r'"(monopcc-[a-z-]+) = ', (REPO / "setup.py").read_text())
    assert {"monopcc-train", "monopcc-adapt", "monopcc-sfm"} <= set(scripts), scripts
    for script in scripts:  # every command setup.py declares, as the guides name them
        found = shutil.which(script, path=str(bin_dir))
        assert found, f"{script} is not in {bin_dir}"
        done = subprocess.run([found, "--help"], capture_output=True, text=True, timeout=120)
        assert done.returncode == 0 and f"usage: {script}" in done.stdout, done.stderr
