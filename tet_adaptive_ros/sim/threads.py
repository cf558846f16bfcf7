"""How many numba threads the substep loop uses: chosen and re-checked at run time by measuring.

Every substep of :func:`~tet_adaptive_ros.sim.kernels.advance` ends in a fork/join over the
numba threads. On a machine where another process holds a core, the thread that shares it is
descheduled for a time slice at a time and every join waits for it: two threads then run many
times slower than one. How much a second thread gains on a quiet machine depends on the front
too (a few hundred tets do not pay for a fork/join). So :class:`ThreadPolicy` measures instead
of guessing. It steps with one thread count (``current``) and, every so often, steps a short
slice at the end of a frame with the other (about ``probe_fraction`` of the frame, in pieces
of whole steps of the slowest class), comparing the cost per tet update of the two in the
same frame. A probe that is clearly losing stops after its first piece. The policy switches
when the other count is clearly cheaper (more threads must win by ``margin``) and probes less
often while the answer holds: the interval doubles up to ``max_interval_narrow_s`` after a probe
that lost narrowly (it may have met noise), and quadruples up to ``max_interval_s`` after one
that lost by far (a busy core, where every probe costs frames). While more than one thread is
in use a frame is stepped in a few slices, and a slice that costs ``stall_factor`` times the
recent cost (a core was taken) sends the rest of the frame and the frames after it to one
thread at once.

None of this changes results: the kernel sums forces in a fixed chunk order whatever the
thread count, and a frame sliced at steps of the slowest class gives the same bits as one call.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class ThreadPolicy:
    """Pick the thread count of each slice of a frame (see the module docstring).

    ``threads``: 0 chooses by measuring between 1 and the caller's numba thread count (the
    cap); ``k >= 1`` always uses ``min(k, cap)``. ``frame_rate`` [Hz] turns the intervals [s]
    into frames. Use: :meth:`begin_frame`, then :meth:`next_slice` / :meth:`record` until
    None, then :meth:`end_frame`.
    """

    threads: int = 0
    frame_rate: float = 60.0
    probe_interval_s: float = 0.25     # first re-check, and again after a switch or a stall
    # longest time between re-checks while the answer holds, after probes lost by far (a busy
    # core: two threads then cost 5-200x per update, so a probe costs frames) and after probes
    # lost narrowly (maybe noise: a burst on the host kept the pushed bunny on one thread for
    # 1.6 s of 2 s at 4 s, while two threads were 1.6x cheaper; at 1 s for all, --busy runs
    # kept 0.72-0.87 of their one-thread speed instead of 0.89-1.13)
    max_interval_s: float = 4.0
    max_interval_narrow_s: float = 1.0
    margin: float = 0.1                # more threads must be this much cheaper per tet update
    stall_factor: float = 2.0          # a slice this much dearer than the recent cost: back to 1
    abort_factor: float = 2.0          # a probe piece this much dearer than the current: stop it
    probe_fraction: float = 0.125      # of a frame's substeps
    probe_pieces: int = 4              # a probe in at most this many pieces (early stop)
    slices_when_parallel: int = 4      # a multi-thread frame in this many slices (stall checks)
    current: int = 1
    cost: dict = field(default_factory=dict)       # threads -> recent s per tet update
    frames: dict = field(default_factory=dict)     # threads -> frames stepped mostly with it
    probes: int = 0
    aborted_probes: int = 0
    switches: int = 0
    stalls: int = 0
    _interval: int = 1
    _since_probe: int = 0
    _plan: list = field(default_factory=list)      # [(substeps, threads, is_probe)]
    _probe: int = 0
    _frame_cost: dict = field(default_factory=dict)  # threads -> (s, updates) of this frame
    _seen: set = field(default_factory=set)

    def __post_init__(self):
        self.threads = int(self.threads)
        if self.threads < 0:
            raise ValueError("threads must be 0 (measure) or a positive count")
        self._interval = self._frames(self.probe_interval_s)
        self._since_probe = self._interval  # the first frame that can use threads probes them

    def _frames(self, seconds):
        return max(1, int(round(seconds * self.frame_rate)))

    def begin_frame(self, n_sub, period, cap, parallel_possible=True):
        """Plan a frame of ``n_sub`` fine substeps (a multiple of ``period``).

        ``cap`` is the caller's numba thread count; ``parallel_possible`` False means that no
        pass of this front runs in parallel (one thread then, nothing measured).
        """
        cap = max(1, int(cap))
        self._frame_cost = {}
        self._probe = 0
        if self.threads or cap == 1 or not parallel_possible:
            self._plan = [(n_sub, min(self.threads, cap) if self.threads else 1, False)]
            return
        self.current = min(self.current, cap)
        other = 1 if self.current > 1 else cap
        steps = n_sub // period
        probe = 0
        self._since_probe += 1
        if self._since_probe >= self._interval:
            probe = max(1, min(steps, int(round(steps * self.probe_fraction))))
            self._probe = other
            self._since_probe = 0
            self.probes += 1
            steps -= probe
        plan = []
        parts = max(1, min(self.slices_when_parallel if self.current > 1 else 1, steps))
        for j in range(parts if steps else 0):
            k = (steps * (j + 1)) // parts - (steps * j) // parts
            plan.append((k * period, self.current, False))
        # the probe goes last, on a state the frame's other slices left warm in cache
        pieces = max(1, min(self.probe_pieces, probe))
        for j in range(pieces if probe else 0):
            k = (probe * (j + 1)) // pieces - (probe * j) // pieces
            plan.append((k * period, other, True))
        self._plan = plan

    def next_slice(self):
        """Return ``(substeps, threads)`` of the next slice, or None when the frame is done."""
        if not self._plan:
            return None
        n, k, _ = self._plan[0]
        return n, k

    def record(self, threads, seconds, tet_updates):
        """Account for the slice just stepped: ``seconds`` of wall time for ``tet_updates`` tet updates."""
        n, _, is_probe = self._plan.pop(0)
        if self.threads or tet_updates <= 0:
            return
        if threads not in self._seen:
            # the first slice of a count pays one-time costs (loading the kernels, starting the
            # thread pool): not a measurement
            self._seen.add(threads)
            return
        c = seconds / tet_updates
        s, u = self._frame_cost.get(threads, (0.0, 0))
        self._frame_cost[threads] = (s + seconds, u + tet_updates)
        if is_probe:
            cs, cu = self._frame_cost.get(self.current, (0.0, 0))
            ref = cs / cu if cu else self.cost.get(self.current)
            if ref is not None and c > self.abort_factor * ref and any(p for _, _, p in self._plan):
                # clearly losing: the rest of the probe with the current count
                self.aborted_probes += 1
                self._plan = [(m, self.current, False) for m, _, _ in self._plan]
            return
        ref = self.cost.get(threads)
        if threads > 1 and ref is not None and c > self.stall_factor * ref:
            # a core was taken: the rest of this frame and the frames after it on one thread
            self.stalls += 1
            self.current = 1
            self._probe = 0
            self._plan = [(m, 1, False) for m, _, _ in self._plan]
            self._since_probe = 0
            self._interval = self._frames(self.probe_interval_s)

    def end_frame(self):
        """Fold the frame's measurements in and choose the thread count of the next frames."""
        if self.threads:
            return
        if not self._frame_cost:
            if self._probe:  # a probe frame of first slices only (see below)
                self._since_probe = self._interval
            return
        measured = {k: s / u for k, (s, u) in self._frame_cost.items()}
        main = max(self._frame_cost, key=lambda k: self._frame_cost[k][1])
        self.frames[main] = self.frames.get(main, 0) + 1
        c_cur_old = self.cost.get(self.current)
        for k, c in measured.items():
            old = self.cost.get(k)
            # the latest measurement counts most: the front and the machine both change
            self.cost[k] = c if old is None else 0.5 * (old + c)
        alt, cur = self._probe, self.current
        if not alt or alt == cur:
            return
        c_cur = measured.get(cur, c_cur_old)
        if alt not in measured or c_cur is None:
            # the probe could not decide: one of the two counts only ran its first slice (not a
            # measurement). Probe again next frame, not one interval later: a new simulator's
            # first probe is such a frame, and it kept two threads off the first 0.25 s of
            # every run (the pushed bunny's full front: 84 ns per update instead of 41)
            self._since_probe = self._interval
            return
        c_alt = measured[alt]
        c_few, c_many = (c_alt, c_cur) if alt < cur else (c_cur, c_alt)
        best = max(alt, cur) if c_many < (1.0 - self.margin) * c_few else min(alt, cur)
        if best != cur:
            self.current = best
            self.switches += 1
            self._interval = self._frames(self.probe_interval_s)
        else:
            far = c_alt > self.abort_factor * c_cur
            cap = self.max_interval_s if far else self.max_interval_narrow_s
            self._interval = min((4 if far else 2) * self._interval, self._frames(cap))

    def summary(self):
        """Return a JSON-able account of the choices (costs in ns per tet update)."""
        return {"mode": "fixed" if self.threads else "measured", "current": self.current,
                "frames": {str(k): v for k, v in sorted(self.frames.items())}, "probes": self.probes,
                "aborted_probes": self.aborted_probes, "switches": self.switches, "stalls": self.stalls,
                "ns_per_tet_update": {str(k): 1e9 * v for k, v in sorted(self.cost.items())}}
