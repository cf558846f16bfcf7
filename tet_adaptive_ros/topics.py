"""The node's topics: names, types and QoS profiles, in one ROS-free place.

The rclpy node (``tet_adaptive_ros.node``) creates its publishers and subscriptions from these
specs, and the MCAP recorder (``tet_adaptive_ros.record``) writes its channels from the same
specs, so a headless recording and a node recording carry the same topics, types and
``offered_qos_profiles``. Names starting with ``~/`` are private to the node:
``resolve("~/mesh")`` is ``/tet_adaptive_sim/mesh`` for the node named ``tet_adaptive_sim``.

``TopicSpec.qos`` is the profile of the node's own endpoint (publisher for outputs,
subscription for inputs); ``TopicSpec.offered_qos`` is what a publisher of the topic offers,
the profile the recorder writes into the channel metadata (what rosbag2 records and
``ros2 bag play`` publishes with).
"""

from __future__ import annotations

from dataclasses import dataclass

NODE_NAME = "tet_adaptive_sim"

# rmw's "infinite" duration as rosbag2 serializes it (RMW_DURATION_INFINITE)
_INFINITE = (9223372036, 854775807)


@dataclass(frozen=True)
class QosSpec:
    """A QoS profile in rmw's words.

    ``reliable``/``best_effort``, ``volatile``/``transient_local``, ``keep_last``/``keep_all``;
    deadline, lifespan and lease left at their defaults (infinite).
    """

    reliability: str = "reliable"
    durability: str = "volatile"
    history: str = "keep_last"
    depth: int = 10

    def to_rclpy(self):
        """Return the matching ``rclpy.qos.QoSProfile`` (imports rclpy)."""
        from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

        return QoSProfile(
            history={"keep_last": HistoryPolicy.KEEP_LAST, "keep_all": HistoryPolicy.KEEP_ALL}[self.history],
            depth=self.depth,
            reliability={"reliable": ReliabilityPolicy.RELIABLE,
                         "best_effort": ReliabilityPolicy.BEST_EFFORT}[self.reliability],
            durability={"volatile": DurabilityPolicy.VOLATILE,
                        "transient_local": DurabilityPolicy.TRANSIENT_LOCAL}[self.durability])

    def rosbag2_yaml(self):
        """Return this profile as one item of rosbag2's ``offered_qos_profiles`` YAML (metadata v9)."""
        inf = f"\n    sec: {_INFINITE[0]}\n    nsec: {_INFINITE[1]}"
        return (f"- history: {self.history}\n  depth: {self.depth}\n  reliability: {self.reliability}\n"
                f"  durability: {self.durability}\n  deadline:{inf}\n  lifespan:{inf}\n"
                f"  liveliness: automatic\n  liveliness_lease_duration:{inf}\n"
                f"  avoid_ros_namespace_conventions: false")


def offered_qos_profiles_yaml(profiles):
    """rosbag2's ``offered_qos_profiles`` channel metadata for a list of :class:`QosSpec`."""
    return "\n".join(p.rosbag2_yaml() for p in profiles) if profiles else "[]"


@dataclass(frozen=True)
class TopicSpec:
    """One topic of the node.

    ``name`` (``~/x`` private or ``/x`` absolute), ROS ``type``, ``direction`` (``out``
    published, ``in`` subscribed), the node endpoint's ``qos``, what a publisher offers
    (``offered``, for recordings; default ``qos``), whether the node itself publishes it over
    DDS (``published``; the typed statistics have no type support in an ament_python package,
    so they exist in recordings only) and a one-line ``description``.
    """

    key: str
    name: str
    type: str
    direction: str
    qos: QosSpec
    description: str
    offered: QosSpec | None = None
    published: bool = True

    @property
    def offered_qos(self):
        """Profile a publisher of this topic offers (written into recordings)."""
        return self.offered or self.qos

    def resolved(self, node_name=NODE_NAME, namespace="/"):
        """Return the absolute topic name for a node ``node_name`` in ``namespace``."""
        return resolve(self.name, node_name, namespace)


def resolve(name, node_name=NODE_NAME, namespace="/"):
    """Absolute name of ``name``: ``~/x`` -> ``/ns/node/x``, ``x`` -> ``/ns/x``, ``/x`` as is."""
    ns = "/" + namespace.strip("/") if namespace.strip("/") else ""
    if name.startswith("~/"):
        return f"{ns}/{node_name}/{name[2:]}"
    if name.startswith("/"):
        return name
    return f"{ns}/{name}"


LATCHED = QosSpec(reliability="reliable", durability="transient_local", depth=1)
DEFAULT = QosSpec()  # rclpy's default publisher profile (reliable, volatile, keep_last 10)
COMMANDS_IN = QosSpec(reliability="best_effort", durability="volatile", depth=10)  # takes any publisher

MESH = TopicSpec("mesh", "~/mesh", "visualization_msgs/msg/Marker", "out", LATCHED,
                 "TRIANGLE_LIST of the deformed render surface, per-vertex colours from color_by")
FRONT = TopicSpec("front", "~/front", "visualization_msgs/msg/Marker", "out", LATCHED,
                  "LINE_LIST of the front tets' edges, coloured by level")
FRONT_STATS = TopicSpec("front_stats", "~/front_stats", "diagnostic_msgs/msg/DiagnosticArray", "out",
                        DEFAULT, "every FrameStats field of the latest frame, rates, real-time factor, "
                                 "commands accepted/rejected")
FRONT_STATS_TYPED = TopicSpec("front_stats_typed", "~/front_stats_typed", "tet_adaptive_ros/msg/FrontStats",
                              "out", DEFAULT, "FrameStats of every frame as tet_adaptive_ros/msg/FrontStats "
                                              "(recordings only)", published=False)
COMMAND_LOG = TopicSpec("command_log", "~/command_log", "diagnostic_msgs/msg/DiagnosticArray", "out", DEFAULT,
                        "one status per command received: accepted (OK) or rejected (WARN) with the reason, "
                        "the frame it acted on and its wall receive time (recordings only)", published=False)
DIAGNOSTICS = TopicSpec("diagnostics", "/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", "out", DEFAULT,
                        "1 Hz status of the node")
CLOCK = TopicSpec("clock", "/clock", "rosgraph_msgs/msg/Clock", "out",
                  QosSpec(reliability="reliable", durability="volatile", depth=1),
                  "simulated time (publish_clock)")
WRENCH = TopicSpec("wrench", "~/wrench", "geometry_msgs/msg/WrenchStamped", "in", COMMANDS_IN,
                   "force [N] and torque [N m] on the handle named by header.frame_id", offered=DEFAULT)
CLICKED_POINT = TopicSpec("clicked_point", "/clicked_point", "geometry_msgs/msg/PointStamped", "in", COMMANDS_IN,
                          "poke the body at this point (RViz's Publish Point tool)", offered=DEFAULT)

OUTPUTS = (MESH, FRONT, FRONT_STATS, FRONT_STATS_TYPED, COMMAND_LOG, DIAGNOSTICS, CLOCK)
INPUTS = (WRENCH, CLICKED_POINT)
ALL = OUTPUTS + INPUTS
BY_KEY = {t.key: t for t in ALL}

# what a session recording holds (node or headless): inputs, outputs and the command log
RECORDED = (WRENCH, CLICKED_POINT, COMMAND_LOG, MESH, FRONT_STATS, FRONT_STATS_TYPED, CLOCK)
