"""depth_node as a ROS 2 user meets it, on real rclpy graphs on loopback: the node as the launch file starts
it, with its params file, in its namespace, beside RViz2's configuration; `ros2 param set` / `ros2 param
load` through the parameter services, the resolved backend, /diagnostics, sim time from a bag's /clock
under the README's launch line, the image_pipeline topic layout, the managed node through its lifecycle
services, and tests that need nothing outside the repository."""
import os
import shlex
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from ament_index_python.packages import get_package_share_directory
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from sensor_msgs.msg import Image

from monopcc.data.bag import CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC
from monopcc.inference.live import output_size
from monopcc_ros import conversions as cv
from monopcc_ros import diagnostics
from monopcc_ros.bag_play import BagPlayer
from monopcc_ros.depth_node import DepthNode, ManagedDepthNode
from launch_file import declared_arguments, launch
from readme import guides_text, readme_blocks, readme_commands
from ros_graph import rgb8_image, spinning_graph, wait_for
from random_model import random_model_file

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "synthetic_colon"
SHIPPED_PARAMS = REPO / "config" / "depth_node.yaml"  # the live parameters
LAUNCH_LINE = "ros2 launch monopcc_ros depth.launch.py"
# what `ros2 param load` accepts on Jazzy besides NODE FILE (ros2param's load verb); `/**` keys apply by default
PARAM_LOAD_OPTIONS = {"--no-use-wildcard", "--include-hidden-nodes", "--timeout", "--spin-time", "--no-daemon",
                      "-s", "--use-sim-time"}


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    # narrow networks: these tests are about the node, and such a model loads and warms up in a moment
    return random_model_file(tmp_path_factory.mktemp("model") / "random_lite16.pt", width=16)


def _overrides(model, **parameters):
    parameters = {"model": str(model), "backend": "fp32", "summary_period": 0.0, **parameters}
    return [Parameter(k, value=v) for k, v in parameters.items()]


def _call(client, request, timeout=20.0):
    assert client.wait_for_service(timeout_sec=timeout), f"no service {client.srv_name}"
    future = client.call_async(request)
    assert wait_for(future.done, timeout), f"{client.srv_name} did not answer"
    return future.result()


# ------------------------------------------------------------------------------------ a fresh clone (10)
def test_no_file_under_tests_refers_to_data_outside_the_repository():
    needles = [b"../" + b"shared", b"shared/" + b"reference"]
    offenders = [str(p.relative_to(REPO)) for p in (REPO / "tests").rglob("*")
                 if p.is_file() and "__pycache__" not in p.parts and any(n in p.read_bytes() for n in needles)]
    assert offenders == []
    assert (REPO / "tests" / "reference" / "official_monopcc").is_dir()


# ------------------------------------------------------------------------- the node under launch (3)
def _launched_depth_node(context, **arguments) -> DepthNode:
    """depth_node as `ros2 launch monopcc_ros depth.launch.py NAME:=VALUE …` starts it: name, namespace,
    remappings and params file as --ros-args, the launch file's parameter dict as overrides (rclpy's own
    handling of both; the dict wins, as launch_ros's later parameter entries do)."""
    (node,) = [n for n in launch(**arguments) if n.executable == "depth_node"]
    overrides = [Parameter(k, value=v) for k, v in node.overrides().items()]
    return DepthNode(context=context, cli_args=node.ros_args(), parameter_overrides=overrides)


def test_shipped_params_file_applies_in_the_launch_files_namespace(graph, model, tmp_path):
    """The launch file's params_file, edited, and its start-up arguments; the node's own service is private."""
    context, add = graph
    config = yaml.safe_load(SHIPPED_PARAMS.read_text())
    (key,) = config
    config[key]["ros__parameters"].update(summary_period=3.0, max_drop_share=0.25, output_width=48)
    params_file = tmp_path / "depth_node.yaml"
    params_file.write_text(yaml.safe_dump(config))
    node = add(_launched_depth_node(context, model=str(model), backend="fp32", params_file=str(params_file)))
    namespace = declared_arguments()["namespace"].default_value
    assert node.get_fully_qualified_name() == f"/{namespace}/depth_node"
    assert node.get_parameter("summary_period").value == 3.0
    assert node.get_parameter("max_drop_share").value == 0.25
    assert node.get_parameter("output_width").value == 48
    assert node.engine.backend == "fp32" and node.param("model") == str(model)
    assert node.depth_pub.topic_name == f"/{namespace}/depth/image_rect"
    services = dict(node.get_service_names_and_types_by_node("depth_node", f"/{namespace}"))
    assert services.get(f"/{namespace}/depth_node/reset_odom") == ["std_srvs/srv/Trigger"], sorted(services)


