"""Contact phase on the host side: broad-phase buffers, the sub-contact list with its margin, the
tangential-history double buffer and the launches of one contact step. No allocation and no host
read happen per step, so the step can be captured in a CUDA graph (the listing sits in a
conditional node); overflow and errors are flags checked by the Simulator."""
from __future__ import annotations

import contextlib

import numpy as np
import warp as wp

from .kernels import broad_phase as bp
from .kernels.contact import (N_ERR, Diagnostics, History, PairList, SlotList, contact_diagnostics,
                               edge_contact_forces, vertex_contact_forces)
from .kernels.contact_candidates import (EdgeListing, EdgeWork, ListFlags, StepGate, StepStart, begin_step,
                                         count_edge_pairs, emit_edge_work, finish_edge_listing, keep_vertex_list,
                                         list_may_cross, list_sub_contacts, planes_edge_pairs,
                                         planes_edge_pairs32, screen_vertex_entries,
                                         screen_vertex_entries32)
from .kernels.pair_cull import cull_pairs
from .launching import launch_loop, wave


FILTER_PRECISIONS = ("float64", "float32")  # CollisionPipeline(filter_precision=...)


class CollisionPipeline:
    """Broad phase + narrow phase + contact forces of one Model.

    skin: margin added to bounding spheres when listing pairs [m]; rebuild_interval: steps between
    list rebuilds (rebuilt sooner when a body moved more than skin/2); max_pairs_per_body: slots
    per body; vertex_candidates_per_body, edge_candidates_per_body: entries per body of the
    per-step sub-contact list (it holds the tangential history too; pool = N × each, per family);
    the edge one also sizes the edge-pair work lists (contact_candidates.EdgeWork: items, crossings).
    large_factor: bodies with a bounding radius above large_factor × the median are 'large'.
    list_margin [m]: the sub-contact list (the pairs kept by the cull, their vertex sub-contacts
    and candidate edges) is made with every exclusion test of a pair widened by the mean of its
    two bodies' list margins, and kept until a point of some body may have moved half its own
    margin (COM displacement + bounding radius × rotation angle), the pair list is rebuilt or a
    bond hands its pair over; each step then only tests edge pairs (exactly) and evaluates forces.
    Each body's margin is set as the list is made: twice the way its points go in list_horizon
    [s] at their speed then, within [list_margin, list_margin_max], so a moving body does not end
    the list for all (kernels/broad_phase.set_list_margins). Defaults: list_margin a tenth of the
    smallest dilation radius, list_margin_max the larger of list_margin and a quarter of the
    skin, list_horizon 0 (every body list_margin; the Simulator sets it from its step).
    concurrent: on a GPU, run the vertex family's kernels on a second stream beside the edge
    family's (contact()). filter_precision: the arithmetic of the per-step filters' plane tests
    (the planes pass and the vertex screen), "float64" or "float32" (kernels/planes_float32.py:
    they let through every sub-contact float64 does, and a few more, which the force kernels
    evaluate in float64 and find not touching; the state is float64's either way).
    """

    def __init__(self, model, state, skin: float, rebuild_interval: int = 100, max_pairs_per_body: int = 48,
                 vertex_candidates_per_body: int = 32, edge_candidates_per_body: int = 32,
                 large_factor: float = 4.0, list_margin: float | None = None, list_margin_max: float | None = None,
                 list_horizon: float = 0.0, concurrent: bool = True, filter_precision: str = "float64"):
        self.model = model
        dev = model.device
        if filter_precision not in FILTER_PRECISIONS:
            raise ValueError(f"filter_precision = {filter_precision!r}: must be one of {FILTER_PRECISIONS}")
        self.filter_precision = filter_precision
        f32 = filter_precision == "float32"
        self.planes_pass = planes_edge_pairs32 if f32 else planes_edge_pairs
        self.screen = screen_vertex_entries32 if f32 else screen_vertex_entries
        n = model.n_bodies
        self.skin = float(skin)
        radii = model.geometry.radius.numpy()
        self.list_margin = float(list_margin if list_margin is not None else 0.1 * radii.min())
        if not (self.list_margin >= 0.0 and np.isfinite(self.list_margin)):
            raise ValueError(f"list_margin = {list_margin!r}: must be a finite length >= 0 [m]")
        self.list_margin_max = float(list_margin_max if list_margin_max is not None
                                     else max(self.list_margin, 0.25 * self.skin))
        if not (self.list_margin_max >= self.list_margin and np.isfinite(self.list_margin_max)):
            raise ValueError(f"list_margin_max = {list_margin_max!r}: must be a finite length >= list_margin "
                             f"({self.list_margin:.3g} m)")
        self.list_horizon = float(list_horizon)
        if not (self.list_horizon >= 0.0 and np.isfinite(self.list_horizon)):
            raise ValueError(f"list_horizon = {list_horizon!r}: must be a finite time >= 0 [s]")
        self.interval = int(rebuild_interval)
        self.M = int(max_pairs_per_body)
        bounds = model.bounds
        median = float(np.median(bounds))
        large = bounds > large_factor * median
        self.large_ids_host = np.flatnonzero(large).astype(np.int32)
        self.large_ids = wp.array(self.large_ids_host, dtype=wp.int32, device=dev)
        self.large_bound = wp.array(np.where(large, bounds, 0.0), dtype=wp.float64, device=dev)
        small = ~large
        self.small_bound_max = float(bounds[small].max()) if small.any() else float(bounds.max())
        self.cell = 2.0 * self.small_bound_max + self.skin
        x = state.x.numpy()
        xs = x[small] if small.any() else x
        ext = xs.max(axis=0) - xs.min(axis=0)
        dims = np.maximum(1, np.ceil(ext / self.cell).astype(int) + 2)
        budget = max(64, 8 * n)  # cells: keep aliasing low without a huge table
        while np.prod(dims) > budget:
            dims = np.maximum(1, (dims * 0.8).astype(int))
        self.grid = wp.HashGrid(int(dims[0]), int(dims[1]), int(dims[2]), device=dev, dtype=wp.float64)
        self.grid.reserve(n)
        self.grid_dims = tuple(int(d) for d in dims)

        def pairlist():
            p = PairList()
            p.max_per_body = self.M
            p.count = wp.zeros(n, dtype=wp.int32, device=dev)
            p.other = wp.zeros(n * self.M, dtype=wp.int32, device=dev)
            p.bond = wp.full(n * self.M, -1, dtype=wp.int32, device=dev)
            return p

        self.pairs, self.pairs_new = pairlist(), pairlist()
        v_cap = max(64, int(vertex_candidates_per_body) * n)
        e_cap = max(64, int(edge_candidates_per_body) * n)

        e_prev = wp.full(e_cap, -1, dtype=wp.int32, device=dev)  # a pass's scratch: one array for both sides

        def history(pool: bool = True):
            h = History()
            for name in ("v_start", "v_count"):
                setattr(h, name, wp.zeros(n * self.M, dtype=wp.int32, device=dev))
            h.e_head = wp.full(n * self.M, -1, dtype=wp.int32, device=dev)
            h.stiff = wp.zeros(n * self.M, dtype=wp.float64, device=dev)
            size = v_cap + e_cap if pool else 1
            h.slot = wp.zeros(size, dtype=wp.int32, device=dev)
            h.feature = wp.zeros(size, dtype=wp.int32, device=dev)
            h.slip = wp.zeros(size, dtype=wp.vec3d, device=dev)
            h.used = wp.zeros(3, dtype=wp.int32, device=dev)
            for name in ("screened", "screened_prev", "screened_hint"):
                setattr(h, name, wp.zeros(v_cap if pool else 1, dtype=wp.int32, device=dev))
            h.hint = wp.full(size, -1, dtype=wp.int32, device=dev)
            h.e_next = wp.full(e_cap if pool else 1, -1, dtype=wp.int32, device=dev)
            h.e_prev = e_prev
            h.v_cap = v_cap
            return h

        self.hist = [history(), history()]
        self.parity = 0
        def slot_list():
            s = SlotList()
            s.slot = wp.zeros(n * self.M, dtype=wp.int32, device=dev)
            s.n = wp.zeros(1, dtype=wp.int32, device=dev)
            return s

        self.listed, self.touching = slot_list(), slot_list()  # occupied slots; slots the cull kept
        # one item per (kept pair, candidate edge of A), sized as the edge family; one crossing entry
        # per (item, edge of B that may cross or crosses), twice that
        self.edge_work = EdgeWork()
        for name in ("slot", "edge"):
            setattr(self.edge_work, name, wp.zeros(e_cap, dtype=wp.int32, device=dev))
        # the kept pairs that may cross fit it, or are not kept (contact_candidates.keep_pairs)
        self.edge_work.cross_edge = wp.zeros(2 * e_cap, dtype=wp.int32, device=dev)
        self.edge_work.cross_entry = wp.full(2 * e_cap, -1, dtype=wp.int32, device=dev)
        self.edge_work.may_cross = wp.zeros(e_cap, dtype=wp.uint64, device=dev)
        self.edge_work.kept = wp.zeros(1, dtype=wp.int32, device=dev)
        self.edge_work.live = SlotList()
        self.edge_work.live.slot = wp.zeros(e_cap, dtype=wp.int32, device=dev)
        self.edge_work.live.n = wp.zeros(1, dtype=wp.int32, device=dev)
        self.edge_listing = EdgeListing()
        self.edge_listing.near_b = wp.zeros(n * self.M, dtype=wp.uint64, device=dev)
        self.edge_listing.tally = wp.zeros(3, dtype=wp.int32, device=dev)
        self.edge_work.n = wp.zeros(1, dtype=wp.int32, device=dev)
        self.edge_work.crossing = SlotList()
        self.edge_work.crossing.slot = wp.zeros(2 * e_cap, dtype=wp.int32, device=dev)
        self.edge_work.crossing.n = wp.zeros(1, dtype=wp.int32, device=dev)
        self.carried = history(pool=False)  # per-slot history under the new pair list, during a rebuild
        self.motion = bp.Motion()
        self.motion.x_pairs = wp.zeros_like(state.x)
        self.motion.q_pairs = wp.zeros_like(state.q)
        self.motion.large_bound = self.large_bound
        self.motion.half_skin = 0.5 * self.skin
        self.motion.skin_used = wp.zeros(1, dtype=wp.int32, device=dev)
        self.motion.x_list = wp.zeros_like(state.x)
        self.motion.q_list = wp.zeros_like(state.q)
        self.motion.bound = wp.array(bounds, dtype=wp.float64, device=dev)
        self.motion.margin = wp.full(n, self.list_margin, dtype=wp.float64, device=dev)
        self.list_due = wp.ones(1, dtype=wp.int32, device=dev)  # make the sub-contact list this step
        self.lists_made = wp.zeros(1, dtype=wp.int32, device=dev)
        self.flags = ListFlags()
        self.flags.list_due, self.flags.lists_made = self.list_due, self.lists_made
        self.flags.keep_due = wp.zeros(1, dtype=wp.int32, device=dev)  # copy last step's list into this step's side
        self.flags.either = wp.zeros(1, dtype=wp.int32, device=dev)
        self.steps_since = wp.zeros(1, dtype=wp.int32, device=dev)
        self.cond = wp.zeros(1, dtype=wp.int32, device=dev)  # rebuild the pair list (Motion.rebuild)
        self.motion.rebuild, self.motion.steps_since, self.motion.interval = self.cond, self.steps_since, self.interval
        self.motion.list_due = self.list_due
        self.errors = wp.zeros(N_ERR, dtype=wp.int32, device=dev)
        self.never = wp.zeros(1, dtype=wp.int32, device=dev)  # the halt flag of steps that always run (contact)
        self.ungated = self.step_gate(self.never, self.never, -1, True)  # a step that runs: direct, or a pass alone
        self.pass_start = self.step_start(state.f, state.t, wp.zeros(2, dtype=wp.int32, device=dev))
        self.diagnostics_on = False
        self.diag = Diagnostics()
        self.diag.count = wp.zeros(1, dtype=wp.int32, device=dev)
        self.diag.depth = wp.zeros(1, dtype=wp.float64, device=dev)
        self.diag.normal = wp.zeros(1, dtype=wp.vec3d, device=dev)
        self.diag.energy = wp.zeros(1, dtype=wp.float64, device=dev)
        self.adjacency = model.extras.get("bond_adjacency") or self._empty_adjacency(n)
        self.bond_intact = model.extras.get("bond_intact") or wp.zeros(1, dtype=wp.int32, device=dev)
        self.handover = bp.ContactHandover()  # the bond kernel lists the pair of a bond that fully failed
        self.handover.bond_slot = wp.full(self.bond_intact.shape[0], -1, dtype=wp.int32, device=dev)
        self.handover.listed = self.listed
        self.handover.list_due = self.list_due
        self.n_rebuilds = 0
        # the vertex family's stream beside the edge family's (CUDA; in a captured graph, a branch),
        # and the event after its screen, which the edge forces wait for (the stiffness sums zeroed)
        self.vertex_stream = wp.Stream(dev) if wp.get_device(dev).is_cuda and concurrent else None
        self.screened = wp.Event(dev) if self.vertex_stream is not None else None

    def _empty_adjacency(self, n):
        a = bp.BondAdjacency()
        dev = self.model.device
        a.start = wp.zeros(n, dtype=wp.int32, device=dev)
        a.count = wp.zeros(n, dtype=wp.int32, device=dev)
        a.other = wp.zeros(1, dtype=wp.int32, device=dev)
        a.bond = wp.zeros(1, dtype=wp.int32, device=dev)
        return a

    def enable_diagnostics(self) -> None:
        """Per-slot narrow-phase output (count, deepest overlap, its normal, elastic energy) after each step."""
        n = self.model.n_bodies * self.M
        dev = self.model.device
        self.diagnostics_on = True
        self.diag.count = wp.zeros(n, dtype=wp.int32, device=dev)
        self.diag.depth = wp.zeros(n, dtype=wp.float64, device=dev)
        self.diag.normal = wp.zeros(n, dtype=wp.vec3d, device=dev)
        self.diag.energy = wp.zeros(n, dtype=wp.float64, device=dev)

    def rebuild(self, state, bodies) -> None:
        """Rebuild the pair list now (launches only; capturable)."""
        dev = self.model.device
        self.grid.build(state.x, self.cell)
        n = self.model.n_bodies
        wp.launch(bp.build_pairs, n, [self.grid.id, self.model.geometry, bodies, self.large_ids, self.large_bound,
                                      self.small_bound_max, self.skin, self.adjacency, self.pairs_new, self.errors],
                  device=dev)
        h = self.hist[self.parity]
        wp.launch(bp.carry_history, n * self.M, [self.pairs, self.pairs_new, h, self.carried], device=dev)
        for name in ("v_start", "v_count", "e_head", "stiff"):
            wp.copy(getattr(h, name), getattr(self.carried, name))
        self.hist[1 - self.parity].e_head.fill_(-1)  # its lists are under the old slots: the next step writes that side
        for name in ("count", "other", "bond"):
            wp.copy(getattr(self.pairs, name), getattr(self.pairs_new, name))
        self.relist()
        self.list_due.fill_(1)  # the slots changed: the sub-contact list is made again
        wp.copy(self.motion.x_pairs, state.x)
        wp.copy(self.motion.q_pairs, state.q)
        self.motion.skin_used.zero_()
        self.steps_since.zero_()
        self.cond.zero_()  # raised by the motion check (broad_phase.check_motion) until a rebuild

    def relist(self) -> None:
        """Rebuild the compact list of occupied slots from the pair list, bonded pairs left out
        (after a rebuild, or after the pair list was written from outside: a restart, a test)."""
        self.listed.n.zero_()
        self.handover.bond_slot.fill_(-1)
        wp.launch(bp.list_slots, self.model.n_bodies, [self.pairs, self.bond_intact, self.handover],
                  device=self.model.device)

    def update_pairs(self, state, bodies, conditional_rebuild: bool = True, check: bool = True) -> None:
        """When check, the motion check of the poses as they are (broad_phase.moved_too_far): flag
        a rebuild (device-side) when a body moved more than skin/2 and a new sub-contact list when
        a body may have moved half the list margin; then rebuild right away when
        conditional_rebuild and a rebuild is flagged (else the caller rebuilds on the flag). Each
        step's integration checks the poses it writes and counts the steps toward the interval;
        the check here is for where the host hands the run back to the device, whose poses may
        have been set from outside (simulator.Simulator)."""
        dev = self.model.device
        if check:
            wp.launch(bp.moved_too_far, self.model.n_bodies, [state.x, state.q, self.motion], device=dev)
        if conditional_rebuild:
            wp.capture_if(self.cond, on_true=lambda: self.rebuild(state, bodies))

    @staticmethod
    @contextlib.contextmanager
    def _on(side):
        """Launches in the block go to `side`; without a side stream they stay on the current one."""
        if side is None:
            yield
            return
        with wp.ScopedStream(side, sync_enter=False):
            yield

    def _launch(self, kernel, capacity, args):
        """A looping kernel (launching.launch_loop) over at most capacity items, in one wave
        (launching.wave: on a GPU the threads it holds at once, on the CPU one)."""
        w = wave(kernel, self.model.device)
        launch_loop(kernel, capacity, args, self.model.device, w.threads, w.block)

    def list_contacts(self, bodies) -> None:
        """Make the sub-contact list (launches only): the bodies' list margins from their speeds,
        the cull and the candidate listing with them, into this step's side of the double buffer,
        the edge pairs that may cross while the list is kept (list_may_cross), kept as crossing
        pairs or left to each step's count (emit_edge_work, finish_edge_listing); the reference
        poses of the motion check."""
        geom = self.model.geometry
        h_out = self.hist[1 - self.parity]
        h_out.used.zero_()
        self.touching.n.zero_()
        self.edge_work.n.zero_()
        margins = self.motion.margin
        wp.launch(bp.set_list_margins, self.model.n_bodies, [bodies.v, bodies.w, self.motion.bound, self.list_margin,
                                                             self.list_margin_max, self.list_horizon, margins],
                  device=self.model.device)
        pairs = self.model.n_bodies * self.M
        self._launch(cull_pairs, pairs, [geom, bodies, self.pairs, self.listed, margins, h_out, self.touching])
        self._launch(list_sub_contacts, pairs, [geom, bodies, self.pairs, self.touching, margins, h_out,
                                               self.edge_work, self.edge_listing, self.errors, self.flags])
        work = self.edge_work
        work.live.n.zero_()
        self.edge_listing.tally.zero_()
        work.kept.zero_()
        self._launch(list_may_cross, work.slot.shape[0],
                     [geom, bodies, self.pairs, work, self.edge_listing, self.motion])
        self._launch(emit_edge_work, work.slot.shape[0], [work, self.edge_listing, self.errors])
        wp.launch(finish_edge_listing, 1, [work], device=self.model.device)
        wp.copy(self.motion.x_list, bodies.x)
        wp.copy(self.motion.q_list, bodies.q)

    def _keep_list(self) -> None:
        """First in the step after the one that made the list: its vertex family and ranges into
        this step's side (keep_vertex_list lowers the flag)."""
        self._launch(keep_vertex_list, max(self.hist[0].v_cap, self.model.n_bodies * self.M),
                     [self.listed, self.hist[self.parity], self.hist[1 - self.parity], self.flags])

    def _keep_and_list(self, bodies) -> None:
        """The body of a step's list conditional: the keep of the last step's list, then the
        listing, each when flagged."""
        wp.capture_if(self.flags.keep_due, on_true=self._keep_list)
        wp.capture_if(self.list_due, on_true=lambda: self.list_contacts(bodies))

    @staticmethod
    def step_start(f, t, step) -> StepStart:
        """What the contact pass sets back: forces and torques [N], [N m] zeroed (by the screen),
        the step counter ([2] int32) advanced (by begin_step)."""
        out = StepStart()
        out.f, out.t, out.step = f, t, step
        return out

    def step_gate(self, halt, skip, step: int, lists: bool) -> StepGate:
        """The gate of a step (contact_candidates.StepGate): `step` >= 0 is its place in a captured
        block, whose begin_step sets `halt` ([1] int32) from the skin trigger, `skip` ([1] int32,
        the steps a launch passes over) and, unless `lists` (the step holds the listing's node and
        the edge-pair count), the list and keep flags and the count's live items; -1: a step not
        gated, whose kernels read `halt` as given."""
        g = StepGate()
        g.halt, g.skin_used, g.skip, g.step, g.lists = halt, self.motion.skin_used, skip, int(step), int(lists)
        return g

    def contact(self, bodies, law, gate: StepGate | None = None, start: StepStart | None = None) -> None:
        """Add this step's contact forces to the bodies; swaps the history buffers. The
        sub-contact list is made first when flagged; every step tests the listed crossing edge
        pairs exactly, screens the listed vertex sub-contacts and evaluates those that pass. On a
        GPU with `vertex_stream`, the vertex family (screen, then forces) runs beside the edge
        family (count, planes, forces); the edge forces wait for the screen, which zeroes the
        pairs' stiffness sums, and the two join before the step goes on.
        The listing and the keep of a list (its vertex family copied into the other side) sit in
        one conditional node, first in the pass, on the or of their flags (ListFlags), where the
        gate has `lists` (a gated step without it stops instead while either is due): a step that
        does neither pays for one node whose flag is down (5.0 µs on the H100,
        benchmarks/graph_nodes.py), where the keep in a conditional node of its own after the
        pass cost a second 5.0 µs. An if-else node holding the whole pass in each branch cost
        12.5 µs (docs/model-notes.md). Before it, begin_step (one thread) advances the step
        counter and empties the queues the pass fills; the screen zeroes the bodies' forces and
        torques, before every kernel that adds to them.
        gate: whether the step runs (StepGate; begin_step decides, and while its halt flag is up
        every kernel returns at once: a captured block's step after the skin trigger,
        simulator.Simulator); None: always.
        start: the forces to zero and the counter to advance (the simulator's step; None: the
        bodies' forces and a counter of the pipeline's own, for a pass run alone)."""
        gate = self.ungated if gate is None else gate
        halt = gate.halt
        start = self.pass_start if start is None else start
        geom = self.model.geometry
        h_in, h_out = self.hist[self.parity], self.hist[1 - self.parity]
        pairs = self.model.n_bodies * self.M
        wp.launch(begin_step, 1, [start, self.flags, h_out.used, self.edge_work, gate], device=self.model.device)
        if gate.lists:
            wp.capture_if(self.flags.either, on_true=lambda: self._keep_and_list(bodies))
        work = self.edge_work
        launch = self._launch
        side = self.vertex_stream
        main = wp.get_stream(self.model.device) if side is not None else None
        forces = [geom, bodies, law, self.pairs, h_in, h_out, halt]
        if side is not None:
            side.wait_stream(main)  # both families start after begin_step and the lists
        # the vertex family is captured first: with the edge family first the captured 1e4 step took
        # 83.8 µs against 71.7 on the H100 (docs/model-notes.md, thirtieth session)
        with self._on(side):
            launch(self.screen, max(h_out.v_cap, self.model.n_bodies),
                   [geom, bodies, self.pairs, self.touching, h_in, h_out, start, halt])
            if side is not None:
                side.record_event(self.screened)
            launch(vertex_contact_forces, h_out.v_cap, forces)
        if gate.lists:  # a step without it stops while the count has live items (step_stops)
            launch(count_edge_pairs, work.live.slot.shape[0], [geom, bodies, self.pairs, work, self.errors, halt])
        launch(self.planes_pass, work.cross_edge.shape[0],
               [geom, bodies, self.pairs, work, h_in, h_out, self.errors, halt])
        if side is not None:
            main.wait_event(self.screened)
        launch(edge_contact_forces, h_out.slot.shape[0] - h_out.v_cap, forces)
        if side is not None:
            main.wait_stream(side)
        if self.diagnostics_on:
            for a in (self.diag.count, self.diag.depth, self.diag.normal, self.diag.energy):
                a.zero_()
            launch(contact_diagnostics, pairs, [geom, bodies, law, self.pairs, self.touching, h_out, self.diag])
        self.parity = 1 - self.parity

    @property
    def capacity(self) -> dict:
        """Entries of the sub-contact list per family, and items of the edge-pair work list."""
        h = self.hist[0]
        return {"vertex": h.v_cap, "edge": h.slot.shape[0] - h.v_cap, "edge_work": self.edge_work.slot.shape[0]}

    def slot_history(self, slot: int) -> tuple[np.ndarray, np.ndarray]:
        """(features, slips) listed for a pair slot by the last contact pass (host copy, by feature):
        its vertex entries and its edge list."""
        h = self.hist[self.parity]
        feature, slip, e_next = h.feature.numpy(), h.slip.numpy(), h.e_next.numpy()
        v0 = int(h.v_start.numpy()[slot])
        entries = list(range(v0, v0 + int(h.v_count.numpy()[slot])))
        e = int(h.e_head.numpy()[slot])
        while e >= 0:
            entries.append(e)
            e = int(e_next[e - h.v_cap])
        feat, slips = feature[entries], slip[entries]
        order = np.argsort(feat)
        return feat[order], slips[order]

    def memory_bytes(self) -> int:
        n, M = self.model.n_bodies, self.M
        cap = self.hist[0].slot.shape[0]
        items = self.edge_work.slot.shape[0]
        # two pair lists, two history buffers (per slot 3 ints + stiffness; per entry slot, feature,
        # slip, hint; per vertex-family entry its screened index, previous entry and hint, per edge-family entry its next
        # entry), the previous entries of a pass's edge pairs (one array), the carry scratch, the two
        # slot lists, the edge-pair work lists (per item: slot, edge, the bits of B's edges that may
        # cross, a place in the live list, and two crossing entries of item and edge; per slot B's
        # candidate bits), the bonds' slots, the reference poses and bounds of the motion check
        v_cap = self.hist[0].v_cap
        return int(2 * (n * M * 8 + n * 4) + 2 * (n * M * 20 + cap * 36 + v_cap * 12 + (cap - v_cap) * 4) + (cap - v_cap) * 4
                   + n * M * 20 + 2 * n * M * 4 + items * 36 + n * M * 8 + self.handover.bond_slot.shape[0] * 4 + n * 120)
