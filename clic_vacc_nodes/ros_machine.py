"""`RosMachine`: the `MachineInterface` a correction program uses, over ROS topics.

It sees only what a control room sees (contract, "Roles"): the latched layout
and design configuration, the BPM streams, the corrector readback and the
diagnostics. Every blocking call waits for proof from the machine itself:

* ``set_correctors`` publishes one named setpoint (the entries that change,
  both planes in one message, so they take effect at one pulse) and returns once
  /clic/corrector/readback echoes exactly those values under a new revision;
  that revision and its ``applied_at_pulse_id`` define the state readings
  must carry from then on.
* ``set_condition`` publishes the requested population / energy offset /
  chain scaling and returns once BPM messages carry that state.
* ``acquire(n)`` averages n pulses taken after the state became effective
  (pulse id >= the first pulse under it, and newer than any pulse already
  used), pairing x and y by pulse id and discarding (and counting) any pulse
  whose state tag differs from what was set.

The matching itself is ROS-free (`clic_vacc.control.pulse_matcher.PulseMatcher`). Three
parts, each in its own module, are composed here with the waits:

* `ros_graph.MachineGraph` (graph and connection): the machine's node name,
  resolved before "connected" is said (a bounded wait on the graph for
  exactly one BPM publisher with a resolved name), and the second-publisher
  and duplicate-node checks;
* `ros_requests.RequestLedger` (requests and confirmation): the request
  publishers and the machine's acknowledgements, matched to what we sent by
  the value's digest (a stranger's rejected request is reported, not ours);
* `ros_acquisition.MachineFeed` (acquisition): the layout, configuration,
  readback and BPM subscriptions feeding the PulseMatcher.

A wait ends with:

* `SettingError`: the machine rejected one of our requests (its
  acknowledgement on /clic/request_ack names the value we sent);
* `ForeignChange`: the machine changed in a way we did not ask for, named:
  a condition or corrector change by someone else (state tags, readback
  kicks not ours), the corrector revision jumping or going back, pulse ids
  going back (a restart), a second publisher on the BPM topics, or a second
  node with the machine's name;
* `MachineLost` (a `MachineTimeout`): the machine, once connected, has been
  silent for ``timeout_s``;
* `MachineTimeout` (a `TimeoutError`): a request not confirmed within
  ``timeout_s``, or no pulse under the requested state for ``timeout_s``
  (only such pulses count as progress: a stream of pulses under another
  state cannot keep a wait alive);
* `StopRequested`: the caller's ``stop()`` became true (checked at least
  every 0.1 s), so a stop never waits for a window to finish.

Every one but `StopRequested` is also reported as an ERROR on /diagnostics.
The node's callbacks run in a background executor thread (started here
unless the caller spins the node itself), so the blocking correction loop
can run in the main thread. Topic names are relative to the node's
namespace (`conversions.node_topic`), so ``-r __ns:=/m2`` talks to a machine
under /m2.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from typing import Callable

import numpy as np
import yaml

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Float64, String

from clic_vacc.engine.config import parse_machine_document
from clic_vacc.control.pulse_matcher import ForeignChange, WaitTimer, condition_key
from clic_vacc.control.machine_control import layout_limits
from clic_vacc.control.interface import Acquisition, MachineInterface, MachineState
from clic_vacc.control.design_model import DesignModel
from clic_vacc.control.settings import SettingError, check_energy_offset, check_kicks, check_population, check_quad_scaling
from clic_vacc_nodes import conversions as cv
from clic_vacc_nodes.ros_acquisition import MAX_BUFFERED_PULSES, MachineFeed
from clic_vacc_nodes.ros_graph import MachineGraph
from clic_vacc_nodes.ros_requests import OwnSettings, RequestLedger, SentRequest

__all__ = ["DEFAULT_TIMEOUT_S", "ForeignChange", "MachineLost", "MachineTimeout", "RosMachine", "StopRequested",
           "MAX_BUFFERED_PULSES"]

DEFAULT_TIMEOUT_S = 10.0
WAIT_POLL_S = 0.1  # longest sleep of a wait: how soon a stop request is seen
GRAPH_CHECK_S = 1.0  # how often a wait looks at the ROS graph for a second machine
SILENT_S = 2.5  # no message this long: not running (it republishes its readback every 1 s)


class MachineTimeout(TimeoutError):
    """The machine did not answer in time (never applied a request, or sent
    no pulse under the requested state)."""


class MachineLost(MachineTimeout):
    """The machine, once connected, fell silent for timeout_s."""


class StopRequested(Exception):
    """The caller asked to stop (its stop() returned True) during a wait."""


class RosMachine(MachineInterface):
    """MachineInterface over the clic_vacc topics (msg_docs/topics.md).

    :param node: the node to create publishers/subscriptions on.
    :param timeout_s: longest wait for the layout, a readback, a state change,
        the next pulse under the requested state, or the machine's node name.
    :param spin: start a background executor thread spinning `node`.
        Pass False if the caller spins the node in another thread.
    :param stop: optional callable; a wait raises `StopRequested` once it
        returns True (set the attribute to None to finish a clean-up).
    :param log: optional callable taking one line, for the phases
        (connecting, connected) of a run.
    """

    def __init__(self, node: Node, timeout_s: float = DEFAULT_TIMEOUT_S, spin: bool = True,
                 stop: Callable[[], bool] | None = None, log: Callable[[str], None] | None = None):
        self.node = node
        self.timeout_s = float(timeout_s)
        self.stop = stop
        self.log = log or (lambda line: None)
        self._cond = threading.Condition()
        self._connected = False
        # accounting
        self._acquired = 0
        self._requests = 0  # applied requests (setpoint or condition changes)
        self._beam = {"pulses_delivered": 0, "pulses_test_pattern": 0}  # what acquire_by_state took
        self._pending = None  # confirmation of a request a stop interrupted (finish_pending)
        self.pub_diag = node.create_publisher(DiagnosticArray, cv.node_topic(cv.TOPIC_DIAGNOSTICS),
                                              cv.DIAGNOSTICS_QOS, event_callbacks=cv.publisher_events())
        self.feed = MachineFeed(node, self._cond)
        self.matcher = self.feed.matcher
        self.requests = RequestLedger(node, self._cond, self.matcher.report, node.get_logger().warning,
                                      lambda message, **kv: self._report(DiagnosticStatus.WARN, message, **kv))
        self.topics = dict(self.feed.topics) | dict(self.requests.topic)
        self.topics[cv.TOPIC_REQUEST_ACK] = self.requests.ack_topic
        self.graph = MachineGraph(node, (self.topics[cv.TOPIC_BPM_X], self.topics[cv.TOPIC_BPM_Y]))
        # what we found at connection and the values we set since, per setting: a
        # value on the machine that is none of them was set by someone else
        self.own = OwnSettings()

        self._executor = None
        self._thread = None
        if spin:
            self._executor = SingleThreadedExecutor(context=node.context)
            self._executor.add_node(node)
            self._thread = threading.Thread(target=self._spin, name="ros_machine_executor", daemon=True)
            self._thread.start()

        try:
            self._connect()
        except BaseException:
            self.close()  # no executor thread left behind (it would abort the process at exit)
            raise

    def _connect(self) -> None:
        m, t = self.matcher, self.topics
        self.log(f"waiting for the machine: {t[cv.TOPIC_LAYOUT]}, {t[cv.TOPIC_MACHINE_CONFIG]}, "
                 f"{t[cv.TOPIC_READBACK]} and the first pulse on {t[cv.TOPIC_BPM_X]} (timeout {self.timeout_s:g} s)")
        self._wait(self.feed.complete, f"the layout ({t[cv.TOPIC_LAYOUT]}), configuration "
                                       f"({t[cv.TOPIC_MACHINE_CONFIG]}), readback ({t[cv.TOPIC_READBACK]}) "
                                       f"and a first BPM pulse ({t[cv.TOPIC_BPM_X]})")
        t0 = time.monotonic()
        self.layout, self.latency_pulses = cv.layout_from_document(self.feed.layout_doc)
        self.limits = layout_limits(self.layout)
        cfg = parse_machine_document(yaml.safe_load(self.feed.config_text), source=cv.TOPIC_MACHINE_CONFIG)
        self.model = DesignModel(cfg)
        lat = self.model.lattice
        if (lat.n_bpms, lat.n_quads) != (self.layout.n_bpms, self.layout.n_correctors):
            raise RuntimeError(f"configuration gives {lat.n_bpms} BPMs / {lat.n_quads} correctors, "
                               f"layout {self.layout.n_bpms} / {self.layout.n_correctors}")
        t_model = time.monotonic() - t0
        # the duplicate-node check needs the machine's node name: a bounded wait
        # on the graph (discovery names a publisher's node after the publisher)
        if self.graph.resolve(self.timeout_s, self.stop) is None:
            if self.stop is not None and self.stop():
                raise StopRequested("stop requested while waiting for the machine's node name")
            text = (f"the machine's node name did not resolve within {self.timeout_s:g} s (the ROS graph shows "
                    f"{self.graph.last_seen}): the duplicate-node check starts once it does")
            self.node.get_logger().warning(text)
            self._report(DiagnosticStatus.WARN, text, waiting_for="the machine's node name")
        with self._cond:
            rev, at, x, y = m.readback
            if x.size != self.layout.n_correctors:
                raise RuntimeError(f"readback has {x.size} correctors, layout {self.layout.n_correctors}")
            m.names = list(self.layout.corrector_names)
            # Current state: the latest BPM tag (the machine is the authority).
            self._settle_on_current()
            self.own.connect(self._target, (x, y))
            self.requests.connect(m.newest)
            self._connected = True
        self.graph.check(self._report_foreign)
        if m.foreign is not None:
            self._report(DiagnosticStatus.ERROR, str(m.foreign), waiting_for="connection",
                         foreign_change=m.foreign.kind)
            raise m.foreign
        self.log(f"connected to the machine {self.graph.name()} ({cfg.name}): {self.layout.n_bpms} BPMs, "
                 f"{self.layout.n_correctors} correctors, latency {self.latency_pulses} pulses, at pulse "
                 f"{m.newest}, corrector revision {self._revision}; design model built in {t_model:.1f} s")

    def _settle_on_current(self) -> None:
        """Take the machine's current state (newest tags, readback) as ours (under the lock)."""
        m = self.matcher
        _, _, x, y = m.readback
        self._target = m.latest_state()
        self._revision = self._target.corrector_revision
        self._effective = m.newest
        m.clear_foreign()  # what came before we knew the state is history, not a change under us
        m.settle(self._target, m.newest, kicks=(x, y))

    def resync(self) -> MachineState:
        """After a failed wait: take the machine's state as it is now as the
        starting point, so a clean-up can make requests; -> that state.

        It waits for the answers to our requests still on their way and for
        the pulse the last accepted request (ours or someone else's) applies
        at (one sent before the failure still takes effect), then a fresh
        pulse and the readback of its revision. MachineTimeout if the machine does not answer within
        timeout_s; the foreign change seen before is forgotten (it was
        reported), a new one is caught again."""
        with self._cond:
            newest0 = self.matcher.newest
            self._connected = False  # no foreign change or loss check while we look
        m = self.matcher

        def fresh():
            return m.newest > newest0 and self.feed.complete()

        def settled():
            return not self.requests.in_flight() and m.newest > self.requests.last_effective and fresh()
        try:
            try:
                self._wait(settled, "our requests on their way to be answered and applied, then a fresh pulse "
                                    "and readback (resynchronising after a failure)")
            except MachineTimeout:
                with self._cond:
                    if not fresh():
                        raise  # the machine does not answer
                # it answers, but a request of ours stays unanswered (its answer lost): go on from what it shows
                self.node.get_logger().warning(
                    f"resynchronising: {self.requests.in_flight()} request(s) of ours still unanswered after "
                    f"{self.timeout_s:g} s; going on from the machine's state as it shows now")
        finally:
            with self._cond:
                if self.feed.complete():
                    self._settle_on_current()
                self._connected = True
        return self._target

    def changed_by_others(self) -> dict[str, str]:
        """Settings someone else changed since we connected: setting name
        (`ros_requests.SETTINGS` values) -> why we think so. A stranger's
        request the machine accepted on it, or a value on the machine now that
        is neither what we found nor one we set."""
        with self._cond:
            out = dict(self.requests.foreign_settings)
            state = self.matcher.latest_state()
            if self.matcher.readback is None or state is None:
                return out
            return self.own.not_ours(state, self.matcher.readback[2:]) | out

    @property
    def found(self) -> MachineState:
        """The machine's state when we connected."""
        return self.own.found

    @property
    def found_kicks(self) -> tuple[np.ndarray, np.ndarray]:
        """The kicks (x, y) [rad] when we connected."""
        return self.own.found_kicks

    @property
    def foreign_rejections(self) -> int:
        """Requests we did not send that the machine rejected since we connected."""
        return self.requests.foreign_rejections

    # ------------------------------------------------------------ plumbing
    def _spin(self):
        try:
            self._executor.spin()
        except Exception as exc:  # noqa: BLE001 - context shut down (SIGINT / shutdown), or a callback's bug
            if self.node.context.ok() and self._executor is not None:
                # without its callbacks the machine would look lost: say why
                self.node.get_logger().error(f"ROS callbacks stopped: {type(exc).__name__}: {exc}")

    def close(self) -> None:
        """Stop the background executor (the node stays the caller's)."""
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=1.0)
            self._executor = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _report(self, level: bytes, message: str, **values) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status.append(DiagnosticStatus(level=level, name=cv.status_name(self.node, "ros_machine"),
                                           message=message, hardware_id="clic_vacc",
                                           values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))
        try:
            self.pub_diag.publish(msg)
        except Exception:  # noqa: BLE001 - shutting down
            pass

    def _report_foreign(self, kind: str, cause: str) -> None:
        """A foreign change found in the graph: recorded in the matcher."""
        with self._cond:
            self.matcher.report(kind, cause)

    def _wait(self, ready: Callable[[], object], what: str, sent: tuple[SentRequest, ...] = (),
              progress: Callable[[], int] | None = None):
        """Block until ready() (called under the lock) is true; -> its value.

        SettingError if the machine rejected one of the requests `sent`
        (its acknowledgement names the value we sent); ForeignChange as soon
        as the matcher or the graph shows one (once connected);
        StopRequested when stop() is true. MachineLost when the connected
        machine has been silent for timeout_s; MachineTimeout after
        timeout_s without progress: without a `progress` counter, timeout_s
        in total (a request the machine never applies); with one, timeout_s
        since it last grew.
        """
        start = time.monotonic()
        timer = WaitTimer(self.timeout_s, start, progress() if progress else None)
        next_graph = start + GRAPH_CHECK_S
        m = self.matcher
        discarded0, newest0 = m.discarded, m.newest
        error: Exception | None = None
        while error is None:
            if self._connected and time.monotonic() >= next_graph:
                self.graph.check(self._report_foreign)  # outside our lock: it asks the rmw
                self.requests.flush_log()
                next_graph = time.monotonic() + GRAPH_CHECK_S
            with self._cond:
                if self.stop is not None and self.stop():
                    raise StopRequested(f"stop requested while waiting for {what}")
                if m.foreign is not None and self._connected:
                    error = m.foreign
                    break
                for r in sent:
                    if r.outcome == "rejected":
                        raise SettingError(f"machine rejected {r.topic}: {r.reason}")
                value = ready()
                if value:
                    return value
                now = time.monotonic()
                silent = now - self.feed.last_msg_t
                expired = timer.expired(now, progress() if progress else None)
                # lost: silent for timeout_s, or silent when the wait times out (a running
                # machine republishes its readback every second, so it is not running)
                if self._connected and (silent >= self.timeout_s or (expired and silent >= SILENT_S)):
                    error = MachineLost(f"machine lost: no message from it for {silent:.1f} s (last pulse id "
                                        f"{m.newest}) while waiting for {what}")
                elif expired:
                    if not self._connected:
                        why = (f"the machine has been silent for {silent:.1f} s" if silent >= self.timeout_s
                               else "the machine sent part of it only")
                    else:
                        # no pulse at all (a machine pulsing rarely): its readback said it runs
                        arrived = (f"pulses {newest0 + 1}..{m.newest} arrived" if m.newest > newest0
                                   else "no pulse arrived, its readback did")
                        why = (f"the machine is running ({arrived}, {m.discarded - discarded0} discarded as "
                               f"not under the requested state) but did not deliver")
                    error = MachineTimeout(f"timed out after {now - start:.1f} s waiting for {what}: {why}")
                else:
                    self._cond.wait(timeout=WAIT_POLL_S)
        kind = getattr(error, "kind", "")
        self._report(DiagnosticStatus.ERROR, str(error), waiting_for=what,
                     **({"foreign_change": kind} if kind else {}))
        raise error

    # ------------------------------------------------------------ interface
    def correctors(self) -> tuple[np.ndarray, np.ndarray]:
        with self._cond:
            _, _, x, y = self.matcher.readback
            return x.copy(), y.copy()

    @property
    def revision(self) -> int:
        return self._revision

    @property
    def discarded(self) -> int:
        """Pulses dropped because their state tag was not the one set."""
        return self.matcher.discarded

    def missed(self) -> tuple[int, float]:
        """(pulses never received on a plane (the worse plane), as a fraction of those published)."""
        with self._cond:
            return self.feed.missed()

    def set_correctors(self, x=None, y=None) -> None:
        want = {plane: check_kicks(self.limits, plane, v) for plane, v in (("x", x), ("y", y)) if v is not None}
        if not want:
            return
        m = self.matcher
        with self._cond:
            rev0 = self._revision
            m.begin_corrector_change(want)  # before the request can be applied
            for p, v in want.items():
                self.own.set_kicks(p, v)
            _, _, kx, ky = m.readback
            # One message for both planes (the entries that change, by name): the
            # machine applies it at one pulse, so x and y never take effect apart
            # (two full-array setpoints did on different pulses in 2 requests of 3).
            named = cv.named_setpoint(self.layout.corrector_names, want, (kx, ky))
        if named is not None:
            sent = [self.requests.send(cv.TOPIC_SETPOINT_NAMED, named)]
        else:  # nothing differs from the readback: full arrays, so the machine still makes a new revision
            sent = [self.requests.send(cv.TOPIC_SETPOINT_X if p == "x" else cv.TOPIC_SETPOINT_Y,
                                       cv.float_multi_array(v, "corrector")) for p, v in want.items()]
        self._confirm(self._confirm_correctors, rev0, want, tuple(sent))

    def _confirm(self, confirm, *args) -> None:
        """Wait for a published request to take effect; if a stop interrupts
        the wait, keep it for `finish_pending` (the machine applies it anyway)."""
        try:
            confirm(*args)
        except StopRequested:
            self._pending = lambda: confirm(*args)
            raise
        self._requests += 1

    def finish_pending(self) -> None:
        """Wait (again) for a request whose wait a stop interrupted, so the
        machine's state is known before anything else is asked of it."""
        pending, self._pending = self._pending, None
        if pending is not None:
            pending()
            self._requests += 1

    def _confirm_correctors(self, rev0: int, want: dict, sent: tuple[SentRequest, ...]) -> None:
        m = self.matcher
        rev, at = self._wait(lambda: m.echoed(rev0, want),
                             f"the readback to echo the corrector setpoint (revision > {rev0})", sent)
        with self._cond:
            _, _, kx, ky = m.readback
            self._revision, self._effective = rev, at
            self._target = dataclasses.replace(self._target, corrector_revision=rev)
            m.settle(self._target, at, kicks=(kx, ky))

    def set_condition(self, bunch_population=None, energy_offset=None, quad_scaling=None,
                      energy_offset_mode=None) -> None:
        """As InProcessMachine: an energy offset comes with its mode (default
        'injection'); without an offset the mode stays."""
        t = self._target
        pop = t.bunch_population if bunch_population is None else check_population(self.limits, bunch_population)
        delta, mode = (t.energy_offset, t.energy_offset_mode) if energy_offset is None else (
            check_energy_offset(self.limits, energy_offset)[0],
            check_energy_offset(self.limits, 0.0, energy_offset_mode or "injection")[1])
        sf, sd = (t.quad_scale_f, t.quad_scale_d) if quad_scaling is None else \
            check_quad_scaling(self.limits, *quad_scaling)
        target = dataclasses.replace(t, bunch_population=pop, energy_offset=delta, energy_offset_mode=mode,
                                     quad_scale_f=sf, quad_scale_d=sd)
        if target == t:
            return  # the machine already runs (and its readings are tagged) with this state
        m = self.matcher
        with self._cond:
            before = m.newest
            m.begin_condition_change(target)  # before the request can be applied
            self.own.set_condition(target)
        sent = []
        if pop != t.bunch_population:
            sent.append(self.requests.send(cv.TOPIC_POPULATION, Float64(data=pop)))
        if mode != t.energy_offset_mode:
            sent.append(self.requests.send(cv.TOPIC_ENERGY_OFFSET_MODE, String(data=mode)))
        if delta != t.energy_offset:
            sent.append(self.requests.send(cv.TOPIC_ENERGY_OFFSET, Float64(data=delta)))
        if (sf, sd) != (t.quad_scale_f, t.quad_scale_d):
            sent.append(self.requests.send(cv.TOPIC_QUAD_SCALING, cv.float_multi_array([sf, sd], "scale_f+scale_d")))
        self._confirm(self._confirm_condition, target, before, tuple(sent))

    def _confirm_condition(self, target: MachineState, before: int, sent: tuple[SentRequest, ...]) -> None:
        m = self.matcher
        first = self._wait(lambda: m.first_tagged(target, before), f"BPM readings tagged with {target}", sent)
        with self._cond:
            self._target, self._effective = target, first
            m.settle(target, first)

    def state(self) -> MachineState:
        return self._target

    def acquire(self, n_pulses: int, upto_bpm: int | None = None) -> Acquisition:
        """Average n_pulses pulses taken under the state set last.

        upto_bpm is accepted and ignored: the machine reads every BPM on
        every pulse, as a real one does.
        """
        if n_pulses < 1:
            raise ValueError("n_pulses must be >= 1")
        m = self.matcher
        first = max(self._effective, m.used_through + 1)
        target = self._target
        taken: list[int] = []
        counted: set[int] = set()
        self._wait(lambda: m.collect(n_pulses, first, target, taken, counted),
                   f"{n_pulses} pulses under {target} (from pulse {first})", progress=lambda: len(taken))
        with self._cond:
            taken.sort()
            xs, ys = m.readings(taken)
        valid = np.all(np.isfinite(xs), axis=0) & np.all(np.isfinite(ys), axis=0)
        self._acquired += n_pulses
        return Acquisition.average(xs, ys, valid, target, taken)

    # ------------------------------------------------- operation (test pulses)
    def set_test_pattern(self, pattern) -> None:
        """Send a test-pulse pattern (msg_docs/topics.md, /clic/beam/test_pattern); returns
        once the machine accepted it and a pulse at or after its effective pulse arrived.
        From then on its test pulses are ours (not a foreign change)."""
        import json

        from clic_vacc.control.requests import Target, check_test_pattern
        from clic_vacc.engine.condition import Condition

        p = check_test_pattern(Target.of(self.limits, self.layout.corrector_names), pattern)
        nominal = self.layout.nominal_population
        keys = {condition_key(MachineState.of(Condition(nominal * b.charge_ratio, b.energy_offset, b.energy_mode,
                                                        scale_f=b.scale_f, scale_d=b.scale_d), 0)) for b in p.tests}
        m = self.matcher
        with self._cond:
            m.allow_tests(m.pattern_tests | keys)  # old and new test beams while it changes
        sent = self.requests.send(cv.TOPIC_TEST_PATTERN, String(data=json.dumps(p.to_json_dict())))

        def applied():
            return sent.outcome == "accepted" and isinstance(sent.effective, int) and m.newest >= sent.effective

        self._wait(applied, f"the machine to apply the test pattern (every {p.every})", (sent,))
        with self._cond:
            m.allow_tests(keys)
            self._effective = max(self._effective, sent.effective)
        self._requests += 1

    def acquire_by_state(self, n_pulses: int) -> dict[MachineState, Acquisition]:
        """The next n_pulses pulses whatever their tags (ours: nominal or our pattern's tests,
        the matcher checks), averaged per state tag."""
        if n_pulses < 1:
            raise ValueError("n_pulses must be >= 1")
        m = self.matcher
        first = max(self._effective, m.used_through + 1)
        taken: list[int] = []
        counted: set[int] = set()
        self._wait(lambda: m.collect_any(n_pulses, first, taken, counted),
                   f"{n_pulses} pulses (from pulse {first})", progress=lambda: len(taken))
        with self._cond:
            taken.sort()
            states = [m.frames["x"][pid].state for pid in taken]
            xs, ys = m.readings(taken)
        groups: dict[MachineState, list[int]] = {}
        for i, st in enumerate(states):
            groups.setdefault(st, []).append(i)
        out = {}
        for st, idx in groups.items():
            gx, gy = [xs[i] for i in idx], [ys[i] for i in idx]
            valid = np.all(np.isfinite(gx), axis=0) & np.all(np.isfinite(gy), axis=0)
            out[st] = Acquisition.average(gx, gy, valid, st, [taken[i] for i in idx])
            key = "pulses_delivered" if st == self._target else "pulses_test_pattern"
            self._beam[key] += len(idx)
        self._acquired += n_pulses
        return out

    def beam_account(self) -> dict:
        """What acquire_by_state took: nominal pulses (ours) and test pulses, and the fraction."""
        b = dict(self._beam)
        total = b["pulses_delivered"] + b["pulses_test_pattern"]
        b["test_fraction"] = b["pulses_test_pattern"] / total if total else 0.0
        return b

    def pulses_used(self) -> int:
        """Pulses acquired plus `latency_pulses` per applied request: the
        machine's own settling, counted as `InProcessMachine` counts it. The
        pulses that went by while messages travelled and the program
        computed are in `pulses_elapsed`."""
        return self._acquired + self._requests * self.latency_pulses

    def pulses_elapsed(self) -> int:
        """Machine pulses since this interface connected (wall-clock cost)."""
        with self._cond:
            return self.feed.pulses_elapsed()