@pytest.fixture
def rviz2_installed(tmp_path, monkeypatch):
    """An install prefix that holds rviz2 as the ament index and `ros2 run` find it (its package marker and
    lib/rviz2/rviz2), first on AMENT_PREFIX_PATH."""
    marker = tmp_path / "share" / "ament_index" / "resource_index" / "packages" / "rviz2"
    marker.parent.mkdir(parents=True)
    marker.touch()
    executable = tmp_path / "lib" / "rviz2" / "rviz2"
    executable.parent.mkdir(parents=True)
    executable.write_text("#!/bin/sh\n")
    executable.chmod(0o755)
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path}:{os.environ['AMENT_PREFIX_PATH']}")


def test_rviz_true_without_rviz2_fails_before_any_node_starts():
    """Here rviz2 is not installed: the launch ends at its first action with one line that says what to do,
    and depth_node is never started (launch raises from the OpaqueFunction before it visits the nodes)."""
    started = []
    with pytest.raises(RuntimeError, match=r"^rviz:=true, but rviz2 is not installed \(sudo apt install ros-jazzy-rviz2\)"):
        started = launch(rviz="true")
    assert started == [] and [n.executable for n in launch()] == ["depth_node"]


def test_launch_file_takes_the_start_up_parameters_use_sim_time_and_params_file(rviz2_installed):
    declared = declared_arguments()
    assert {"params_file", "use_sim_time", "model", "image_transport", "device", "backend", "rviz"} <= set(declared)
    node, rviz = launch(use_sim_time="true", image_transport="compressed", device="cpu", backend="onnx", rviz="true")
    assert rviz.executable == "rviz2" and rviz.overrides() == {"use_sim_time": True}
    assert node.parameters[0] == str(Path(get_package_share_directory("monopcc_ros")) / "config" / "depth_node.yaml")
    assert node.overrides() == {"model": "", "image_transport": "compressed", "device": "cpu", "backend": "onnx",
                                "use_sim_time": True}
    (node,) = launch(params_file="/elsewhere.yaml")
    assert node.parameters[0] == "/elsewhere.yaml" and node.overrides()["use_sim_time"] is False


# ------------------------------------------------------------------------------------------- RViz2
RVIZ_MESSAGE_TYPES = {"rviz_default_plugins/Image": "sensor_msgs/msg/Image",
                      "rviz_default_plugins/PointCloud2": "sensor_msgs/msg/PointCloud2",
                      "rviz_default_plugins/Odometry": "nav_msgs/msg/Odometry"}


def test_rviz_config_shows_the_nodes_depth_points_and_odometry(graph, model, rviz2_installed):
    """rviz:=true starts RViz2 with the installed config/depth.rviz; every display's topic is one that the
    node, started by the same launch, advertises with the display's type, in the node's odom frame."""
    context, add = graph
    assert [n.executable for n in launch()] == ["depth_node"]
    nodes = {n.executable: n for n in launch(rviz="true", model=str(model), backend="fp32")}
    flag, config_path = nodes["rviz2"].arguments
    assert flag == "-d" and Path(config_path).parent == Path(get_package_share_directory("monopcc_ros")) / "config"
    config = yaml.safe_load(Path(config_path).read_text())["Visualization Manager"]
    shown = {d["Topic"]["Value"]: RVIZ_MESSAGE_TYPES[d["Class"]] for d in config["Displays"]
             if d["Class"] in RVIZ_MESSAGE_TYPES}
    assert sorted(shown.values()) == sorted(RVIZ_MESSAGE_TYPES.values())  # depth image, cloud, odometry
    node = add(_launched_depth_node(context, model=str(model), backend="fp32"))
    advertised = dict(node.get_publisher_names_and_types_by_node(node.get_name(), node.get_namespace()))
    assert {topic: advertised.get(topic, ["not advertised"])[0] for topic in shown} == shown
    assert node.depth_pub.topic_name in shown  # the depth image itself, not the colour preview
    assert config["Global Options"]["Fixed Frame"] == node.param("odom_frame")


