"""Launch the tet_adaptive_ros simulation node, optionally with RViz.

    ros2 launch tet_adaptive_ros sim.launch.py
    ros2 launch tet_adaptive_ros sim.launch.py rviz:=true
    ros2 launch tet_adaptive_ros sim.launch.py params_file:=/path/to/my_params.yaml

The node reads config/params.yaml (every parameter with its default) and runs with the shipped
Fast DDS profile for large messages (config/fastdds.xml); RViz gets the same profile so it
receives the mesh markers over shared memory.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument
from launch.conditions import IfCondition
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare


def generate_launch_description():
    """Describe the node (and RViz when rviz:=true)."""
    share = FindPackageShare('tet_adaptive_ros')
    dds_env = {'FASTRTPS_DEFAULT_PROFILES_FILE': LaunchConfiguration('dds_profile')}
    return LaunchDescription([
        DeclareLaunchArgument(
            'params_file', default_value=PathJoinSubstitution([share, 'config', 'params.yaml']),
            description='node parameters (ROS 2 params YAML)'),
        DeclareLaunchArgument(
            'rviz', default_value='false', choices=['true', 'false'],
            description='also start RViz with the shipped configuration'),
        DeclareLaunchArgument(
            'rviz_config', default_value=PathJoinSubstitution([share, 'rviz', 'sim.rviz']),
            description='RViz configuration file'),
        DeclareLaunchArgument(
            'dds_profile', default_value=PathJoinSubstitution([share, 'config', 'fastdds.xml']),
            description='Fast DDS profile (FASTRTPS_DEFAULT_PROFILES_FILE) for large messages'),
        Node(package='tet_adaptive_ros', executable='sim_node', name='tet_adaptive_sim',
             output='screen', emulate_tty=True,
             parameters=[LaunchConfiguration('params_file')],
             additional_env=dds_env),
        Node(package='rviz2', executable='rviz2', name='rviz2', output='screen',
             arguments=['-d', LaunchConfiguration('rviz_config')],
             additional_env=dds_env,
             condition=IfCondition(LaunchConfiguration('rviz'))),
    ])
