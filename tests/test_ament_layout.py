"""The installed package is laid out as `ros2 run monopcc_ros <name>` expects (run `make install` first)."""
import os
import subprocess

import pytest
from ament_index_python.packages import get_package_prefix, get_package_share_directory


@pytest.mark.parametrize("name, option", [("depth_node", "--ros-args"), ("bag_play", "--start-offset"),
                                          ("bag_record", "--storage")])
def test_executable_is_installed_and_answers_help(name, option):
    executable = os.path.join(get_package_prefix("monopcc_ros"), "lib", "monopcc_ros", name)
    assert os.access(executable, os.X_OK), f"{executable} is missing or not executable (run `make install`)"
    result = subprocess.run([executable, "--help"], capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, result.stderr
    assert option in result.stdout


def test_share_holds_launch_config_and_package_xml():
    share = get_package_share_directory("monopcc_ros")
    for relative in ("package.xml", "launch/depth.launch.py", "config/depth_node.yaml",
                     "config/depth_node_startup.yaml", "config/depth.rviz"):
        assert os.path.isfile(os.path.join(share, relative)), f"{relative} not installed under {share}"
