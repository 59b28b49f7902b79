# depth_node parameters (`ros2 run monopcc_ros depth_node --help` lists them too).
# `/**` applies to the node under any name and namespace (the launch file runs it as /endoscope/depth_node):
#   ros2 run monopcc_ros depth_node --ros-args --params-file config/depth_node.yaml
#   ros2 param load /endoscope/depth_node config/depth_node.yaml --use-wildcard
# The read-only ones are fixed while the engine exists (setting one to its current value is accepted);
# the others can be changed live with `ros2 param set` or `ros2 param load`.
/**:
  ros__parameters:
    model: ""                # exported model file (.pt) or official MonoPCC weights folder; "" = bundled model (read-only)
    device: auto             # auto | cpu | cuda | cuda:N (read-only; resolved_device says what it resolved to)
    backend: auto            # auto (measured) | fp32 | channels_last | bf16 | compile | cuda | onnx | openvino (read-only)
    input_width: 0           # network input size, multiples of 32, both 0 or both set; 0 = the model's (read-only)
    input_height: 0
    depth_unit: auto         # the model's depth unit: auto (from the model file) | m | mm; output is metres (read-only)
    image_transport: raw     # raw: sensor_msgs/Image on `image`; compressed: CompressedImage on `image/compressed` (read-only)
    output_width: 0          # depth output size; 0 = the input image's; only one set: the image's aspect ratio for the other
    output_height: 0
    min_depth: 0.0           # metres; depth outside [min_depth, max_depth] is published as NaN; 0 = no limit
    max_depth: 0.0
    intrinsics: [0.0]        # [fx/W, fy/H, cx/W, cy/H] when no camera_info arrives; [0.0] = the model's
    use_camera_info: true    # take intrinsics from `camera_info` (must match the image size)
    odom_frame: odom         # frame_id of `odom`
    camera_frame: ""         # child_frame_id of `odom`; "" = the image's frame_id
    pose_scale: 1.0          # factor on the odometry's translation (the PoseNet's, at the model's depth scale)
    publish_depth: true      # `depth/image_rect` (32FC1 metres) and `depth/camera_info`
    publish_colored: true    # `depth/colored` (bgr8), only while subscribed
    publish_points: true     # `points` (PointCloud2), only while subscribed
    points_rgb: true         # colour the points with the image
    publish_odom: true       # run PoseNet and publish `odom`
    max_rate: 0.0            # Hz; 0 = every frame the node can take
    summary_period: 10.0     # seconds between throughput/latency log lines; 0 = never
    diagnostics_period: 1.0  # seconds between /diagnostics messages; 0 = none
    expected_rate: 0.0       # Hz; /diagnostics warns when the output rate is below it; 0 = no rate check
    max_drop_share: 0.1      # /diagnostics warns when more than this share of the frames is dropped while busy
