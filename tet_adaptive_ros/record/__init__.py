"""Session recordings: MCAP (ros2 profile) writer, reader and recovery (ROS-free)."""
