"""The stream arithmetic the node delegates to (`monopcc.inference.live`) and the message helpers
(`monopcc.messages`) on both message families: rosbags' classes and rclpy's."""
import cv2
import numpy as np
import pytest
from geometry_msgs.msg import Point, Pose, Quaternion
from nav_msgs.msg import Odometry
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo

from monopcc.data.bag import camera_info_msg, odometry_msg
from monopcc.inference.live import (OdometryChain, frame_intrinsics, mask_depth_range, points_from_depth,
                                    camera_rays, stamp_age, too_soon)
from monopcc.messages import (K_normalised_from_camera_info, K_pixels, intrinsics_from_camera_info, pose_fields,
                              pose_from_odometry, stamp_fields, stamp_to_ns)

MODEL_K = np.array([[0.8, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1]])


def _pose(rotvec, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = translation
    return T


def test_odometry_chain_composes_inverse_motions_and_gives_the_twist_in_the_camera_frame():
    chain = OdometryChain()
    first = chain.advance(None, 1_000_000_000)
    np.testing.assert_array_equal(first.odom_T_cam, np.eye(4))
    assert not first.linear.any() and not first.angular.any()
    # the camera moves 2 mm forward (+z) and turns 0.01 rad about y in each 0.1 s step
    odom_T_cam = [np.eye(4)]
    for i in range(1, 4):
        prev_T_curr = _pose([0, 0.01, 0], [0, 0, 0.002])
        step = chain.advance(np.linalg.inv(prev_T_curr), 1_000_000_000 + i * 100_000_000, pose_scale=1.0)
        odom_T_cam.append(odom_T_cam[-1] @ prev_T_curr)
        np.testing.assert_allclose(step.odom_T_cam, odom_T_cam[-1], atol=1e-12)
    np.testing.assert_allclose(step.angular, [0, 0.1, 0], atol=1e-9)  # rad/s
    # velocity of the camera in its own (current) frame: -t of T_prev_to_curr per second
    np.testing.assert_allclose(step.linear, -np.linalg.inv(prev_T_curr)[:3, 3] / 0.1, atol=1e-9)
    assert np.linalg.norm(step.linear) == pytest.approx(0.02, rel=1e-6)


def test_odometry_chain_scales_translations_and_restarts_on_stamps_that_do_not_advance():
    chain = OdometryChain()
    chain.advance(None, 10)
    step = chain.advance(np.linalg.inv(_pose([0, 0, 0], [0.1, 0, 0])), 20, pose_scale=0.5)
    np.testing.assert_allclose(step.odom_T_cam[:3, 3], [0.05, 0, 0])
    assert not chain.restarts_at(30) and chain.restarts_at(20) and chain.restarts_at(5)
    chain.reset()
    assert not chain.restarts_at(5)
    np.testing.assert_array_equal(chain.advance(None, 5).odom_T_cam, np.eye(4))


def test_frame_intrinsics_prefers_the_camera_info_scaled_to_the_image_then_the_parameter_then_the_model():
    info_K = np.array([[0.6, 0, 0.4], [0, 0.7, 0.6], [0, 0, 1]])
    same = frame_intrinsics(48, 64, MODEL_K, [0.0], (info_K, 64, 48))
    assert (same.source, same.note) == ("camera_info", None)
    np.testing.assert_array_equal(same.K_normalised, info_K)
    resized = frame_intrinsics(48, 64, MODEL_K, [0.0], (info_K, 1280, 960))  # the sensor's size, 20×
    assert resized.source == "camera_info scaled" and "1280×960, the image 64×48: same aspect" in resized.note
    np.testing.assert_array_equal(resized.K_normalised, info_K)  # normalised: K_pixels scales it to the image
    cropped = frame_intrinsics(48, 80, MODEL_K, [0.0], (info_K, 64, 48))
    assert cropped.source == "model" and "64×48, the image 80×48, of another aspect" in cropped.note
    np.testing.assert_array_equal(cropped.K_normalised, MODEL_K)
    parameter = frame_intrinsics(48, 80, MODEL_K, [0.9, 1.1, 0.45, 0.55], (info_K, 64, 48))
    assert parameter.source == "parameter" and parameter.note.endswith("using the intrinsics parameter")
    np.testing.assert_allclose(parameter.K_normalised, [[0.9, 0, 0.45], [0, 1.1, 0.55], [0, 0, 1]])
    assert frame_intrinsics(48, 64, MODEL_K, [0.9, 1.1, 0.45, 0.55]).note is None
    np.testing.assert_array_equal(frame_intrinsics(48, 64, MODEL_K, [0.0]).K_normalised, MODEL_K)


def test_depth_range_masking_rate_limit_and_points():
    depth = np.array([[0.005, 0.02], [0.05, 0.3]], np.float32)
    masked = mask_depth_range(depth.copy(), 0.01, 0.1)
    np.testing.assert_array_equal(np.isnan(masked), [[True, False], [False, True]])
    np.testing.assert_array_equal(mask_depth_range(depth.copy(), 0.0, 0.0), depth)
    assert stamp_age(3_250_000_000, 3_000_000_000) == 0.25 and stamp_age(0, 500_000_000) == -0.5
    assert too_soon(1.05, 1.0, 10.0) and not too_soon(1.11, 1.0, 10.0) and not too_soon(1.0, 1.0, 0.0)
    points = points_from_depth(depth, camera_rays(MODEL_K, 2, 2))
    K = K_pixels(MODEL_K, 2, 2)
    u, v = 1, 0  # pixel (row 0, column 1)
    np.testing.assert_allclose(points[v, u], [(u - K[0, 2]) / K[0, 0] * 0.02, (v - K[1, 2]) / K[1, 1] * 0.02, 0.02],
                               rtol=1e-6)


def _rclpy_camera_info(K, width, height):
    msg = CameraInfo(width=width, height=height)
    msg.k = np.asarray(K, dtype=float).ravel().tolist()
    return msg


@pytest.mark.parametrize("family", ["rosbags", "rclpy"])
def test_message_helpers_read_both_message_families(family):
    T = _pose([0.1, -0.2, 0.3], [0.01, 0.02, -0.5])
    K = K_pixels(MODEL_K, 48, 64)
    if family == "rosbags":
        odometry = odometry_msg(T, 1_500_000_007)
        info = camera_info_msg(K, 64, 48, 1_500_000_007)
    else:
        (x, y, z), (qx, qy, qz, qw) = pose_fields(T)
        odometry = Odometry()
        odometry.header.stamp.sec, odometry.header.stamp.nanosec = stamp_fields(1_500_000_007)
        odometry.pose.pose = Pose(position=Point(x=x, y=y, z=z), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw))
        info = _rclpy_camera_info(K, 64, 48)
    assert stamp_to_ns(odometry.header.stamp) == 1_500_000_007
    np.testing.assert_allclose(pose_from_odometry(odometry), T, atol=1e-12)
    got_K, width, height = intrinsics_from_camera_info(info)
    np.testing.assert_allclose(got_K, K)
    assert (width, height) == (64, 48)
    np.testing.assert_allclose(K_normalised_from_camera_info(info), MODEL_K)


