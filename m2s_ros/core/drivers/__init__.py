"""Arm drivers, ROS-free: one abstract backend interface (`base`), the simulator and xArm backends, trajectory
validation and jerk-limited online tracking. The `arm_driver` node wires them to ROS."""
