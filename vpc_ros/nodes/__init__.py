"""ROS 2 nodes: thin wrappers that translate messages and parameters into core calls."""
