"""Files: ROS map_server maps, TUM trajectories, parameter JSON."""
