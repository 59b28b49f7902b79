"""Inference: the exported model file, the engine and its backends, ONNX export, and the arithmetic of a
live stream (odometry chaining, intrinsics policy, depth range) that the ROS node delegates to."""
