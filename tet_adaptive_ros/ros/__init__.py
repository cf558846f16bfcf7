"""The rclpy adapter: ``sim_node`` serves one simulated body to a ROS 2 graph (see node.py).

Only this package imports rclpy; everything it drives (Simulator, commands, render, msgs,
record) is ROS-free.
"""