# ------------------------------------------------------------------ ros2 param set / ros2 param load (4)
def test_every_live_parameter_set_one_at_a_time_and_loaded_from_a_file(graph, model):
    context, add = graph
    node = add(DepthNode(context=context, parameter_overrides=_overrides(model)))
    client = add(rclpy.create_node("ros2param", context=context))
    set_parameters = client.create_client(SetParameters, "/depth_node/set_parameters")
    images = client.create_publisher(Image, "/image", 10)
    depth = []
    client.create_subscription(Image, "/depth/image_rect", depth.append, 10)
    assert wait_for(lambda: images.get_subscription_count() and node.depth_pub.get_subscription_count(), 10.0)

    def param_set(name, value):  # what `ros2 param set /depth_node NAME VALUE` sends: one parameter
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return _call(set_parameters, request).results[0]

    def depth_size(stamp):
        images.publish(rgb8_image(stamp))
        assert wait_for(lambda: depth and depth[-1].header.stamp.sec == stamp, 10.0), node.summary()
        return depth[-1].width, depth[-1].height

    assert param_set("output_width", 32).successful
    assert depth_size(1) == (32, 24)  # the 64×48 image's aspect ratio
    assert param_set("output_height", 16).successful
    assert depth_size(2) == (32, 16)
    result = param_set("model", "/elsewhere.pt")
    assert not result.successful and "read-only" in result.reason

    # `ros2 param load /depth_node FILE`: the file's parameters in one request, which the node sets one at
    # a time in the file's order; the shipped live file, edited
    values = yaml.safe_load(SHIPPED_PARAMS.read_text())["/**"]["ros__parameters"]
    values.update(output_width=40, output_height=20, min_depth=0.5, max_depth=60.0, max_rate=200.0,
                  pose_scale=2.0, expected_rate=5.0, odom_frame="world", intrinsics=[0.8, 1.0, 0.5, 0.5])
    request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
    results = _call(set_parameters, request).results
    failed = {name: r.reason for name, r in zip(values, results) if not r.successful}
    assert failed == {}
    applied = {k: node.get_parameter(k).value for k in values}
    assert {k: list(v) if k == "intrinsics" else v for k, v in applied.items()} == values
    assert depth_size(3) == (40, 20)


def _param_load_lines() -> list[str]:
    """The `ros2 param load` command lines of README.md and docs/, and of the comments in config/."""
    comments = [line[line.index("ros2 param load"):] for path in sorted((REPO / "config").glob("*.yaml"))
                for line in path.read_text().splitlines() if line.startswith("#") and "ros2 param load" in line]
    return readme_commands("ros2 param load ") + comments


def test_readme_param_load_line_loads_the_shipped_file_into_the_readme_node(graph, model):
    """Every `ros2 param load` line is NODE FILE with options that Jazzy's ros2param knows; the README's,
    done as `ros2 param load` does it (rclpy's AsyncParameterClient.load_parameter_file, `/**` keys
    included), sets every parameter of the shipped file it names in the node that the README starts."""
    share = get_package_share_directory("monopcc_ros")
    for line in _param_load_lines():
        words = shlex.split(line.replace("$(ros2 pkg prefix --share monopcc_ros)", share), comments=True)
        options = [w for w in words[5:] if w.startswith("-")]
        assert len(words) >= 5 and words[3].startswith("/") and set(options) <= PARAM_LOAD_OPTIONS, line
    readme_load = shlex.split(readme_commands("ros2 param load /depth_node ")[0].replace(
        "$(ros2 pkg prefix --share monopcc_ros)", share), comments=True)
    params_file = Path(readme_load[4])
    assert params_file.is_file() and params_file.parent == Path(share) / "config", params_file

    context, add = graph
    readme_node = shlex.split(readme_commands("ros2 run monopcc_ros depth_node ")[0], comments=True)
    node = add(DepthNode(context=context, cli_args=readme_node[readme_node.index("--ros-args"):],
                         parameter_overrides=_overrides(model)))  # a small model: the file is the point
    assert node.param("image_transport") == "compressed" and node.engine is not None
    client = add(rclpy.create_node("ros2param", context=context))
    parameters = AsyncParameterClient(client, "/depth_node")
    assert parameters.wait_for_services(timeout_sec=20.0)
    future = parameters.load_parameter_file(str(params_file), use_wildcard=True)
    assert wait_for(future.done, 20.0)
    values = yaml.safe_load(params_file.read_text())["/**"]["ros__parameters"]
    failed = {name: r.reason for name, r in zip(values, future.result().results) if not r.successful}
    assert len(future.result().results) == len(values) and failed == {}


