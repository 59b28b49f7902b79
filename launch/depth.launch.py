"""depth_node beside an endoscope driver, as /endoscope/depth_node (its outputs /endoscope/depth/image_rect, …);
with rviz:=true, RViz2 beside it, which is checked for before anything starts.

    ros2 launch monopcc_ros depth.launch.py image:=/endoscope/image_raw camera_info:=/endoscope/camera_info
    ros2 launch monopcc_ros depth.launch.py image:=/endoscope/image_raw image_transport:=compressed \
        use_sim_time:=true rviz:=true          # with `ros2 run monopcc_ros bag_play BAG --clock`

The start-up parameters that are arguments here (model, image_transport, device, backend) override the
parameters file. `params_file` (default config/depth_node.yaml: the live parameters, which
`ros2 param load` also takes) may hold any parameter, the other start-up ones (input size, depth_unit)
included; its keys must match the node's name in its namespace, and the shipped files' `/**:` does
(tests/test_ros_user.py reads this file and starts the node the way it does).
"""
from pathlib import Path

from ament_index_python.packages import PackageNotFoundError, get_package_prefix, get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

NODE_NAME = "depth_node"
NAMESPACE = "endoscope"


def require_rviz(context):
    """With rviz:=true, RViz2 must be installed: one clear line and no process started, not a launch that fails
    half-way with depth_node already running."""
    if context.launch_configurations["rviz"].lower() not in ("true", "1"):
        return []
    try:
        executable = Path(get_package_prefix("rviz2")) / "lib" / "rviz2" / "rviz2"
    except PackageNotFoundError:
        executable = None
    if executable is None or not executable.is_file():
        raise RuntimeError("rviz:=true, but rviz2 is not installed (sudo apt install ros-jazzy-rviz2), "
                           "or leave out rviz:=true")
    return []


def generate_launch_description():
    config = Path(get_package_share_directory("monopcc_ros")) / "config"
    arguments = [
        DeclareLaunchArgument("image", default_value="/camera/image_raw", description="the driver's image topic"),
        DeclareLaunchArgument("camera_info", default_value="/camera/camera_info", description="its CameraInfo topic"),
        DeclareLaunchArgument("image_transport", default_value="raw", description="raw | compressed"),
        DeclareLaunchArgument("model", default_value="", description="model file or official weights folder; "
                                                                      "empty = the bundled model"),
        DeclareLaunchArgument("device", default_value="auto", description="auto | cpu | cuda | cuda:N"),
        DeclareLaunchArgument("backend", default_value="auto", description="inference backend (depth_node --help)"),
        DeclareLaunchArgument("params_file", default_value=str(config / "depth_node.yaml"),
                              description="depth_node parameters file"),
        DeclareLaunchArgument("namespace", default_value=NAMESPACE, description="namespace of the outputs"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (a bag with --clock)"),
        DeclareLaunchArgument("rviz", default_value="false", description="start RViz2 with config/depth.rviz"),
    ]
    use_sim_time = ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)
    node = Node(
        package="monopcc_ros",
        executable="depth_node",
        name=NODE_NAME,
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        parameters=[LaunchConfiguration("params_file"),
                    {"model": ParameterValue(LaunchConfiguration("model"), value_type=str),
                     "image_transport": ParameterValue(LaunchConfiguration("image_transport"), value_type=str),
                     "device": ParameterValue(LaunchConfiguration("device"), value_type=str),
                     "backend": ParameterValue(LaunchConfiguration("backend"), value_type=str),
                     "use_sim_time": use_sim_time}],
        remappings=[("image", LaunchConfiguration("image")),
                    ("camera_info", LaunchConfiguration("camera_info"))],
    )
    rviz = Node(
        package="rviz2",
        executable="rviz2",
        arguments=["-d", str(config / "depth.rviz")],
        parameters=[{"use_sim_time": use_sim_time}],
        condition=IfCondition(LaunchConfiguration("rviz")),
        output="screen",
    )
    return LaunchDescription([*arguments, OpaqueFunction(function=require_rviz), node, rviz])
