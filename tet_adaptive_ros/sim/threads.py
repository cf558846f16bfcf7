"""How many numba threads the substep loop uses: chosen and re-checked at run time by measuring.

Every pass of a substep of :func:`~tet_adaptive_ros.sim.kernels.advance` waits for all its
tasks before the next starts. On a machine where another process holds a core, the thread that
shares it is descheduled for a time slice at a time, and a pass waits for a task it holds (its
unclaimed tasks go to the other threads): two threads can then run slower than one. How much a
second thread gains on a quiet machine depends on the front too (fronts under
``kernels.THREADS_MIN_FRONT_TETS`` do not pay for the waits and are never tried on more
threads). So :class:`ThreadPolicy` measures instead
of guessing. It steps with one thread count (``current``) and, every so often, steps a short
slice at the end of a frame with the other (about ``probe_fraction`` of the frame, in pieces
of whole steps of the slowest class): one step that wakes the other count's threads (an idle
vCPU, cold caches: not measured), then a reference piece with the current count and a probe
piece of the same size with the other, and compares the cost per tet update of the two pieces:
pieces of equal size carry the same per-call cost (numba's argument unboxing, packing the
state: 15-90 us), which a comparison with the frame's long slices counted against the probe
(it kept the liver and the bunny on one thread, at 0.78x and 0.80x of their two-thread speed).
A probe whose warming step is clearly losing (``warm_abort_factor``: a busy core makes it
5-200x dearer, where waking idle threads costs a quiet one 1.5-4x) or whose measured piece is
(``abort_factor``) stops there; the very first slice of a count (which starts numba's thread
pool: 6x on the paper's box) stops a probe too, but decides nothing, and the next frame probes
again (taken as a loss, it kept two threads off the box's adaptive front for 4 s, at 1.7x the
cost per update). The policy switches
when the other count is clearly cheaper (more threads must win by ``margin``, in two probes in
a row) and probes less often while the answer holds: the interval doubles up to
``max_interval_narrow_s`` after a probe that lost narrowly (it may have met noise), and
quadruples up to ``max_interval_s`` after one that lost by far (a busy core, where every probe
costs frames). While more than one thread is in use a frame is stepped in a few slices, and
``stall_slices`` slices in a row that cost ``stall_factor`` times the recent cost (a core was
taken) send the rest of the frame and the frames after it to one thread at once.

None of this changes results: the kernel sums forces in a fixed chunk order whatever the
thread count, and a frame sliced at steps of the slowest class gives the same bits as one call.
"""

from __future__ import annotations

from dataclasses import dataclass, field


