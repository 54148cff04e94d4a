"""Built-in scenario maps (ROS map_server PGM + YAML), shipped as package data."""
