"""The robot side of a real run: the driver interface (the ur_rtde calls the motion needs), command
validation, the grasp–lift–carry–place motion, and the drivers (simulated UR5e; the real one next)."""