# ------------------------------------------------------------------------- resolved backend/device (5)
def test_resolved_backend_and_device_are_readable_parameters(graph, model):
    """(backend `auto` resolving to bf16 is checked on the bundled model in test_packaging's README test.)"""
    context, add = graph
    node = add(DepthNode(context=context, parameter_overrides=_overrides(model, backend="channels_last")))
    client = add(rclpy.create_node("ros2param", context=context))
    get = client.create_client(GetParameters, "/depth_node/get_parameters")
    response = _call(get, GetParameters.Request(names=["device", "resolved_backend", "resolved_device"]))
    device, resolved, resolved_device = [v.string_value for v in response.values]
    assert resolved == node.engine.backend == "channels_last"
    assert device == "auto" and resolved_device == str(node.engine.device) == "cpu"
    set_parameters = client.create_client(SetParameters, "/depth_node/set_parameters")
    request = SetParameters.Request(parameters=[Parameter("resolved_device", value="cuda").to_parameter_msg()])
    result = _call(set_parameters, request).results[0]
    assert not result.successful and "read-only" in result.reason


# -------------------------------------------------------------------------------------- /diagnostics
def _watch_diagnostics(client) -> list:
    """depth_node's statuses on /diagnostics, as they arrive."""
    statuses = []
    client.create_subscription(DiagnosticArray, "/diagnostics",
                               lambda m: statuses.extend(s for s in m.status if s.name == "/depth_node: depth"), 10)
    return statuses


def _next_status(statuses, condition, timeout=15.0, between=lambda: None):
    """The first status to arrive from now on that meets `condition`; `between()` runs while waiting."""
    seen = len(statuses)

    def found():
        between()
        return any(condition(s) for s in statuses[seen:])

    assert wait_for(found, timeout, poll=0.1), [(s.level, s.message) for s in statuses[-3:]]
    return next(s for s in statuses[seen:] if condition(s))


def test_diagnostics_levels_and_values_on_a_real_graph(graph, model):
    context, add = graph
    node = add(DepthNode(context=context, parameter_overrides=_overrides(
        model, diagnostics_period=0.2, expected_rate=200.0)))
    client = add(rclpy.create_node("monitor", context=context))
    statuses = _watch_diagnostics(client)
    images = client.create_publisher(Image, "/image", 10)

    def next_status(condition):
        return _next_status(statuses, condition)

    status = next_status(lambda s: True)
    assert status.level == DiagnosticStatus.ERROR and "no frames received" in status.message
    assert wait_for(lambda: images.get_subscription_count() > 0, 10.0)
    for second in range(1, 11):
        images.publish(rgb8_image(second))
        time.sleep(0.05)
    status = next_status(lambda s: s.level == DiagnosticStatus.WARN)
    assert "below expected_rate 200 Hz" in status.message
    values = diagnostics.status_values(status)
    assert values["backend"] == "fp32" and values["device"] == "cpu" and values["model"] == str(model)
    assert values["backend race"] == "none (backend named)"
    assert values["network input"] == "96×64" and values["input size"] == "64×48" and values["output size"] == "64×48"
    assert int(values["frames in"]) >= 1 and float(values["receive→publish p95 (ms)"]) > 0
    node.set_parameters([Parameter("expected_rate", value=0.0)])
    images.publish(rgb8_image(11))
    status = next_status(lambda s: s.level == DiagnosticStatus.OK)
    assert status.message.startswith("publishing at")