def _recorded_trajectory():
    """The sample bag's recorded camera poses (100 frames, 30 Hz) and their stamps."""
    from pathlib import Path
    from monopcc.evaluation.scoring import EvalSettings, read_sequence
    frames = read_sequence(Path(__file__).resolve().parents[1] / "bags" / "synthetic_colon", EvalSettings())
    return [f.stamp_ns for f in frames], [f.odom_T_cam for f in frames]


def test_odometry_scale_converges_to_the_ratio_of_recorded_to_predicted_motion():
    """PoseNet motions = the recorded ones in units of 0.23 m, with ±10 % noise on each length: the estimate
    (a ratio of path lengths over the window) comes within 5 % of 0.23 m per unit, from the stored 0.5."""
    from monopcc.inference.live import OdometryScale
    stamps, poses = _recorded_trajectory()
    rng = np.random.default_rng(0)
    scale = OdometryScale(stored_scale=0.5)
    assert scale.estimate(stamps[0]).source == "stored"
    for index, (stamp, pose) in enumerate(zip(stamps, poses)):
        scale.add_pose(stamp, pose)
        if index:
            motion = np.linalg.inv(poses[index - 1]) @ pose
            motion[:3, 3] *= rng.uniform(0.9, 1.1) / 0.23
            assert scale.add_motion(stamps[index - 1], stamp, motion)
    estimate = scale.estimate(stamps[-1])
    assert estimate.source == "estimated" and estimate.frames_used == 30 and estimate.age_s == 0
    assert estimate.value == pytest.approx(0.23, rel=0.05)


