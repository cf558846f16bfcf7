"""Replay, comparison and reports of session recordings (ROS-free; matplotlib Agg figures)."""
