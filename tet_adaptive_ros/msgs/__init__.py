"""ROS-free ROS 2 messages: CDR encoders/decoders (numpy) and the shipped definitions.

The node publishes the encoders' bytes with ``publisher.publish(data)``; the MCAP recorder writes
the same bytes, with :func:`schema_text` as the schema, without any ROS install.
"""

from .cdr import (
    CDR_LE_HEADER, MarkerEncoder, decode_diagnostic_array, decode_front_stats, decode_marker_arrays,
    decode_point_stamped, decode_wrench_stamped, encode_clock,
    encode_diagnostic_array, encode_front_stats, encode_point_stamped, encode_wrench_stamped,
    front_stats_fields, ns_to_stamp, stamp, stamp_to_ns, time_to_ns)
from .schema import ROOT_TYPES, msg_text, schema_data, schema_text

__all__ = [
    "CDR_LE_HEADER", "MarkerEncoder", "ROOT_TYPES", "decode_diagnostic_array", "decode_front_stats",
    "decode_marker_arrays", "decode_point_stamped", "decode_wrench_stamped",
    "encode_clock", "encode_diagnostic_array", "encode_front_stats", "encode_point_stamped",
    "encode_wrench_stamped", "front_stats_fields", "msg_text", "ns_to_stamp", "schema_data",
    "schema_text", "stamp", "stamp_to_ns", "time_to_ns",
]
