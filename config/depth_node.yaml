# depth_node's live parameters: each can be changed while the node runs, so the whole file loads into it
# at any time (`ros2 run monopcc_ros depth_node --help` lists every parameter; the start-up ones are in
# depth_node_startup.yaml). `/**` applies to the node under any name and namespace (the launch file,
# whose default params_file this is, runs it as /endoscope/depth_node). From the share directory
# (`ros2 pkg prefix --share monopcc_ros`), or the package's source:
#   ros2 param load /depth_node config/depth_node.yaml
#   ros2 run monopcc_ros depth_node --ros-args --params-file config/depth_node.yaml
/**:
  ros__parameters:
    output_width: 0          # depth output size; 0 = the input image's; only one set: the image's aspect ratio for the other
    output_height: 0
    min_depth: 0.0           # metres; depth outside [min_depth, max_depth] is published as NaN; 0 = no limit;
    max_depth: 0.0           # a min_depth not below max_depth applies neither (a WARN on /diagnostics)
    intrinsics: [0.0]        # [fx/W, fy/H, cx/W, cy/H] when no camera_info arrives; [0.0] = the model's
    use_camera_info: true    # take intrinsics from `camera_info` (must match the image size)
    fov_mask: ""             # depth is NaN outside: "" = the whole frame, auto = found from the stream, or a mask image
    odom_frame: odom         # frame_id of `odom`
    camera_frame: ""         # child_frame_id of `odom`; "" = the image's frame_id
    pose_scale: 1.0          # factor on the odometry's translation (the PoseNet's, at the depth's scale)
    scale_topic: ""          # the camera's pose in a fixed frame, metres (robot kinematics + hand-eye, or a tracker):
                             # depth, points and odom take the metric scale measured from it; "" = the stored scale
    scale_topic_type: odometry  # odometry (nav_msgs/Odometry, child_frame_id = the image's frame_id) | pose_stamped
    scale_method: triangulation  # the path in model units against the recorded one: triangulation (two-view flow
                             # aligned with each frame's depth: metric frame by frame, costs optical flow per frame)
                             # | posenet (the PoseNet's translation: cheaper, blind to the depth's per-frame scale)
    scale_window: 0          # moving frames over which the scale is measured; 0 = the method's (3 | 30)
    scale_min_motion: 0.0002  # metres; frames that move less are left out of the scale
    scale_max_age: 2.0       # seconds without a matched moving frame before the last good scale holds
    publish_depth: true      # `depth/image_rect` (32FC1 metres) and `depth/camera_info`
    publish_colored: true    # `depth/colored` (bgr8), only while subscribed
    publish_points: true     # `points` (PointCloud2), only while subscribed
    points_rgb: true         # colour the points with the image
    publish_odom: true       # run PoseNet and publish `odom`
    publish_tf: true         # with publish_odom, the same pose on /tf (odom_frame → the camera)
    max_rate: 0.0            # Hz; 0 = every frame the node can take
    summary_period: 10.0     # seconds between throughput/latency log lines; 0 = never
    diagnostics_period: 1.0  # seconds between /diagnostics messages; 0 = none
    expected_rate: 0.0       # Hz; /diagnostics warns when the output rate is below it; 0 = no rate check
    max_drop_share: 0.1      # /diagnostics warns when more than this share of the frames is dropped while busy
    max_range_saturation: 0.05  # /diagnostics warns when more than this share of the depth sits at a limit of the model's range
