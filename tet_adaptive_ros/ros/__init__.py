"""The rclpy adapter: ``sim_node`` serves one simulated body to a ROS 2 graph (see node.py).

Only this package imports rclpy; everything it drives (Simulator, commands, render, msgs,
record) is ROS-free.
"""


def run():
    """Console-script entry point of ``sim_node``: the node's ``run``, or one line and exit 2 without rclpy.

    Importing the node module imports rclpy; on a machine without ROS 2 (the package installed
    without its ``ros`` extra) that was a ModuleNotFoundError traceback.
    """
    import importlib.util
    import sys

    if importlib.util.find_spec("rclpy") is None:
        print("sim_node: error: the node needs rclpy: source /opt/ros/jazzy/setup.bash, or pip install "
              "'tet_adaptive_ros[ros]' on a machine without ROS 2", file=sys.stderr)
        sys.exit(2)
    from .node import run as node_run

    node_run()
