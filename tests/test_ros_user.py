"""depth_node as a ROS 2 user meets it, on real rclpy graphs on loopback: a params file under the launch
file's namespace, `ros2 param set` / `ros2 param load` through the parameter services, the resolved
backend, /diagnostics, sim time from a bag's /clock, the image_pipeline topic layout, the managed node
through its lifecycle services, and tests that need nothing outside the repository."""
import ast
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from lifecycle_msgs.msg import State, Transition
from lifecycle_msgs.srv import ChangeState, GetState
from rcl_interfaces.srv import GetParameters, SetParameters
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import Image

from monopcc.data.bag import CAMERA_INFO_TOPIC, COMPRESSED_IMAGE_TOPIC
from monopcc.inference.live import output_size
from monopcc_ros import conversions as cv
from monopcc_ros import diagnostics
from monopcc_ros.bag_play import BagPlayer
from monopcc_ros.depth_node import DepthNode, ManagedDepthNode
from ros_graph import rgb8_image, spinning_graph, wait_for
from random_model import random_model_file

REPO = Path(__file__).resolve().parents[1]
SAMPLE_BAG = REPO / "bags" / "synthetic_colon"
SHIPPED_PARAMS = REPO / "config" / "depth_node.yaml"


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


# ---------------------------------------------------------------------- params file under launch (3)
def _launch_node_identity() -> tuple[str, str]:
    """(node name, default namespace) that launch/depth.launch.py gives depth_node."""
    source = (REPO / "launch" / "depth.launch.py").read_text()
    constants = {node.targets[0].id: node.value.value for node in ast.parse(source).body
                 if isinstance(node, ast.Assign) and isinstance(node.value, ast.Constant)}
    assert "name=NODE_NAME" in source and 'DeclareLaunchArgument("namespace", default_value=NAMESPACE' in source
    assert 'parameters=[LaunchConfiguration("params_file")' in source
    return constants["NODE_NAME"], constants["NAMESPACE"]


def test_shipped_params_file_applies_in_the_launch_files_namespace(graph, model, tmp_path):
    """rclpy's own --params-file handling, with the node named and namespaced as the launch file does."""
    context, add = graph
    name, namespace = _launch_node_identity()
    config = yaml.safe_load(SHIPPED_PARAMS.read_text())
    (key,) = config
    config[key]["ros__parameters"].update(summary_period=3.0, max_drop_share=0.25, output_width=48)
    params_file = tmp_path / "depth_node.yaml"
    params_file.write_text(yaml.safe_dump(config))
    node = add(DepthNode(context=context, parameter_overrides=_overrides(model)[:2], cli_args=[
        "--ros-args", "-r", f"__node:={name}", "-r", f"__ns:=/{namespace}", "--params-file", str(params_file)]))
    assert node.get_fully_qualified_name() == f"/{namespace}/{name}"
    assert node.get_parameter("summary_period").value == 3.0
    assert node.get_parameter("max_drop_share").value == 0.25
    assert node.get_parameter("output_width").value == 48
    assert node.depth_pub.topic_name == f"/{namespace}/depth/image_rect"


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

    # `ros2 param load /depth_node FILE --use-wildcard`: the file's parameters in one request, which the
    # node sets one at a time in the file's order; the file is the one the node runs with, edited live
    values = yaml.safe_load(SHIPPED_PARAMS.read_text())["/**"]["ros__parameters"]
    values.update(model=str(model), backend="fp32", summary_period=0.0,  # as the node was started
                  output_width=40, output_height=20, min_depth=0.5, max_depth=60.0, max_rate=200.0,
                  pose_scale=2.0, expected_rate=5.0, odom_frame="world", intrinsics=[0.8, 1.0, 0.5, 0.5])
    request = SetParameters.Request(parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()])
    results = _call(set_parameters, request).results
    failed = {name: r.reason for name, r in zip(values, results) if not r.successful}
    assert failed == {}
    applied = {k: node.get_parameter(k).value for k in values}
    assert {k: list(v) if k == "intrinsics" else v for k, v in applied.items()} == values
    assert depth_size(3) == (40, 20)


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
def test_diagnostics_levels_and_values_on_a_real_graph(graph, model):
    context, add = graph
    node = add(DepthNode(context=context, parameter_overrides=_overrides(
        model, diagnostics_period=0.2, expected_rate=200.0)))
    client = add(rclpy.create_node("monitor", context=context))
    statuses = []
    client.create_subscription(DiagnosticArray, "/diagnostics",
                               lambda m: statuses.extend(s for s in m.status if s.name == "/depth_node: depth"), 10)
    images = client.create_publisher(Image, "/image", 10)

    def next_status(condition, timeout=15.0):
        seen = len(statuses)
        assert wait_for(lambda: any(condition(s) for s in statuses[seen:]), timeout), \
            [(s.level, s.message) for s in statuses[-3:]]
        return next(s for s in statuses[seen:] if condition(s))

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


# -------------------------------------------------------------------------------------- sim time (6)
def test_stamp_age_follows_the_bags_clock_under_use_sim_time(graph, model):
    context, add = graph
    remap = ["--ros-args", "-r", "image:=/endoscope/image_raw", "-r", f"camera_info:={CAMERA_INFO_TOPIC}"]
    node = add(DepthNode(context=context, cli_args=remap, parameter_overrides=_overrides(
        model, use_sim_time=True, image_transport="compressed")))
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
    text = " ".join((REPO / "README.md").read_text().split())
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
