"""The simulated robot: worlds (ROS maps), the sensor and motion of the note's section 4,
routes, scenarios and their logs."""
