"""A Simulator snapshot as bytes (``np.savez``).

This way a recording started mid-session can carry the state it starts from (attachment
``initial_state.npz``) and replay can restore it.
"""

from __future__ import annotations

import io
import json

import numpy as np

STATE_ATTACHMENT = "initial_state.npz"
_SPARSE = ("stress_offsets", "vertex_details")  # snapshot keys holding (ids, values) tables


def snapshot_to_bytes(snap):
    """Bytes of ``Simulator.snapshot()`` (arrays stored as npz members, the rest as JSON)."""
    arrays = {}
    meta = {}
    for key in ("positions", "velocities", "front_tets", "refined_at"):
        arrays[key] = np.asarray(snap[key])
    if "implicit_dv" in snap:  # the implicit integrator's warm start (replays stay bitwise)
        arrays["implicit_dv"] = np.asarray(snap["implicit_dv"])
    for key in _SPARSE:  # stress offsets and the vertex details they keep (replays stay bitwise)
        if key in snap:
            ids, values = snap[key]
            arrays[f"{key}_ids"] = np.asarray(ids, dtype=np.int32)
            arrays[f"{key}_values"] = np.asarray(values, dtype=np.float64)
    for group in ("handle_commands", "pending"):
        names = sorted(snap[group])
        meta[group] = names
        for i, name in enumerate(names):
            force, torque = snap[group][name]
            arrays[f"{group}_{i}"] = np.stack([np.asarray(force, float), np.asarray(torque, float)])
    names = sorted(snap.get("runtime_handles", {}))
    meta["runtime_handles"] = names
    for i, name in enumerate(names):
        arrays[f"runtime_handles_{i}"] = np.asarray(snap["runtime_handles"][name], dtype=np.int64)
    meta["body"] = str(snap.get("body", ""))  # the tree's content hash: restore refuses another body's state
    meta["time"] = repr(float(snap["time"]))
    meta["frame"] = int(snap["frame"])
    meta["totals"] = {k: (v.item() if hasattr(v, "item") else v) for k, v in snap["totals"].items()}
    arrays["meta"] = np.array(json.dumps(meta))
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def snapshot_from_bytes(data):
    """Inverse of :func:`snapshot_to_bytes`: a dict for ``Simulator.restore``."""
    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        snap = {k: z[k].copy() for k in ("positions", "velocities", "front_tets", "refined_at")}
        if "implicit_dv" in z.files:
            snap["implicit_dv"] = z["implicit_dv"].copy()
        for key in _SPARSE:  # older recordings have none: restore starts without them
            if f"{key}_ids" in z.files:
                snap[key] = (z[f"{key}_ids"].copy(), z[f"{key}_values"].copy())
        for group in ("handle_commands", "pending"):
            snap[group] = {}
            for i, name in enumerate(meta[group]):
                ft = z[f"{group}_{i}"]
                snap[group][name] = (ft[0].copy(), ft[1].copy())
        snap["runtime_handles"] = {name: z[f"runtime_handles_{i}"].copy()
                                   for i, name in enumerate(meta["runtime_handles"])}
    if meta.get("body"):  # older recordings have none
        snap["body"] = meta["body"]
    snap["time"] = float(meta["time"])
    snap["frame"] = int(meta["frame"])
    snap["totals"] = dict(meta["totals"])
    return snap
