"""The rclpy adapter: ``sim_node`` serves one simulated body to a ROS 2 graph (see node.py).

Only this package imports rclpy; everything it drives (Simulator, commands, render, msgs,
record) is ROS-free.
"""


def require_rclpy():
    """Raise :class:`~tet_adaptive_ros.errors.InputError` (exit 2) when rclpy cannot be imported.

    Importing the node module imports rclpy; on a machine without ROS 2 (the package installed
    without its ``ros`` extra) that was a ModuleNotFoundError traceback.
    """
    import importlib.util

    from ..errors import InputError

    if importlib.util.find_spec("rclpy") is None:
        raise InputError("the node needs rclpy: source /opt/ros/jazzy/setup.bash, or pip install "
                         "'tet_adaptive_ros[ros]' on a machine without ROS 2")


def run():
    """Console-script entry point of ``sim_node``: the node's ``run``, or one line and exit 2 without rclpy."""
    import sys

    from ..errors import InputError

    try:
        require_rclpy()
    except InputError as exc:
        print(f"sim_node: error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
    from .node import run as node_run

    node_run()