def test_contradicting_depth_limits_are_a_warning_on_diagnostics_until_fixed(graph, model):
    """`ros2 param set` accepts min_depth 5.0 beside max_depth 2.0 (one at a time, order never matters); the
    limits are then not applied, and /diagnostics says so as WARN, naming both values, until they agree."""
    context, add = graph
    add(DepthNode(context=context, parameter_overrides=_overrides(model, diagnostics_period=0.2,
                                                                 max_drop_share=1.0)))  # drops: no warning
    client = add(rclpy.create_node("ros2param", context=context))
    set_parameters = client.create_client(SetParameters, "/depth_node/set_parameters")
    statuses = _watch_diagnostics(client)
    images = client.create_publisher(Image, "/image", 10)
    stamps = iter(range(1, 10_000))

    def param_set(name, value):
        request = SetParameters.Request(parameters=[Parameter(name, value=value).to_parameter_msg()])
        return _call(set_parameters, request).results[0].successful

    def next_status(condition):  # frames keep coming, so that the level is about the limits
        return _next_status(statuses, condition, between=lambda: images.publish(rgb8_image(next(stamps))))

    assert next_status(lambda s: s.level == DiagnosticStatus.OK)
    assert param_set("max_depth", 2.0) and param_set("min_depth", 5.0)
    status = next_status(lambda s: s.level != DiagnosticStatus.OK)
    assert status.level == DiagnosticStatus.WARN, status.message
    assert next_status(lambda s: True).message == status.message  # until fixed
    assert "min_depth (5.0) must be below max_depth (2.0)" in status.message and "not applied" in status.message
    assert param_set("max_depth", 8.0)
    status = next_status(lambda s: "min_depth" not in s.message)
    assert status.level == DiagnosticStatus.OK, status.message


def test_assess_levels():
    W = diagnostics.Window
    from collections import Counter
    assert diagnostics.assess(W(5.0, 0, 0, 0, Counter()), 0, 0.1)[0] == DiagnosticStatus.ERROR
    level, message = diagnostics.assess(W(5.0, 150, 140, 0, Counter(model_output=10)), 0, 0.1)
    assert level == DiagnosticStatus.ERROR and "model_output 10" in message
    level, message = diagnostics.assess(W(5.0, 150, 0, 0, Counter(image=150)), 0, 0.1)
    assert level == DiagnosticStatus.ERROR and "none published" in message
    level, message = diagnostics.assess(W(5.0, 150, 100, 50, Counter()), 0, 0.1)
    assert level == DiagnosticStatus.WARN and "dropped while busy" in message
    assert diagnostics.assess(W(5.0, 150, 100, 50, Counter()), 0, 0.5)[0] == DiagnosticStatus.OK
    level, message = diagnostics.assess(W(5.0, 150, 150, 0, Counter()), 31.0, 0.1)
    assert level == DiagnosticStatus.WARN and "below expected_rate" in message
    level, message = diagnostics.assess(W(5.0, 150, 150, 0, Counter()), 0, 0.1, ["limits contradict"])
    assert (level, message) == (DiagnosticStatus.WARN, "limits contradict")
    level, message = diagnostics.assess(W(5.0, 0, 0, 0, Counter()), 0, 0.1, ["limits contradict"])
    assert level == DiagnosticStatus.ERROR and message.endswith("; limits contradict")


