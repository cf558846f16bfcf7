"""colcon build into a temporary prefix installs what ros2 run, ros2 launch and rosbag2 look for."""

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = "tet_adaptive_ros"


@pytest.fixture(scope="module")
def install(tmp_path_factory):
    colcon = shutil.which("colcon") or str(Path(sys.executable).parent / "colcon")
    if not Path(colcon).exists():
        pytest.skip("colcon is not installed (pip install colcon-common-extensions 'setuptools<80')")
    work = tmp_path_factory.mktemp("colcon")
    r = subprocess.run([colcon, "--log-base", str(work / "log"), "build", "--paths", str(ROOT),
                        "--build-base", str(work / "build"), "--install-base", str(work / "install")],
                       cwd=work, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    return work / "install" / PKG


def test_layout(install):
    share = install / "share" / PKG
    assert (install / "share" / "ament_index" / "resource_index" / "packages" / PKG).is_file()
    assert (share / "package.xml").read_text() == (ROOT / "package.xml").read_text()
    for rel in ("launch/sim.launch.py", "config/params.yaml", "config/fastdds.xml", "rviz/sim.rviz",
                "config/scenes/box.yaml", "msg/FrontStats.msg"):
        assert (share / rel).is_file(), rel
    exe = install / "lib" / PKG / "sim_node"  # where ros2 run and launch_ros look
    assert exe.is_file() and os.access(exe, os.X_OK)


def test_installed_package_carries_its_own_data(install):
    site = next(install.glob("lib/python3*/site-packages"))
    code = ("from tet_adaptive_ros.bodies import DEFAULT_SCENE; from tet_adaptive_ros.msgs import schema_text; "
            "import tet_adaptive_ros, sys; assert DEFAULT_SCENE.is_file(); "
            "assert 'MSG: std_msgs/Header' in schema_text('visualization_msgs/msg/Marker'); "
            "print(tet_adaptive_ros.__file__)")
    r = subprocess.run([sys.executable, "-c", code], env=dict(os.environ, PYTHONPATH=str(site)),
                       capture_output=True, text=True, cwd=install, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().startswith(str(site))  # the installed copy, not the source tree
