<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>tet_adaptive_ros</name>
  <version>0.1.0</version>
  <description>Adaptive tetrahedral FEM of inhomogeneous soft bodies (Imai et al. 2013): offline tetrahedra tree with estimated stiffness, run-time adaptive simulation, ROS 2 node.</description>
  <maintainer email="dev@example.com">tet_adaptive_ros developers</maintainer>
  <license>Apache-2.0</license>

  <!-- Python libraries (rosdep keys from rosdep/python.yaml). mcap and scikit-fem have no
       rosdep key: pip install them (see README, "colcon build on a Jazzy machine"). -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-numba</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-matplotlib</exec_depend>
  <exec_depend>python3-trimesh-pip</exec_depend>
  <exec_depend>python3-yaml</exec_depend>
  <exec_depend>python3-tqdm</exec_depend>
  <!-- Schemas: python3-pydantic (rosdep/python.yaml; apt on Ubuntu and Debian). Noble ships
       pydantic 1.10.14, newer systems 2.x; the code uses the v1 API that both provide
       (pydantic.v1 in 2.x), so the system package works as it is. See README, "Schemas". -->
  <exec_depend>python3-pydantic</exec_depend>

  <!-- ROS 2 -->
  <exec_depend>rclpy</exec_depend>
  <exec_depend>rcl_interfaces</exec_depend>
  <!-- launch/sim.launch.py; rviz2 only for rviz:=true (not a dependency: robots run headless) -->
  <exec_depend>launch</exec_depend>
  <exec_depend>launch_ros</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>visualization_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>std_srvs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>

  <test_depend>ament_flake8</test_depend>
  <test_depend>ament_pep257</test_depend>
  <test_depend>python3-pytest</test_depend>
  <!-- fuzz tests (rosdep key python3-hypothesis, apt) -->
  <test_depend>python3-hypothesis</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