MAIN, REF, PROBE = 0, 1, 2  # kinds of slice: the frame's own, a probe's reference piece, a probe piece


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
    stall_factor: float = 2.0          # slices this much dearer than the recent cost: back to 1
    # that many in a row: on these VMs a single slice meets a host hiccup now and then, and
    # one was enough to send the quiet liver and bunny back to one thread about once a second
    stall_slices: int = 2
    abort_factor: float = 2.0          # a probe piece this much dearer than the current: stop it
    warm_abort_factor: float = 4.0     # the same for the warming step, which also wakes the idle threads
    probe_fraction: float = 0.25       # of a frame's steps, its warming step included (and a reference piece)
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
    _plan: list = field(default_factory=list)      # [(substeps, threads, kind)]: kind MAIN, REF or PROBE
    _probe: int = 0
    _frame_cost: dict = field(default_factory=dict)  # threads -> (s, updates) of this frame
    _pair_cost: dict = field(default_factory=dict)   # REF / PROBE -> (s, updates) of this frame's pieces
    _seen: set = field(default_factory=set)
    _probe_started: bool = False
    _dear: int = 0                                    # main slices in a row above stall_factor
    _confirmed: bool = False                          # the last probe found more threads cheaper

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
        self._pair_cost = {}
        self._probe = 0
        self._probe_started = False
        if self.threads or cap == 1 or not parallel_possible:
            self._plan = [(n_sub, min(self.threads, cap) if self.threads else 1, MAIN)]
            return
        self.current = min(self.current, cap)
        other = 1 if self.current > 1 else cap
        steps = n_sub // period
        probe = 0   # the measured probe steps (as many again in the reference piece)
        warm = 0    # one step with the other count first: wakes its threads, detects a busy core
        self._since_probe += 1
        # not before the current count has a cost to stop a losing probe against (a new
        # simulator's first frame: a busy core made such a probe cost 37 frames at 150x)
        if self._since_probe >= self._interval and self.current in self.cost:
            if steps >= 3:
                warm = 1
                probe = max(1, min((steps - 1) // 2, int(round(steps * self.probe_fraction)) - 1))
                steps -= warm + 2 * probe
            else:  # a frame of one or two steps: all of it, against the count's recent cost
                probe = steps
                steps = 0
            self._probe = other
            self._since_probe = 0
            self.probes += 1
        plan = []
        parts = max(1, min(self.slices_when_parallel if self.current > 1 else 1, steps))
        for j in range(parts if steps else 0):
            k = (steps * (j + 1)) // parts - (steps * j) // parts
            plan.append((k * period, self.current, MAIN))
        # the probe goes last, on a state the frame's other slices left warm in cache: the warming
        # step, then a reference piece with the current count and the probe piece of its size
        if warm:
            plan += [(warm * period, other, PROBE), (probe * period, self.current, REF),
                     (probe * period, other, PROBE)]
        elif probe:
            plan.append((probe * period, other, PROBE))
        self._plan = plan

    def next_slice(self):
        """Return ``(substeps, threads)`` of the next slice, or None when the frame is done."""
        if not self._plan:
            return None
        n, k, _ = self._plan[0]
        return n, k

    def record(self, threads, seconds, tet_updates):
        """Account for the slice just stepped: ``seconds`` of wall time for ``tet_updates`` tet updates."""
        n, _, kind = self._plan.pop(0)
        if self.threads or tet_updates <= 0:
            return
        c = seconds / tet_updates
        more_probe = any(k == PROBE for _, _, k in self._plan)
        if threads not in self._seen:
            # the first slice of a count pays one-time costs (loading the kernels, starting the
            # thread pool): not a measurement, but a probe that dear still stops (a busy core
            # made the node body's first probe, unstopped, cost 36 frames)
            self._seen.add(threads)
            if kind == PROBE and more_probe and self._too_dear(c, self.warm_abort_factor):
                self._stop_probe()  # unmeasured: the frame's end probes again next frame
            return
        # the first probe piece wakes the other count's threads (an idle vCPU, cold caches: on
        # the liver 1.4x the cost of the pieces after it), so it is not measured when others follow
        warming = kind == PROBE and not self._probe_started and more_probe
        if kind == PROBE:
            self._probe_started = True
        # the frame's own slices and the probe's pieces are kept apart: a short piece carries a
        # kernel call's fixed cost, and compared with long slices it reads as dearer per update
        costs = self._frame_cost if kind == MAIN else self._pair_cost
        key = threads if kind == MAIN else kind
        if not warming:
            s, u = costs.get(key, (0.0, 0))
            costs[key] = (s + seconds, u + tet_updates)
        if kind == REF:
            return
        if kind == PROBE:
            if more_probe and self._too_dear(c, self.warm_abort_factor if warming else self.abort_factor):
                self._abort_probe(seconds, tet_updates)
            return
        ref = self.cost.get(threads)
        dear = threads > 1 and ref is not None and c > self.stall_factor * ref
        self._dear = self._dear + 1 if dear else 0
        if self._dear >= self.stall_slices:
            # a core was taken: the rest of this frame and the frames after it on one thread
            self._dear = 0
            self.stalls += 1
            self.current = 1
            self._probe = 0
            self._plan = [(m, 1, MAIN) for m, _, _ in self._plan]
            self._since_probe = 0
            self._interval = self._frames(self.probe_interval_s)

    def _too_dear(self, c, factor):
        """Tell whether a probe piece at ``c`` s per update is clearly losing (``factor`` over the reference)."""
        rs, ru = self._pair_cost.get(REF, (0.0, 0))
        ref = rs / ru if ru else self.cost.get(self.current)
        return ref is not None and c > factor * ref

    def _abort_probe(self, seconds, tet_updates):
        """Step the rest of the probe with the current count; this piece is its measurement (a busy core)."""
        self._pair_cost[PROBE] = (seconds, tet_updates)
        self._stop_probe()

    def _stop_probe(self):
        """Step the rest of the probe with the current count (counted as an aborted probe)."""
        self.aborted_probes += 1
        self._plan = [(m, self.current, MAIN) for m, _, _ in self._plan]

    def end_frame(self):
        """Fold the frame's measurements in and choose the thread count of the next frames."""
        if self.threads:
            return
        if self._frame_cost:
            main = max(self._frame_cost, key=lambda k: self._frame_cost[k][1])
            self.frames[main] = self.frames.get(main, 0) + 1
        c_cur_old = self.cost.get(self.current)
        measured = {k: s / u for k, (s, u) in self._frame_cost.items()}
        for k, c in measured.items():
            self._fold(k, c)
        alt, cur = self._probe, self.current
        if not alt or alt == cur:
            return
        if PROBE not in self._pair_cost:
            # the probe could not decide: its pieces were the count's first slices (not a
            # measurement). Probe again next frame, not one interval later: a new simulator's
            # first probe is such a frame, and it kept two threads off the first 0.25 s of
            # every run (the pushed bunny's full front: 84 ns per update instead of 41)
            self._since_probe = self._interval
            return
        ps, pu = self._pair_cost[PROBE]
        c_alt = ps / pu
        if REF in self._pair_cost:  # like with like: the reference pieces of the probe's size
            rs, ru = self._pair_cost[REF]
            c_cur = rs / ru
        else:  # a frame of one step, all probe: against the current count's recent cost
            c_cur = measured.get(cur, c_cur_old)
        if alt not in self.cost:
            self._fold(alt, c_alt)
        if c_cur is None:
            self._since_probe = self._interval
            return
        c_few, c_many = (c_alt, c_cur) if alt < cur else (c_cur, c_alt)
        best = max(alt, cur) if c_many < (1.0 - self.margin) * c_few else min(alt, cur)
        if best > cur and not self._confirmed:
            # more threads only on a second win in a row: on a busy core a probe piece can fall in
            # a time slice the other process left free, and each wrong switch costs stalled slices
            self._confirmed = True
            self._since_probe = self._interval
            return
        self._confirmed = False
        if best != cur:
            self.current = best
            self.switches += 1
            self._interval = self._frames(self.probe_interval_s)
            # the stall check compares the new count's slices with this; a probe piece's cost
            # includes a call's fixed cost, so it errs high (no false stall)
            self._fold(alt, c_alt)
        else:
            far = c_alt > self.abort_factor * c_cur
            cap = self.max_interval_s if far else self.max_interval_narrow_s
            self._interval = min((4 if far else 2) * self._interval, self._frames(cap))

    def _fold(self, threads, c):
        old = self.cost.get(threads)
        # the latest measurement counts most: the front and the machine both change
        self.cost[threads] = c if old is None else 0.5 * (old + c)

    def summary(self):
        """Return a JSON-able account of the choices (costs in ns per tet update)."""
        return {"mode": "fixed" if self.threads else "measured", "current": self.current,
                "frames": {str(k): v for k, v in sorted(self.frames.items())}, "probes": self.probes,
                "aborted_probes": self.aborted_probes, "switches": self.switches, "stalls": self.stalls,
                "ns_per_tet_update": {str(k): 1e9 * v for k, v in sorted(self.cost.items())}}
