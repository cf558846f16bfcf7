#!/usr/bin/env python3
"""Copy the .msg definitions the package records or publishes into tet_adaptive_ros/msg_defs/.

The texts must be byte-exact copies of ROS 2 Jazzy's installed definitions, because rosbag2 writes
them verbatim into MCAP schemas. Run it against an environment that has the Jazzy message
packages (the PyPI wheels in .venv, or a sourced /opt/ros/jazzy):

    .venv/bin/python scripts/update_msg_defs.py [SHARE_DIR ...]

With no argument it looks in the share/ directory next to the interpreter and in every prefix of
AMENT_PREFIX_PATH. Dependencies are followed as rosbag2 follows them (field types named in the
.msg texts); the package's own definitions (tet_adaptive_ros/msg) are left as they are.
"""

import importlib.util
import os
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# schema.py alone (no numpy, no package import), so this runs with any Python 3.
_spec = importlib.util.spec_from_file_location("_schema", REPO / "tet_adaptive_ros" / "msgs" / "schema.py")
_schema = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_schema)
ROOT_TYPES, msg_dependencies = _schema.ROOT_TYPES, _schema.msg_dependencies

DEST = REPO / "tet_adaptive_ros" / "msg_defs"


def share_dirs(argv):
    """Share directories to search, in order."""
    if argv:
        return [Path(a) for a in argv]
    dirs = [Path(sys.prefix) / "share"]
    for prefix in filter(None, os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep)):
        dirs.append(Path(prefix) / "share")
    return dirs


def main(argv=None):
    """Copy every root type and its dependencies; print what was copied."""
    dirs = share_dirs(sys.argv[1:] if argv is None else argv)
    todo = [t.replace("/msg/", "/") for t in ROOT_TYPES]
    seen = set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        pkg, typ = name.split("/")
        dest = DEST / pkg / "msg" / f"{typ}.msg"
        if pkg == "tet_adaptive_ros":
            text = dest.read_text()
        else:
            src = next((d / pkg / "msg" / f"{typ}.msg" for d in dirs
                        if (d / pkg / "msg" / f"{typ}.msg").is_file()), None)
            if src is None:
                raise SystemExit(f"{name}.msg not found in {[str(d) for d in dirs]}")
            dest.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dest)
            print(f"{src} -> {dest.relative_to(REPO)}")
            text = src.read_text()
        todo.extend(msg_dependencies(text, pkg))


if __name__ == "__main__":
    main()
