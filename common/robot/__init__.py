"""The robot side of a real run: the driver interface (the ur_rtde calls the motion needs), command
validation, the grasp–lift–carry–place motion, the drivers (simulated UR5e, the real one over ur_rtde),
and `bus_env.RobotEnv`: the robot as an env over the bus (gateway and perception), for whoever acts on it."""