def test_odometry_scale_falls_back_when_the_poses_fall_silent_or_stop_moving():
    from monopcc.inference.live import OdometryScale
    stamps, poses = _recorded_trajectory()
    scale = OdometryScale(stored_scale=0.5, max_age_s=1.0)
    scale.add_pose(stamps[0], poses[0])
    for index in range(1, 40):
        scale.add_pose(stamps[index], poses[index])
        scale.add_motion(stamps[index - 1], stamps[index], np.linalg.inv(poses[index - 1]) @ poses[index])
    good = scale.estimate(stamps[39])
    assert good.source == "estimated" and good.value == pytest.approx(1.0)
    silent = scale.estimate(stamps[39] + 2_000_000_000)  # no pose for 2 s
    assert (silent.source, silent.value, silent.age_s) == ("last good", good.value, pytest.approx(2.0))
    assert not scale.add_motion(stamps[39], stamps[39] + 2_000_000_000, np.eye(4))  # no pose at that stamp
    still = stamps[39] + 2_100_000_000
    scale.add_pose(still - 33_000_000, poses[39])
    scale.add_pose(still, poses[39])  # the camera stands: no ratio, the last good scale stays
    assert not scale.add_motion(still - 33_000_000, still, np.eye(4))
    assert scale.estimate(still).source == "last good"
    scale.reset()
    assert scale.estimate(still).source == "stored" and scale.estimate(still).value == 0.5


def test_odometry_scale_matches_a_pose_that_arrives_after_its_frame():
    """Live, a frame's pose may come after the frame: its motion waits for it, and is left out once the poses
    have passed its stamp without one."""
    from monopcc.inference.live import OdometryScale
    stamps, poses = _recorded_trajectory()
    scale = OdometryScale(stored_scale=0.5, min_frames=1)
    scale.add_pose(stamps[0], poses[0])
    motion = np.linalg.inv(poses[0]) @ poses[1]
    motion[:3, 3] /= 0.23
    assert not scale.add_motion(stamps[0], stamps[1], motion)  # the pose at stamps[1] has not come yet
    assert scale.estimate(stamps[1]).source == "stored"
    scale.add_pose(stamps[1], poses[1])
    assert scale.estimate(stamps[1]).value == pytest.approx(0.23)
    assert not scale.add_motion(stamps[1], stamps[1] + 30_000_000, motion)  # no pose within 20 ms of it yet
    assert len(scale.waiting) == 1
    scale.add_pose(stamps[1] + 60_000_000, poses[2])  # the poses pass its stamp by more than 20 ms: left out
    assert scale.waiting == [] and len(scale.ratios) == 1


def test_odometry_scale_refuses_stamps_that_go_back_and_poses_that_are_not_rigid_matrices():
    from monopcc.inference.live import OdometryScale
    scale = OdometryScale(stored_scale=1.0)
    scale.add_pose(2_000, np.eye(4))
    with pytest.raises(ValueError, match="increasing stamps"):
        scale.add_pose(1_000, np.eye(4))
    with pytest.raises(ValueError, match="finite 4×4"):
        scale.add_pose(3_000, np.full((4, 4), np.nan))


def _sample_bag():
    from pathlib import Path
    from monopcc.evaluation.scoring import EvalSettings, read_sequence
    return read_sequence(Path(__file__).resolve().parents[1] / "bags" / "synthetic_colon", EvalSettings())


def _pair_tracks(frames, index, source_image=None):
    from monopcc.inference.live import PairTracks
    frame, before = frames[index], frames[index - 1]
    K = K_pixels(frame.K_normalised, *frame.image.shape[:2])
    tracks = PairTracks.of(frame.image, before.image if source_image is None else source_image, K, frame.depth / 0.23)
    return tracks, np.linalg.inv(before.odom_T_cam) @ frame.odom_T_cam, K


