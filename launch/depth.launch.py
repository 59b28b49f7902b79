"""depth_node beside an endoscope driver, as /endoscope/depth_node.

    ros2 launch monopcc_ros depth.launch.py image:=/endoscope/image_raw camera_info:=/endoscope/camera_info
    ros2 launch monopcc_ros depth.launch.py image:=/endoscope/image_raw image_transport:=compressed \
        model:=/path/to/model.pt params_file:=/path/to/my_depth_node.yaml

The parameters file's keys must match the node's name in its namespace: the shipped
config/depth_node.yaml uses `/**:`, which does (tests/test_ros_user.py starts the node the way this file
does, with that file, and checks that its values apply).
"""
from pathlib import Path

from ament_index_python.packages import get_package_share_directory
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.parameter_descriptions import ParameterValue

NODE_NAME = "depth_node"
NAMESPACE = "endoscope"


def generate_launch_description():
    default_params = str(Path(get_package_share_directory("monopcc_ros")) / "config" / "depth_node.yaml")
    arguments = [
        DeclareLaunchArgument("image", default_value="/camera/image_raw", description="the driver's image topic"),
        DeclareLaunchArgument("camera_info", default_value="/camera/camera_info", description="its CameraInfo topic"),
        DeclareLaunchArgument("image_transport", default_value="raw", description="raw | compressed"),
        DeclareLaunchArgument("model", default_value="", description="model file or official weights folder; "
                                                                      "empty = the bundled model"),
        DeclareLaunchArgument("params_file", default_value=default_params, description="depth_node parameters"),
        DeclareLaunchArgument("namespace", default_value=NAMESPACE, description="namespace of the outputs"),
        DeclareLaunchArgument("use_sim_time", default_value="false", description="follow /clock (a bag with --clock)"),
    ]
    node = Node(
        package="monopcc_ros",
        executable="depth_node",
        name=NODE_NAME,
        namespace=LaunchConfiguration("namespace"),
        output="screen",
        parameters=[LaunchConfiguration("params_file"),
                    {"model": ParameterValue(LaunchConfiguration("model"), value_type=str),
                     "image_transport": ParameterValue(LaunchConfiguration("image_transport"), value_type=str),
                     "use_sim_time": ParameterValue(LaunchConfiguration("use_sim_time"), value_type=bool)}],
        remappings=[("image", LaunchConfiguration("image")),
                    ("camera_info", LaunchConfiguration("camera_info"))],
    )
    return LaunchDescription([*arguments, node])
