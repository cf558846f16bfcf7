r"""Message definition texts shipped with the package, and MCAP schemas built from them.

The .msg files under ``tet_adaptive_ros/msg_defs/<pkg>/msg/`` are byte-exact copies of ROS 2
Jazzy's definitions (``scripts/update_msg_defs.py`` refreshes them) plus the package's own
``tet_adaptive_ros/msg/FrontStats.msg``, so recording needs no ROS install.

:func:`schema_text` concatenates them the way rosbag2 does
(``rosbag2_cpp::LocalMessageDefinitionSource::get_full_text``, the ``ros2msg`` encoding of
rosbag2's docs/message_definition_encoding.md): the top-level text, then for each dependency not
seen yet, depth first in sorted order, ``"\n" + "=" * 80 + "\nMSG: pkg/Type\n"`` and its text.
Dependency names are written as the .msg files spell them (``std_msgs/Header``, not
``std_msgs/msg/Header``); a type named without a package belongs to the referring package.
"""

import functools
import re
from importlib import resources

# Every type the node publishes or subscribes to, and the recorder writes.
ROOT_TYPES = (
    "visualization_msgs/msg/Marker",
    "diagnostic_msgs/msg/DiagnosticArray",
    "rosgraph_msgs/msg/Clock",
    "geometry_msgs/msg/WrenchStamped",
    "geometry_msgs/msg/PointStamped",
    "std_msgs/msg/Header",
    "tet_adaptive_ros/msg/FrontStats",
)

# RIHS01 type description hashes (REP 2011), what rosbag2 writes as a channel's
# ``topic_type_hash``: Jazzy's (its share/PKG/msg/Type.json) and FrontStats.msg's.
# test/test_msgs.py recomputes them (rosbags' hash_rihs01) and compares with Jazzy's files.
TYPE_HASHES = {
    "visualization_msgs/msg/Marker": "RIHS01_45b13ccf791f225962bf74e746f9644518855d783a6f42ba0cc14fde2b4f3ce0",
    "diagnostic_msgs/msg/DiagnosticArray": "RIHS01_5a8a36efb05fb25070fa0fb3810290c0e6cd4862b54a8fb975a1ee8dc55a333e",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    "geometry_msgs/msg/WrenchStamped": "RIHS01_8dc3deaf06b2ab281f9f9a742a8961c328ca7cec16e3fd6586d3a5c83fa78f77",
    "geometry_msgs/msg/PointStamped": "RIHS01_4c0296af86e01e562e9e0405d138a01537247580076c58ea38d7923ac1045897",
    "std_msgs/msg/Header": "RIHS01_f49fb3ae2cf070f793645ff749683ac6b06203e41c891e17701b1cb597ce6a01",
    "tet_adaptive_ros/msg/FrontStats": "RIHS01_3a7bc0f9541b84e2eb8e155a0ff041ffa32a664eb2c0b577f500f1e7e9f870b6",
}

# rosbag2_cpp's regexes (local_message_definition_source.cpp), unchanged.
_PACKAGE_TYPENAME = re.compile(r"^([a-zA-Z0-9_]+)/(?:msg/|srv/)?([a-zA-Z0-9_]+)$")
_MSG_FIELD_TYPE = re.compile(r"(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+")
_PRIMITIVES = frozenset({"bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16",
                         "uint16", "int32", "uint32", "int64", "uint64", "string"})
_DELIMITER = "=" * 80 + "\n"


def split_type_name(type_name):
    """``(package, Type)`` of ``pkg/msg/Type`` or ``pkg/Type``; ValueError for anything else."""
    m = _PACKAGE_TYPENAME.match(type_name)
    if m is None:
        raise ValueError(f"not a message type name: {type_name!r}")
    return m.group(1), m.group(2)


@functools.lru_cache(maxsize=None)
def msg_text(type_name):
    """Return the shipped .msg text of ``type_name`` (``pkg/msg/Type`` or ``pkg/Type``).

    KeyError when the package does not ship that definition.
    """
    pkg, typ = split_type_name(type_name)
    path = resources.files("tet_adaptive_ros") / "msg_defs" / pkg / "msg" / f"{typ}.msg"
    try:
        return path.read_bytes().decode("utf-8")
    except FileNotFoundError:
        raise KeyError(f"no shipped definition of {type_name}") from None


def msg_dependencies(text, package):
    """Sorted field types of a .msg ``text`` that are messages, as rosbag2 names them."""
    deps = set()
    for m in _MSG_FIELD_TYPE.finditer(text):
        name = m.group(1)
        if name in _PRIMITIVES:
            continue
        deps.add(name if "/" in name else f"{package}/{name}")
    return sorted(deps)


@functools.lru_cache(maxsize=None)
def schema_text(type_name):
    """Full ``ros2msg`` definition of ``type_name`` as rosbag2 writes it into an MCAP schema."""
    seen = set()

    def append(name, depth):
        if depth <= 0:
            raise RecursionError(f"definition of {type_name} nests too deep")
        text = msg_text(name)
        result = text
        for dep in msg_dependencies(text, split_type_name(name)[0]):
            if dep not in seen:
                seen.add(dep)
                result += "\n" + _DELIMITER + f"MSG: {dep}\n" + append(dep, depth - 1)
        return result

    return append(type_name, 50)


def schema_data(type_name):
    """:func:`schema_text` as the UTF-8 bytes of an MCAP Schema record's data."""
    return schema_text(type_name).encode("utf-8")


def type_hash(type_name):
    """Return the RIHS01 hash of ``type_name`` (``pkg/msg/Type``), or "" when unknown."""
    return TYPE_HASHES.get(type_name, "")