def test_pair_tracks_measure_the_recorded_step_in_the_depth_s_units():
    """The sample bag's corners tracked into the frame before and triangulated with the recorded motion, at the
    true depth in units of 0.23 m: every step's length within 10 % of ‖t‖ / 0.23, the median within 2 %
    (measured: 0.92–1.04, median 0.99)."""
    frames = _sample_bag()[:60]
    ratios = []
    for index in range(1, 60, 3):
        tracks, T, _ = _pair_tracks(frames, index)
        assert len(tracks.points_target) >= 100
        ratios.append(tracks.length(T) / (np.linalg.norm(T[:3, 3]) / 0.23))
    assert 0.9 <= min(ratios) and max(ratios) <= 1.1
    assert np.median(ratios) == pytest.approx(1.0, abs=0.02)


def test_pair_tracks_leave_out_what_moved_by_itself():
    """A patch of the frame before moved by 6 px on its own (an instrument crossing the view): its tracks are
    far from the recorded motion's epipolar geometry and left out; the length holds."""
    from monopcc.data.two_view import sampson_distance
    from monopcc.inference.live import MAX_SAMPSON_PX
    frames = _sample_bag()[:12]
    before = frames[9].image.copy()
    before[90:170, 120:200] = frames[9].image[90:170, 126:206]
    tracks, T, K = _pair_tracks(frames, 10, before)
    target = tracks.points_target
    in_patch = (target[:, 0] > 124) & (target[:, 0] < 196) & (target[:, 1] > 94) & (target[:, 1] < 166)
    distance = sampson_distance(target, tracks.points_source, T, K)
    assert in_patch.sum() >= 5 and np.median(distance[in_patch]) > 3 * MAX_SAMPSON_PX
    assert np.median(distance[~in_patch]) < MAX_SAMPSON_PX / 2
    assert tracks.length(T) / (np.linalg.norm(T[:3, 3]) / 0.23) == pytest.approx(1.0, abs=0.05)


def test_odometry_scale_takes_a_length_that_needs_the_recorded_motion_once_its_poses_are_in():
    """A length given as a function of the recorded motion (this frame's camera into the one before) waits for
    both poses, gets exactly that motion, and a None from it is no ratio."""
    from monopcc.inference.live import OdometryScale
    stamps, poses = _recorded_trajectory()
    scale = OdometryScale(stored_scale=0.5, min_frames=1)
    seen = []
    scale.add_pose(stamps[0], poses[0])
    assert not scale.add_length(stamps[0], stamps[1], lambda T: seen.append(T) or np.linalg.norm(T[:3, 3]) / 0.23)
    assert seen == [] and len(scale.waiting) == 1
    scale.add_pose(stamps[1], poses[1])
    np.testing.assert_allclose(seen[0], np.linalg.inv(poses[0]) @ poses[1])
    assert scale.estimate(stamps[1]).value == pytest.approx(0.23)
    scale.add_pose(stamps[2], poses[2])
    assert not scale.add_length(stamps[1], stamps[2], lambda T: None) and len(scale.ratios) == 1


def test_live_scale_measures_each_frame_s_own_triangulated_step():
    """The sample bag's frames with their true depth in units of 0.23 m: the stored scale until 3 steps match,
    then 0.23 m per unit, also where the poses come after their frames; a restart starts from the stored scale
    again."""
    from monopcc.inference.live import LiveScale
    frames = _sample_bag()[:30]
    scale = LiveScale(0.5, "triangulation", window=3, min_motion=2e-4, max_age_s=2.0)
    for frame in frames:
        assert scale.add_pose(frame.stamp_ns, "odom", "cam", lambda: frame.odom_T_cam, ["cam"]) is None
    estimates = [scale.add_frame(f.stamp_ns, f.image, f.depth / 0.23, f.K_normalised, None) for f in frames]
    assert [e.source for e in estimates[:3]] == ["stored"] * 3 and estimates[0].value == 0.5
    assert estimates[-1].source == "estimated" and estimates[-1].frames_used == 3
    assert estimates[-1].value == pytest.approx(0.23, rel=0.05)
    late = LiveScale(0.5, "triangulation", window=3, min_motion=2e-4, max_age_s=2.0)
    for frame in frames:  # each pose 1 frame after its image, as a slower tracker would deliver them
        late.add_frame(frame.stamp_ns, frame.image, frame.depth / 0.23, frame.K_normalised, None)
        late.add_pose(frame.stamp_ns, "odom", "cam", lambda: frame.odom_T_cam, ["cam"])
    assert late.estimator.estimate(frames[-1].stamp_ns).value == pytest.approx(estimates[-1].value, rel=1e-6)
    scale.restart()
    assert scale.add_frame(frames[0].stamp_ns, frames[0].image, frames[0].depth, frames[0].K_normalised,
                           None).source == "stored" and scale.estimator.pose_stamps == []


