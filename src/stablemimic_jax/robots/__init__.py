"""The robot description: `RobotSpec` and the G1's spec."""
