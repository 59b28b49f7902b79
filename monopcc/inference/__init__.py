"""Inference: the exported model file, the engine and its backends, ONNX export, and the arithmetic of a
live stream (odometry chaining, intrinsics policy, depth range) that the ROS node delegates to.

One way down: `engine` (frames in, depth and motion out; parity, the `auto` race, the audit) over `backends`
(one strategy per backend: its dtype, layout and how it builds a head) over the runtimes of `onnx` (ONNX
export, onnxruntime, OpenVINO, int8), all three over `heads` (what every backend runs), `textures` (the frames
it is warmed, checked and calibrated on) and `cache`. `model_file` (over `cache`) and
`live` stand beside them."""