# -------------------------------------------------------------------------------------- sim time (6)
def test_readme_launch_lines_and_the_bag_on_its_clock(graph, model):
    """Every README launch line names only arguments the launch file declares; the one with
    use_sim_time:=true sits beside a `bag_play … --clock` line, and the node it starts follows the bag's
    /clock: its stamp age is a figure in milliseconds, not years."""
    context, add = graph
    declared = declared_arguments()
    for line in readme_commands(LAUNCH_LINE):
        names = [word.split(":=")[0] for word in shlex.split(line, comments=True)[4:]]
        assert set(names) <= set(declared), line
    block = next((b for b in readme_blocks() if any(line.startswith(LAUNCH_LINE) and "use_sim_time:=true" in line
                                                    for line in b)), None)
    assert block, "neither README.md nor docs/ has a launch line with use_sim_time:=true"
    assert any(line.startswith("ros2 run monopcc_ros bag_play ") and "--clock" in line for line in block), block
    launch_line = next(line for line in block if line.startswith(LAUNCH_LINE) and "use_sim_time:=true" in line)
    arguments = dict(word.split(":=", 1) for word in shlex.split(launch_line, comments=True)[4:])
    arguments.update(model=str(model), backend="fp32")  # a small model: the clock is the point
    node = add(_launched_depth_node(context, **arguments))
    assert node.param("use_sim_time") is True
    # looped, with a deadline: a stall of the shared cores can drop frames (best-effort input), and one pass
    # of the bag must not decide whether 15 get through
    player = BagPlayer(rclpy.create_node("player", context=context), SAMPLE_BAG, clock_hz=40.0, loop=True,
                       topics=[COMPRESSED_IMAGE_TOPIC, CAMERA_INFO_TOPIC])
    assert player.wait_for_subscribers(10.0)
    deadline = time.monotonic() + 60.0
    stats = player.play(should_stop=lambda: node.stats.processed >= 15 or time.monotonic() > deadline)
    player.close()
    assert stats.clock_ticks > 0 and node.stats.processed >= 15, node.summary()
    ages = np.asarray(node.stats.stamp_age)
    assert abs(np.median(ages)) < 0.5, ages  # bag time: a figure in milliseconds, not years
    assert "n/a" not in diagnostics.age_text(ages * 1e3)
    # the same stamps against the wall clock would be years old: the summary says so instead of a figure
    text = diagnostics.age_text(np.full(10, 7.0e10))
    assert text.startswith("n/a (stamps are") and "--clock" in text and "use_sim_time" in text


# --------------------------------------------------------------------------------- topic layout (7)
def test_depth_image_and_camera_info_are_siblings(graph, model):
    context, add = graph
    node = add(DepthNode(context=context, parameter_overrides=_overrides(model)))
    published = dict(node.get_publisher_names_and_types_by_node("depth_node", "/"))
    image_topic = node.depth_pub.topic_name
    assert published[image_topic] == ["sensor_msgs/msg/Image"]
    assert published[cv.camera_info_topic(image_topic)] == ["sensor_msgs/msg/CameraInfo"]
    assert published[cv.camera_info_topic(node.colored_pub.topic_name)] == ["sensor_msgs/msg/CameraInfo"]
    assert image_topic == "/depth/image_rect" and published["/diagnostics"] == ["diagnostic_msgs/msg/DiagnosticArray"]


def test_camera_info_topic_and_output_size_helpers():
    assert cv.camera_info_topic("/a/depth/image_rect") == "/a/depth/camera_info"
    assert cv.camera_info_topic("/depth") == "/camera_info"
    assert cv.camera_info_topic("image_raw") == "camera_info"
    assert output_size(256, 320, 0, 0) == (256, 320)
    assert output_size(256, 320, 160, 0) == (128, 160)
    assert output_size(256, 320, 0, 64) == (64, 80)
    assert output_size(256, 320, 100, 30) == (30, 100)


# -------------------------------------------------------------------------------- odometry covariance (9)
def test_readme_states_the_odometry_covariance_that_is_published():
    text = guides_text()
    assert "unknown (−1)" not in text and "Both covariance matrices are all zeros" in text
    msg = cv.odometry(np.eye(4), Image().header, "odom", "cam")
    assert list(msg.pose.covariance) == [0.0] * 36 and list(msg.twist.covariance) == [0.0] * 36


