"""The ROS 2 layer: depth_node, the bag tools and the demo. Their processes share a few cores with each
other, so OpenMP's idle workers sleep instead of spinning (`monopcc.inference.threads`); this runs before
any of them loads torch."""
from monopcc.inference.threads import wait_passively

wait_passively()
