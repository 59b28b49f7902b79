# depth_node's start-up parameters: fixed while the engine exists (setting one to its current value is
# accepted; the managed node takes new values while unconfigured), so they are given when the node starts,
# beside the live ones in depth_node.yaml:
#   ros2 run monopcc_ros depth_node --ros-args --params-file config/depth_node_startup.yaml --params-file config/depth_node.yaml
# The launch file takes model, image_transport, device and backend as arguments; its params_file may add the others.
/**:
  ros__parameters:
    model: ""                # exported model file (.pt) or official MonoPCC weights folder; "" = bundled model (read-only)
    device: auto             # auto | cpu | cuda | cuda:N (read-only; resolved_device says what it resolved to)
    backend: auto            # auto (measured) | fp32 | channels_last | bf16 | compile | cuda | onnx | openvino | openvino-int8 (read-only; see resolved_backend)
    input_width: 0           # network input size, multiples of 32, both 0 or both set; 0 = the model's (read-only)
    input_height: 0
    depth_unit: auto         # the model's depth unit: auto (from the model file) | m | mm; output is metres (read-only)
    image_transport: raw     # raw: sensor_msgs/Image on `image`; compressed: CompressedImage on `image/compressed` (read-only)