# ------------------------------------------------------------------------------------- managed node
def test_managed_node_through_its_lifecycle_services(graph, model):
    context, add = graph
    node = add(ManagedDepthNode(context=context, parameter_overrides=_overrides(model)[1:] + [
        Parameter("model", value="/nonexistent/model.pt")]))
    client = add(rclpy.create_node("lifecycle_manager", context=context))
    change = client.create_client(ChangeState, "/depth_node/change_state")
    get_state = client.create_client(GetState, "/depth_node/get_state")
    images = client.create_publisher(Image, "/image", 10)
    depth = []
    client.create_subscription(Image, "/depth/image_rect", depth.append, 10)

    def transition(transition_id):
        return _call(change, ChangeState.Request(transition=Transition(id=transition_id))).success

    def state():
        return _call(get_state, GetState.Request()).current_state.id

    assert state() == State.PRIMARY_STATE_UNCONFIGURED and client.count_publishers("/depth/image_rect") == 0
    assert not transition(Transition.TRANSITION_CONFIGURE)  # the model file is missing: reported, not fatal
    assert state() == State.PRIMARY_STATE_UNCONFIGURED and node.engine is None
    # while unconfigured the read-only parameters take new values
    assert node.set_parameters([Parameter("model", value=str(model))])[0].successful
    assert transition(Transition.TRANSITION_CONFIGURE)
    assert state() == State.PRIMARY_STATE_INACTIVE and node.engine is not None
    assert node.get_parameter("resolved_backend").value == "fp32"
    assert not node.set_parameters([Parameter("model", value="/other.pt")])[0].successful
    assert images.get_subscription_count() == 0  # inactive: not listening yet

    assert transition(Transition.TRANSITION_ACTIVATE) and state() == State.PRIMARY_STATE_ACTIVE
    assert wait_for(lambda: images.get_subscription_count() and node.depth_pub.get_subscription_count(), 10.0)
    images.publish(rgb8_image(1))
    assert wait_for(lambda: len(depth) == 1, 10.0), node.summary()

    assert transition(Transition.TRANSITION_DEACTIVATE) and state() == State.PRIMARY_STATE_INACTIVE
    assert wait_for(lambda: images.get_subscription_count() == 0, 10.0)
    images.publish(rgb8_image(2))
    time.sleep(0.5)
    assert len(depth) == 1 and node.stats.received == 1

    assert transition(Transition.TRANSITION_CLEANUP) and state() == State.PRIMARY_STATE_UNCONFIGURED
    assert node.engine is None and node.model is None
    assert wait_for(lambda: client.count_publishers("/depth/image_rect") == 0, 10.0)
    # and round again, as a lifecycle manager restarting it would
    assert transition(Transition.TRANSITION_CONFIGURE) and transition(Transition.TRANSITION_ACTIVATE)
    assert wait_for(lambda: images.get_subscription_count() and node.depth_pub.get_subscription_count(), 10.0)
    images.publish(rgb8_image(3))
    assert wait_for(lambda: len(depth) == 2 and depth[-1].header.stamp.sec == 3, 10.0), node.summary()
    assert transition(Transition.TRANSITION_ACTIVE_SHUTDOWN)
    assert state() == State.PRIMARY_STATE_FINALIZED and node.engine is None


def test_depth_node_managed_flag_starts_unconfigured_and_stops_on_sigint(model, ros_domain):
    import os
    import signal
    import subprocess
    import sys
    process = subprocess.Popen([sys.executable, "-m", "monopcc_ros.depth_node", "--managed", "--ros-args", "-p",
                                f"model:={model}", "-p", "backend:=fp32"], cwd=REPO, env=dict(os.environ),
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        with spinning_graph(lambda c: MultiThreadedExecutor(num_threads=2, context=c)) as (context, add):
            client = add(rclpy.create_node("lifecycle_manager", context=context))
            get_state = client.create_client(GetState, "/depth_node/get_state")
            assert _call(get_state, GetState.Request(), timeout=60.0).current_state.label == "unconfigured"
            change = client.create_client(ChangeState, "/depth_node/change_state")
            request = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
            assert _call(change, request, timeout=60.0).success
            assert _call(get_state, GetState.Request()).current_state.label == "inactive"
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=20)
    finally:
        if process.poll() is None:
            process.kill()
    assert process.returncode == 0, output
    assert "configured: model loaded" in output and "Traceback" not in output
    assert "Failed to publish" not in output, output  # nothing logged to /rosout after the context is gone
