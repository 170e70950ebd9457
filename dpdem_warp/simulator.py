"""The solver loop: a step assembled from the phases a scene switches on, run in blocks that are
captured in CUDA graphs on a GPU, with overflow and NaN checks once per block."""
from __future__ import annotations

import math
import warnings
from typing import Callable

import numpy as np
import warp as wp

from .collision import CollisionPipeline
from .kernels import contact as kc
from .kernels.block_control import report_block
from .kernels.integration import integrate_bodies
from .launching import launch_loop, spread
from .timestep import choose_time_step, contact_time_step


LISTING_STEPS = 2  # the first steps of a lean block, which hold the listing's conditional node and the edge-pair
# count (a rebuild between blocks asks for a list at the first step, which the second keeps); its later steps stop
# where either is due or the count has live items


class SimulationError(RuntimeError):
    """A run that cannot go on (NaN, buffer overflow); the message says where and what to change."""


class Simulator:
    """Advance a Model/State in time.

    dt: time step [s] (None: dt_factor × the stable limit); reference_speed: the largest impact
    speed the scene expects [m/s] (sets the contact stiffness used for the stable step);
    calibration_speed: speed at which the requested restitution is exact [m/s] (default the
    reference speed); skin [m] (default 0.2 × the largest small-body bounding radius);
    rebuild_interval: steps between pair-list rebuilds at most (a body past half the skin
    rebuilds it sooner, captured blocks included, so the interval only caps the list's age);
    list_margin, list_margin_max [m]: the least and the most list margin of a body; list_steps:
    steps a body's list margin is sized to last at its speed when the list is made (0: every
    body list_margin; collision.CollisionPipeline). Its default, 130, outlasts the default
    rebuild interval, so that in steady motion the list is made at the rebuilds alone: at 100
    the fastest bodies' margins ran out a step before each rebuild, and the list was made twice
    per interval (the settled 1e4 pile: 12 lists in 600 steps against 6; docs/model-notes.md).
    concurrent: on a GPU, the contact phase's vertex and edge families run on two streams
    (CollisionPipeline.contact). filter_precision: "float64" (default) or "float32", the per-step
    filters' plane tests (CollisionPipeline; the state is the same).
    Extra force phases (bonds, water) are objects with ``apply(sim)`` and optional
    ``time_step_limit(sim)``, launched after contacts each step.
    """

    def __init__(self, model, state, dt: float | None = None, dt_factor: float = 0.1,
                 reference_speed: float | None = None, calibration_speed: float | None = None,
                 skin: float | None = None, rebuild_interval: int = 100, max_pairs_per_body: int = 48,
                 vertex_candidates_per_body: int = 32, edge_candidates_per_body: int = 32, blend: float = 0.1,
                 list_margin: float | None = None, list_margin_max: float | None = None, list_steps: int = 130,
                 phases: list | None = None, use_graph: bool | None = None, block_steps: int = 50,
                 concurrent: bool = True, filter_precision: str = "float64"):
        self.model, self.state = model, state
        self.device = model.device
        self.phases = list(phases or [])
        v0 = max(float(np.abs(state.v.numpy()).max(initial=0.0)), 0.0)
        if reference_speed is None:
            x = state.x.numpy()
            height = float(x[:, 2].max() - x[:, 2].min()) if len(x) > 1 else 0.0
            reference_speed = max(1.0, v0, math.sqrt(2 * abs(model.gravity[2]) * height))
        self.reference_speed = float(reference_speed)
        self.calibration_speed = float(calibration_speed or self.reference_speed)
        limits = [contact_time_step(model, self.reference_speed)]
        limits += [p.time_step_limit(self) for p in self.phases if hasattr(p, "time_step_limit")]
        self.dt_stable = float(min(limits))
        self.dt = choose_time_step(self.dt_stable, dt, dt_factor)
        small = model.bounds[model.bounds <= 4.0 * np.median(model.bounds)]
        self.skin = float(skin if skin is not None else 0.2 * small.max())
        if not (isinstance(list_steps, (int, np.integer)) and list_steps >= 0):
            raise ValueError(f"list_steps = {list_steps!r}: must be an integer >= 0 (steps)")
        self.collision = CollisionPipeline(model, state, self.skin, rebuild_interval, max_pairs_per_body,
                                           vertex_candidates_per_body, edge_candidates_per_body,
                                           list_margin=list_margin, list_margin_max=list_margin_max,
                                           list_horizon=list_steps * self.dt, concurrent=concurrent,
                                           filter_precision=filter_precision)
        self.law = model.contact_law(self.dt, self.calibration_speed, blend)
        self.bodies = model.body_arrays(state)
        self.gravity = wp.vec3d(*model.gravity)
        # [0] the index of the step in progress (error reports, logs), [1] the steps done (a captured
        # block's report); advanced by the step's first kernel (contact_candidates.begin_step)
        self.step_counter = wp.zeros(2, dtype=wp.int32, device=self.device)
        self.start = self.collision.step_start(state.f, state.t, self.step_counter)
        # one thread per body on a GPU: 8 blocks per SM looping over the bodies took 43 µs against
        # 37 µs at 1e4 and 1e5 bodies (H200, benchmarks/results/h200_0646957_vs_5f5be79.json)
        self.integrate_wave = spread(self.device, model.n_bodies)  # on every SM at 1e4 too
        self.steps_done = 0
        self.use_graph = wp.get_device(self.device).is_cuda if use_graph is None else use_graph
        self.block_steps = max(2, 2 * (int(block_steps) // 2))  # even: the history buffers swap each step
        if self.use_graph:
            # CUDA graphs: the pair-list rebuild cannot sit in a conditional node (HashGrid.build),
            # so a block holds at most one rebuild interval of steps and the rebuild, when the
            # device flagged it (interval elapsed or a body moved > skin/2), runs between blocks
            self.block_steps = max(2, 2 * (min(self.block_steps, self.collision.interval) // 2))
        self._graph = None
        self._graph_rebuild = {}  # per history parity (the side the rebuild carries): its captured graph or None
        self._rebuild_pending = False
        self._block_report = wp.zeros(4, dtype=wp.int32, device=self.device)  # rebuild flag, step counter, lists, live
        self._halt = wp.zeros(1, dtype=wp.int32, device=self.device)  # a captured step's gate (begin_step sets it)
        self._skip = wp.zeros(1, dtype=wp.int32, device=self.device)  # the block's steps a launch passes over
        self._lean_next = True  # start the next block on its lean graph (_run_captured_block)
        self._lists_reported = None  # the sub-contact lists made by the end of the last captured launch
        self.graph_launches = {"lean": 0, "full": 0}  # captured launches of each graph (_run_captured_block)
        self.collision.rebuild(state, self.bodies)
        self.check()

    @property
    def time(self) -> float:
        return self.steps_done * self.dt

    def _launch_step(self, check: bool = True) -> None:
        """One step, launched directly: a rebuild within it when the device flags one; first, when
        check, the motion check of the poses as they are (the first step the host launches after
        handing the run back: they may have been set from outside; a step after a direct step or
        a rebuild needs none, the integration or the rebuild having checked them)."""
        self.collision.update_pairs(self.state, self.bodies, conditional_rebuild=True, check=check)
        self._launch_forces_and_motion(self.collision.ungated)

    def _launch_captured_step(self, gated: bool, k: int, lean: bool = False) -> None:
        """Step k of a captured block. Gated (contact_candidates.StepGate), it runs while no body
        has moved past the pair list's trigger since the rebuild (Motion.skin_used), from the
        block's step `skip` on: once one stops, every kernel of it and of the rest of the block
        returns at once, and _run_captured_block rebuilds and launches a block again past the
        steps done. Lean, a step past the first LISTING_STEPS holds no listing's conditional node
        (5.0 µs on the H100 with its flag down, benchmarks/graph_nodes.py) and no edge-pair count
        (over no item in the settled piles, where every pair that may cross is kept; 4.1 µs on the
        edge family's chain in the 1e4 pile's captured step, H200, twenty-second session) and
        stops while a list or keep is due or the count has live items. Ungated, the rebuild waits
        for the block's end."""
        c = self.collision
        gate = c.step_gate(self._halt, self._skip, k, not lean or k < LISTING_STEPS) if gated else c.ungated
        self._launch_forces_and_motion(gate)

    def _launch_forces_and_motion(self, gate) -> None:
        """The step's force phases and integration; none of them acts while the gate's halt flag
        is up. The contact pass (whose first kernel decides the gate and advances the step
        counter, and whose vertex screen zeroes the forces) and the integration (which checks the
        poses it writes against the lists' references) read the flag in their kernels; the extra
        phases, whose kernels do not, sit in a conditional node on it when it can rise. Where a
        conditional node held the whole step, its body running cost 9.1 µs against 1.3 for a
        kernel alone (H100, benchmarks/graph_nodes.py, docs/model-notes.md)."""
        self.collision.contact(self.bodies, self.law, gate, self.start)
        halt = gate.halt
        if self.phases and halt is not self.collision.never:
            wp.capture_if(halt, on_false=self._apply_phases)
        else:
            self._apply_phases()
        self.integrate(halt)

    def _apply_phases(self) -> None:
        for p in self.phases:
            p.apply(self)

    def integrate(self, halt=None) -> None:
        """Advance the bodies one step with the forces and torques they hold (launch only);
        halt: a [1] int32 flag, nothing while it is up (a step's gate, _launch_forces_and_motion;
        None: always)."""
        launch_loop(integrate_bodies, self.model.n_bodies,
                    [self.bodies, self.model.inertia, self.gravity, self.dt, self.step_counter, self.collision.errors,
                     self.collision.motion, self.collision.never if halt is None else halt],
                    self.device, *self.integrate_wave)

    def step(self) -> None:
        """One step, launched directly (no graph); call check() to surface errors."""
        self._launch_step()
        self.steps_done += 1

    def _run_block(self) -> None:
        if self.use_graph:
            self._run_captured_block()
        else:
            for k in range(self.block_steps):
                self._launch_step(check=k == 0)
        self.steps_done += self.block_steps

    def _run_captured_block(self) -> None:
        """One block by its graphs: the lean one (LISTING_STEPS) unless the last block made a list
        past its rebuilds' own or ended with live items for the count, else the full one, whose
        every step holds the listing's node and the count. Where a launch stops (a body past the
        skin trigger; in the lean graph, a list or keep due or live items), the host rebuilds if
        flagged and launches the full graph past the steps done
        (StepGate.skip): the steps passed over cost their nodes alone (each kernel returns at
        once), where before the rest of the block ran as direct steps."""
        if self._graph is None:
            parity = self.collision.parity
            try:
                self._graph = {lean: self._capture_block(True, lean) for lean in (False, True)}
            except RuntimeError as err:  # no conditional node inside another on this driver
                self.collision.parity = parity
                warnings.warn(f"captured blocks run without the per-step rebuild gate ({err}): after the "
                              "skin trigger the pair-list rebuild waits for the block's end (see "
                              "kernels/block_control.py); lower block_steps to shorten the wait")
                self._graph = {False: self._capture_block(False, False)}
        start = self.collision.parity  # a block starts on the side it was captured from (it is even)
        lean = self._lean_next and True in self._graph
        lists0 = self._lists_reported
        done = rebuilds = 0  # the block's steps done, its rebuilds
        while True:
            rebuilt = self._rebuild_pending
            if rebuilt:
                self.collision.parity = (start + done) % 2  # the side step `done` reads
                self._rebuild_now()
                rebuilds += 1
            if done:
                self._skip.fill_(done)
            wp.capture_launch(self._graph[lean])
            self.graph_launches["lean" if lean else "full"] += 1
            rebuild, counter, self._lists_reported, live = (int(v) for v in self._block_report.numpy())
            ran = counter - self.steps_done - done
            if not 0 <= ran <= self.block_steps - done:
                raise SimulationError(f"the device ran {ran} steps of a {self.block_steps}-step block past its "
                                      f"step {done}: its step counter ({counter}) and steps_done "
                                      f"({self.steps_done}) disagree")
            done += ran
            self._rebuild_pending = bool(rebuild)
            if done == self.block_steps:
                self.collision.parity = start
                if ran != done:  # launched again past its steps: the next block from its start
                    self._skip.zero_()
                break
            if not (lean or self._rebuild_pending) or ran == 0 and rebuilt:
                raise SimulationError(f"a captured block stopped at its step {done} of {self.block_steps} "
                                      + ("with no rebuild flagged" if not self._rebuild_pending else
                                         "again right after a rebuild (the skin trigger stays up)"))
            lean = False  # the rest of the block lists within its steps
        # lean again after a block whose lists were its rebuilds' and which ends with no live item for the
        # count (the first of a run: unknown, lean)
        self._lean_next = live == 0 and (lists0 is None or self._lists_reported - lists0 <= rebuilds)

    def _capture_block(self, gated: bool, lean: bool):
        """A block of steps as a graph (_launch_captured_step), the block's report last; first
        the motion check of the poses the block starts from (each step's integration checks the
        poses it writes)."""
        with wp.ScopedCapture(device=self.device) as cap:
            self.collision.update_pairs(self.state, self.bodies, conditional_rebuild=False)
            for k in range(self.block_steps):
                self._launch_captured_step(gated, k, lean)
            wp.launch(report_block, 1, [self.collision.cond, self.step_counter, self.collision.lists_made,
                                        self.collision.edge_work.live.n,
                                        self._block_report], device=self.device)
        return cap.graph

    def _rebuild_now(self) -> None:
        """The pair-list rebuild between captured blocks, in a graph of its own where it captures.
        The rebuild carries the history side the last step wrote, which depends on the parity, so
        there is a graph per parity: a block stopped at the skin trigger after an odd number of
        steps rebuilds with the other one (one graph for both carried the wrong side there, and
        the tangential history of every pair was looked up in the wrong slots for a step)."""
        parity = self.collision.parity
        if parity not in self._graph_rebuild:
            try:
                with wp.ScopedCapture(device=self.device) as cap:
                    self.collision.rebuild(self.state, self.bodies)
                self._graph_rebuild[parity] = cap.graph
            except RuntimeError:  # not capturable on this driver: launch the rebuild directly
                self._graph_rebuild[parity] = None
        if self._graph_rebuild[parity] is not None:
            wp.capture_launch(self._graph_rebuild[parity])
        else:
            self.collision.rebuild(self.state, self.bodies)
        self.collision.n_rebuilds += 1

    def run(self, n_steps: int, callback: Callable | None = None, every: int | None = None) -> None:
        """Advance n_steps (rounded up to whole blocks when a graph is used), checking for errors
        after every block and calling callback(sim) every `every` steps (rounded to blocks)."""
        every = every or n_steps
        next_cb = self.steps_done + every
        end = self.steps_done + n_steps
        while self.steps_done < end:
            if self.use_graph or end - self.steps_done >= self.block_steps:
                self._run_block()
            else:
                self.step()
            self.check()
            if callback is not None and self.steps_done >= next_cb:
                callback(self)
                next_cb += every

    def checkpoint_arrays(self) -> dict:
        """Every device array whose contents a restart needs (name -> wp.array). Restoring them in
        place (``wp.copy``) into a Simulator built from the same scene continues the run exactly."""
        c = self.collision
        out = {f"state/{k}": getattr(self.state, k) for k in ("x", "q", "v", "w", "f", "t")}
        out["solver/step_counter"] = self.step_counter
        for name in ("count", "other", "bond"):
            out[f"contact/pairs/{name}"] = getattr(c.pairs, name)
        for side, h in enumerate(c.hist):
            for name in ("v_start", "v_count", "e_head", "e_next", "stiff", "slot", "feature", "slip", "hint", "used"):
                out[f"contact/history{side}/{name}"] = getattr(h, name)
        for name in ("x_pairs", "q_pairs", "x_list", "q_list", "margin"):
            out[f"contact/motion/{name}"] = getattr(c.motion, name)
        # the sub-contact list in force (made at an earlier step, kept until the motion check flags)
        out["contact/list_due"] = c.list_due
        out["contact/keep_due"] = c.flags.keep_due
        out["contact/touching/slot"], out["contact/touching/n"] = c.touching.slot, c.touching.n
        for name in ("slot", "edge", "n", "may_cross"):
            out[f"contact/edge_work/{name}"] = getattr(c.edge_work, name)
        out["contact/edge_work/live_slot"], out["contact/edge_work/live_n"] = c.edge_work.live.slot, c.edge_work.live.n
        for name in ("cross_edge", "kept"):  # the kept pairs that may cross: crossing entries [0, kept)
            out[f"contact/edge_work/{name}"] = getattr(c.edge_work, name)
        out["contact/edge_work/crossing_slot"] = c.edge_work.crossing.slot
        out["contact/steps_since"] = c.steps_since
        # the motion check's flags, raised as the last step integrated (broad_phase.check_motion)
        out["contact/rebuild"], out["contact/skin_used"] = c.cond, c.motion.skin_used
        for k, p in enumerate(self.phases):
            if hasattr(p, "checkpoint_arrays"):
                out.update({f"phase{k}/{n}": a for n, a in p.checkpoint_arrays().items()})
        return out

    def checkpoint_scalars(self) -> dict:
        """Host-side counters a restart needs."""
        return {"steps_done": self.steps_done, "parity": self.collision.parity, "dt": self.dt,
                "rebuild_pending": int(self._rebuild_pending)}

    def restore(self, arrays: dict, scalars: dict) -> None:
        """Load a checkpoint written from checkpoint_arrays()/checkpoint_scalars()."""
        mine = self.checkpoint_arrays()
        missing = sorted(set(mine) - set(arrays))
        if missing:
            raise SimulationError(f"checkpoint lacks {missing[:5]}... (written by another scene or version?)")
        for name, dst in mine.items():
            src = arrays[name]
            if tuple(src.shape) != tuple(dst.numpy().shape):
                raise SimulationError(f"checkpoint array {name} has shape {src.shape}, this scene needs "
                                      f"{dst.numpy().shape}")
            dst.assign(src)
        self.steps_done = int(scalars["steps_done"])
        self.collision.parity = int(scalars["parity"])
        self.collision.relist()
        # CUDA graphs run the pair-list rebuild between blocks when the last block flagged one
        self._rebuild_pending = bool(scalars.get("rebuild_pending", True))
        self._graph = None
        self._lean_next, self._lists_reported = True, None  # the lists restored: the next block is lean

    def check(self) -> None:
        """Raise SimulationError on a NaN or a buffer overflow flagged by the device."""
        e = self.collision.errors.numpy()
        if e[kc.ERR_NAN_BODY]:
            i = int(e[kc.ERR_NAN_BODY]) - 1
            raise SimulationError(f"non-finite position or velocity of body {i} ('{self.model.body_names[i]}') "
                                  f"at step {int(e[kc.ERR_NAN_STEP]) + 1}; reduce dt (now {self.dt:.3g} s, "
                                  f"stable limit {self.dt_stable:.3g} s) or check the input")
        if e[kc.ERR_PAIR_OVERFLOW]:
            raise SimulationError(f"pair list overflow: a body has {int(e[kc.ERR_PAIR_OVERFLOW])} potential partners, "
                                  f"more than max_pairs_per_body={self.collision.M}; raise it")
        work = ("edge-pair work list overflow ({} items, one per candidate edge of a touching pair, or as many "
                "crossing edge pairs)")
        overflows = ((1, "vertex", "vertex", "sub-contact list overflow (vertex family, {} entries)"),
                     (2, "edge", "edge", "sub-contact list overflow (edge family, {} entries)"),
                     (kc.ERR_EDGE_WORK_BIT, "edge_work", "edge", work))
        for bit, buffer, family, what in overflows:
            if e[kc.ERR_POOL_OVERFLOW] & bit:
                cap = self.collision.capacity[buffer]
                raise SimulationError(f"{what.format(cap)}: raise {family}_candidates_per_body (now "
                                      f"{cap // max(1, self.model.n_bodies)}; an integer >= 1)")
        for p in self.phases:  # e.g. a full breakage log, even when nobody drains it
            if hasattr(p, "check"):
                p.check(self)