def test_live_scale_with_posenet_takes_the_posenet_s_translation():
    from monopcc.inference.live import LiveScale
    stamps, poses = _recorded_trajectory()
    scale = LiveScale(0.5, "posenet", window=30, min_motion=2e-4, max_age_s=2.0)
    for index, (stamp, pose) in enumerate(zip(stamps, poses)):
        scale.add_pose(stamp, "odom", "cam", lambda: pose, ["cam"])
        motion = np.linalg.inv(poses[index - 1]) @ pose if index else None
        if motion is not None:
            motion[:3, 3] /= 0.23
        estimate = scale.add_frame(stamp, np.zeros((4, 4, 3), np.uint8), np.ones((4, 4)), MODEL_K, motion)
    assert estimate.source == "estimated" and estimate.value == pytest.approx(0.23)


def test_live_scale_refuses_poses_it_cannot_match_with_the_reason():
    from monopcc.inference.live import LiveScale
    scale = LiveScale(0.5, "posenet", window=30, min_motion=2e-4, max_age_s=2.0)
    pose = np.eye(4)
    assert scale.add_pose(0, "odom", "cam", lambda: pose, ["cam"]).startswith("zero stamp")
    assert scale.add_pose(1, "", "cam", lambda: pose, ["cam"]).startswith("empty header.frame_id")
    assert scale.add_pose(1, "odom", "tool0", lambda: pose, ["cam", "optical"]).startswith(
        "child_frame_id 'tool0' is not the camera's frame 'cam' or 'optical'")
    assert scale.add_pose(2, "odom", None, lambda: pose, ["cam"]) is None and scale.refusal is None
    assert "changed from 'odom' to 'world'" in scale.add_pose(3, "world", "cam", lambda: pose, ["cam"])
    assert "increasing stamps" in scale.add_pose(1, "odom", "cam", lambda: pose, ["cam"]) == scale.refusal
    assert scale.estimator.pose_stamps == [2]


def test_the_live_field_of_view_is_found_from_the_stream_and_applied_at_the_output_size():
    from monopcc.data.fov import shape_mask
    from monopcc.inference.live import LiveFieldOfView

    inside = shape_mask("circle", 48, 64, 0.9)
    rng = np.random.default_rng(0)
    frames = [np.where(inside[..., None], rng.integers(40, 250, (48, 64, 3)), 0).astype(np.uint8) for _ in range(4)]
    fov = LiveFieldOfView("auto", frames=3)
    for index, frame in enumerate(frames):
        depth = fov.apply(frame, np.ones((24, 32), np.float32))
        assert np.isfinite(depth).all() == (index < 2)  # found after the third frame, applied from it on
    small = cv2.resize(inside.astype(np.uint8), (32, 24), interpolation=cv2.INTER_NEAREST).astype(bool)
    assert np.mean(np.isfinite(depth) == small) > 0.85 and not (np.isfinite(depth) & ~small).any()  # shrunk 2 px
    assert np.isfinite(LiveFieldOfView("").apply(frames[0], np.ones((24, 32), np.float32))).all()
    dark = LiveFieldOfView("auto", frames=1)  # nothing but black: no view to keep to, the depth stays
    assert np.isfinite(dark.apply(np.zeros((48, 64, 3), np.uint8), np.ones((24, 32), np.float32))).all()
