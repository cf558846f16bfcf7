"""Simulated time of a run of frames that spans resets or starts mid-session (ROS-free).

A frame's ``time`` is the simulator's clock at its end. A reset (the node's ``~/reset``, a
recorded ``reset`` event) takes that clock back to 0, and a recording started through the node's
``~/record`` while the simulation had already run starts wherever the clock was. The frames
therefore form **segments**: runs in which time increases, split wherever it does not (a reset).
A segment covers its first frame's period (one frame period before its first frame) to its last
frame, so the simulated time of the whole run is the sum of its segments' spans, not the last
frame's time.

:class:`Timeline` also gives the **session time** of every frame, a continuous axis for plots:
the first segment keeps its own times (a recording that starts at 0 is plotted against simulated
time as before, one started mid-session from where it started) and each later segment goes on
where the one before ended. :meth:`Timeline.lines` breaks plotted lines at the resets (a NaN
between segments), so no line joins the end of one segment to the start of the next.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np


def segment_starts(times):
    """Return the index of each segment's first frame (a new segment wherever time does not increase)."""
    t = np.asarray(times, dtype=float).reshape(-1)
    if not len(t):
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([[0], np.flatnonzero(t[1:] <= t[:-1]) + 1]).astype(np.int64)


@dataclass
class Timeline:
    """The segments of a run of frames and their continuous session time (see the module docstring)."""

    time: np.ndarray       # (n,) s, the frames' own simulated times
    periods: np.ndarray    # (n,) s, each frame's period: the simulated time it covered
    starts: np.ndarray     # (segments,) index of each segment's first frame
    shifts: np.ndarray     # (segments,) s added to a segment's own times to give session time

    @classmethod
    def of(cls, times, period):
        """Return the Timeline of frames with end times ``times`` [s] and frame ``period`` [s].

        ``period`` is one number, or (n,) per frame where the frame rate changed during the run
        (a node's ``sim_rate_hz``): a segment's first frame covers its own period before its time.
        """
        t = np.asarray(times, dtype=float).reshape(-1)
        periods = np.broadcast_to(np.asarray(period, dtype=float), t.shape).astype(float)
        starts = segment_starts(t)
        ends = np.append(starts[1:], len(t)) - 1
        shifts = np.zeros(len(starts))
        for k in range(1, len(starts)):
            end_before = t[ends[k - 1]] + shifts[k - 1]                  # session time the segment before ended at
            shifts[k] = end_before - (t[starts[k]] - periods[starts[k]])  # this one starts there
        return cls(time=t, periods=periods, starts=starts, shifts=shifts)

    @property
    def n_segments(self):
        """Return the number of segments (0 without frames)."""
        return len(self.starts)

    @property
    def resets(self):
        """Return the number of resets: the splits between segments."""
        return max(self.n_segments - 1, 0)

    # segment and session are computed once, on first use: plotting reads them for every line
    @cached_property
    def segment(self):
        """Return the segment index of every frame, (n,)."""
        seg = np.zeros(len(self.time), dtype=np.int64)
        for k, i in enumerate(self.starts[1:], start=1):
            seg[i:] = k
        return seg

    @cached_property
    def session(self):
        """Return every frame's session time [s], (n,): its own time continued across resets."""
        return self.time + self.shifts[self.segment] if len(self.time) else self.time.copy()

    @property
    def spans(self):
        """Return ``[(first s, last s)]`` of each segment in its own time (one period before its first frame)."""
        ends = np.append(self.starts[1:], len(self.time)) - 1
        return [(float(self.time[i] - self.periods[i]), float(self.time[j])) for i, j in zip(self.starts, ends)]

    @property
    def simulated_s(self):
        """Return the simulated time the frames covered [s]: the sum of the segments' spans."""
        return float(sum(b - a for a, b in self.spans))

    @property
    def start_s(self):
        """Return the simulated time the run started at [s] (0 unless started mid-session)."""
        return float(self.time[0] - self.periods[0]) if len(self.time) else 0.0

    @property
    def reset_times(self):
        """Return the session time of each reset [s]: where each later segment starts."""
        return [float(self.time[i] - self.periods[i] + self.shifts[k]) for k, i in enumerate(self.starts) if k]

    def lines(self, values, x=None):
        """Return ``(x, y)`` to plot ``values`` (n,) against session time (or ``x``), NaN between segments."""
        x = self.session if x is None else np.asarray(x, dtype=float)
        y = np.asarray(values, dtype=float)
        cut = self.starts[1:]
        return np.insert(x, cut, np.nan), np.insert(y, cut, np.nan)

    def place(self, times, segments):
        """Return the session time of events at their own ``times`` [s] in the ``segments`` they happened in."""
        seg = np.clip(np.asarray(segments, dtype=np.int64), 0, max(self.n_segments - 1, 0))
        t = np.asarray(times, dtype=float)
        return t + self.shifts[seg] if self.n_segments else t
