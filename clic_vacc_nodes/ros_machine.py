"""`RosMachine`: the `MachineInterface` a correction program uses, over ROS topics.

It sees only what a control room sees (contract, "Roles"): the latched layout
and design configuration, the BPM streams, the corrector readback and the
diagnostics. Every blocking call waits for proof from the machine itself:

* ``set_correctors`` publishes full arrays and returns once
  /clic/corrector/readback echoes exactly those values under a new revision;
  that revision and its ``applied_at_pulse_id`` define the state readings
  must carry from then on.
* ``set_condition`` publishes the requested population / energy offset /
  chain scaling and returns once BPM messages carry that state.
* ``acquire(n)`` averages n pulses taken after the state became effective
  (pulse id >= the first pulse under it, and newer than any pulse already
  used), pairing x and y by pulse id and discarding (and counting) any pulse
  whose state tag differs from what was set.
* A rejection of one of its own requests on /diagnostics raises
  `SettingError` at once; a silent machine raises `MachineTimeout` (a
  `TimeoutError`) after ``timeout_s`` and reports it on /diagnostics.

The node's callbacks run in a background executor thread (started here
unless the caller spins the node itself), so the blocking correction loop
can run in the main thread.
"""
from __future__ import annotations

import json
import threading
import time
from collections import OrderedDict
from typing import Callable

import numpy as np
import yaml

from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import Float64, Float64MultiArray, String

from clic_vacc.config import parse_machine_document
from clic_vacc.interface import Acquisition, DesignModel, MachineInterface, MachineState, average_readings
from clic_vacc.machine import SettingError
from clic_vacc_nodes import conversions as cv

DEFAULT_TIMEOUT_S = 10.0
MAX_BUFFERED_PULSES = 512  # per plane; older unused pulses are dropped


class MachineTimeout(TimeoutError):
    """The machine did not answer in time (silent, or never applied a request)."""


class RosMachine(MachineInterface):
    """MachineInterface over the clic_vacc topics (msg_docs/topics.md).

    :param node: the node to create publishers/subscriptions on.
    :param timeout_s: longest wait for the layout, a readback, a state change
        or the next pulse before `MachineTimeout`.
    :param spin: start a background executor thread spinning `node`.
        Pass False if the caller spins the node in another thread.
    """

    def __init__(self, node: Node, timeout_s: float = DEFAULT_TIMEOUT_S, spin: bool = True):
        self.node = node
        self.timeout_s = float(timeout_s)
        self._cond = threading.Condition()
        self._layout_doc: dict | None = None
        self._config_text: str | None = None
        self._readback: tuple | None = None  # (revision, applied_at, x, y)
        self._frames: dict[str, OrderedDict] = {"x": OrderedDict(), "y": OrderedDict()}
        self._last_pulse = 0  # newest pulse id seen on either plane
        self._last_msg_t = time.monotonic()
        self._rejections: list[tuple[float, str, str]] = []  # (monotonic time, topic, reason)
        # accounting
        self._acquired = 0
        self._requests = 0  # applied requests (setpoint or condition changes)
        self.discarded = 0  # pulses dropped because their state tag was not the one set
        self._first_pulse: int | None = None

        self.pub_x = node.create_publisher(Float64MultiArray, cv.TOPIC_SETPOINT_X, cv.COMMAND_QOS)
        self.pub_y = node.create_publisher(Float64MultiArray, cv.TOPIC_SETPOINT_Y, cv.COMMAND_QOS)
        self.pub_pop = node.create_publisher(Float64, cv.TOPIC_POPULATION, cv.COMMAND_QOS)
        self.pub_delta = node.create_publisher(Float64, cv.TOPIC_ENERGY_OFFSET, cv.COMMAND_QOS)
        self.pub_quad = node.create_publisher(Float64MultiArray, cv.TOPIC_QUAD_SCALING, cv.COMMAND_QOS)
        self.pub_diag = node.create_publisher(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, cv.DIAGNOSTICS_QOS)
        node.create_subscription(String, cv.TOPIC_LAYOUT, self._on_layout, cv.LATCHED_QOS)
        node.create_subscription(String, cv.TOPIC_MACHINE_CONFIG, self._on_config, cv.LATCHED_QOS)
        node.create_subscription(Float64MultiArray, cv.TOPIC_READBACK, self._on_readback, cv.LATCHED_QOS)
        node.create_subscription(Float64MultiArray, cv.TOPIC_BPM_X, lambda m: self._on_bpm(m, "x"),
                                 cv.STREAM_SUB_QOS)
        node.create_subscription(Float64MultiArray, cv.TOPIC_BPM_Y, lambda m: self._on_bpm(m, "y"),
                                 cv.STREAM_SUB_QOS)
        node.create_subscription(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, self._on_diag, cv.DIAGNOSTICS_QOS)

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
        self._wait(lambda: self._layout_doc is not None and self._config_text is not None
                   and self._readback is not None,
                   f"the layout ({cv.TOPIC_LAYOUT}), configuration ({cv.TOPIC_MACHINE_CONFIG}) and "
                   f"readback ({cv.TOPIC_READBACK})")
        self.layout, self.latency_pulses = cv.layout_from_document(self._layout_doc)
        cfg = parse_machine_document(yaml.safe_load(self._config_text), source=cv.TOPIC_MACHINE_CONFIG)
        self.model = DesignModel(cfg)
        lat = self.model.lattice
        if (lat.n_bpms, lat.n_quads) != (self.layout.n_bpms, self.layout.n_correctors):
            raise RuntimeError(f"configuration gives {lat.n_bpms} BPMs / {lat.n_quads} correctors, "
                               f"layout {self.layout.n_bpms} / {self.layout.n_correctors}")
        rev, at, x, y = self._readback
        if x.size != self.layout.n_correctors:
            raise RuntimeError(f"readback has {x.size} correctors, layout {self.layout.n_correctors}")
        self._revision, self._effective = rev, at
        self._used_through = 0
        # Current state: the latest BPM tag (the machine is the authority).
        self._wait(lambda: self._last_pulse > 0, f"the first BPM pulse ({cv.TOPIC_BPM_X})")
        self._target = self._latest_state()
        self._revision = self._target.corrector_revision
        self._effective = self._last_pulse
        self._first_pulse = self._last_pulse

    # ------------------------------------------------------------ plumbing
    def _spin(self):
        try:
            self._executor.spin()
        except Exception:  # noqa: BLE001 - context shut down (SIGINT / shutdown)
            pass

    def close(self) -> None:
        """Stop the background executor (the node stays the caller's)."""
        if self._executor is not None:
            self._executor.shutdown(timeout_sec=1.0)
            self._executor = None
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def _on_layout(self, msg: String):
        doc = json.loads(msg.data)
        with self._cond:
            self._layout_doc = doc
            self._cond.notify_all()

    def _on_config(self, msg: String):
        with self._cond:
            self._config_text = msg.data
            self._cond.notify_all()

    def _on_readback(self, msg: Float64MultiArray):
        rb = cv.decode_readback(msg)
        with self._cond:
            if self._readback is None or rb[0] >= self._readback[0]:
                self._readback = rb
            self._last_msg_t = time.monotonic()
            self._cond.notify_all()

    def _on_bpm(self, msg: Float64MultiArray, plane: str):
        f = cv.decode_bpm(msg)
        with self._cond:
            buf = self._frames[plane]
            buf[f.pulse_id] = f
            while len(buf) > MAX_BUFFERED_PULSES:
                buf.popitem(last=False)
            if f.pulse_id > self._last_pulse:
                self._last_pulse = f.pulse_id
            self._last_msg_t = time.monotonic()
            self._cond.notify_all()

    def _on_diag(self, msg: DiagnosticArray):
        now = time.monotonic()
        for st in msg.status:
            if st.level < DiagnosticStatus.ERROR or not st.name.startswith("linac_sim"):
                continue
            kv = {v.key: v.value for v in st.values}
            with self._cond:
                self._rejections.append((now, kv.get("topic", ""), st.message))
                del self._rejections[:-100]
                self._cond.notify_all()

    def _report(self, level: bytes, message: str, **values) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status.append(DiagnosticStatus(level=level, name=f"{self.node.get_name()}/ros_machine",
                                           message=message, hardware_id="clic_vacc",
                                           values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))
        try:
            self.pub_diag.publish(msg)
        except Exception:  # noqa: BLE001 - shutting down
            pass

    def _wait(self, ready: Callable[[], bool], what: str, since: float | None = None,
              topics: tuple[str, ...] = (), progress: Callable[[], int] | None = None) -> None:
        """Block until ready() (called under the lock).

        SettingError if the machine reports a rejection of one of `topics`
        after `since`. MachineTimeout after timeout_s without progress:
        without a `progress` counter, timeout_s in total (a request the
        machine never applies); with one, timeout_s since it last grew (an
        acquisition whose pulses stop coming).
        """
        start = last_change = time.monotonic()
        mark = progress() if progress else None
        with self._cond:
            while True:
                for t, topic, reason in self._rejections if topics else ():
                    if t >= since and topic in topics:
                        raise SettingError(f"machine rejected {topic}: {reason}")
                if ready():
                    return
                now = time.monotonic()
                if progress is not None and progress() != mark:
                    mark, last_change = progress(), now
                if now - last_change >= self.timeout_s:
                    silent = now - self._last_msg_t
                    why = (f"the machine has been silent for {silent:.1f} s" if silent >= self.timeout_s
                           else f"the machine is running (last pulse id {self._last_pulse}) but did not deliver")
                    text = f"timed out after {now - start:.1f} s waiting for {what}: {why}"
                    break
                self._cond.wait(timeout=min(0.2, self.timeout_s))
        self._report(DiagnosticStatus.ERROR, text, waiting_for=what)
        raise MachineTimeout(text)

    def _latest_state(self) -> MachineState:
        for plane in ("x", "y"):
            buf = self._frames[plane]
            if buf and next(reversed(buf)) == self._last_pulse:
                return buf[self._last_pulse].state
        return next(reversed(self._frames["x"].values())).state

    # ------------------------------------------------------------ interface
    def correctors(self) -> tuple[np.ndarray, np.ndarray]:
        with self._cond:
            _, _, x, y = self._readback
            return x.copy(), y.copy()

    @property
    def revision(self) -> int:
        return self._revision

    def set_correctors(self, x=None, y=None) -> None:
        n, limit = self.layout.n_correctors, self.layout.corrector_limit
        want = {}
        for plane, v in (("x", x), ("y", y)):
            if v is not None:
                try:
                    want[plane] = cv.check_kicks(v, n, limit, f"corrector {plane}")
                except ValueError as exc:
                    raise SettingError(str(exc)) from None
        if not want:
            return
        with self._cond:
            rev0 = self._readback[0]
        since = time.monotonic()
        topics = []
        if "x" in want:
            self.pub_x.publish(cv.float_multi_array(want["x"], "corrector"))
            topics.append(cv.TOPIC_SETPOINT_X)
        if "y" in want:
            self.pub_y.publish(cv.float_multi_array(want["y"], "corrector"))
            topics.append(cv.TOPIC_SETPOINT_Y)

        def echoed():
            rev, _, rx, ry = self._readback
            return rev > rev0 and all(np.array_equal(r, want[p]) for p, r in (("x", rx), ("y", ry)) if p in want)

        self._wait(echoed, f"the readback to echo the corrector setpoint (revision > {rev0})", since, tuple(topics))
        with self._cond:
            rev, at = self._readback[0], self._readback[1]
        self._revision, self._effective = rev, at
        self._target = MachineState(self._target.bunch_population, self._target.energy_offset,
                                    self._target.quad_scale_f, self._target.quad_scale_d, rev)
        self._requests += 1

    def set_condition(self, bunch_population=None, energy_offset=None, quad_scaling=None) -> None:
        t = self._target
        pop = t.bunch_population if bunch_population is None else float(bunch_population)
        delta = t.energy_offset if energy_offset is None else float(energy_offset)
        sf, sd = (t.quad_scale_f, t.quad_scale_d) if quad_scaling is None else (float(quad_scaling[0]),
                                                                                 float(quad_scaling[1]))
        target = MachineState(pop, delta, sf, sd, self._revision)
        if target == t:
            return  # the machine already runs (and its readings are tagged) with this state
        with self._cond:
            before = self._last_pulse
        since = time.monotonic()
        topics = []
        if pop != t.bunch_population:
            self.pub_pop.publish(Float64(data=pop))
            topics.append(cv.TOPIC_POPULATION)
        if delta != t.energy_offset:
            self.pub_delta.publish(Float64(data=delta))
            topics.append(cv.TOPIC_ENERGY_OFFSET)
        if (sf, sd) != (t.quad_scale_f, t.quad_scale_d):
            self.pub_quad.publish(cv.float_multi_array([sf, sd], "scale_f+scale_d"))
            topics.append(cv.TOPIC_QUAD_SCALING)
        found = []

        def tagged():
            for plane in ("x", "y"):
                for pid, f in self._frames[plane].items():
                    if pid > before and f.state == target:
                        found.append(pid)
                        return True
            return False

        self._wait(tagged, f"BPM readings tagged with {target}", since, tuple(topics))
        self._target, self._effective = target, min(found)
        self._requests += 1

    def state(self) -> MachineState:
        return self._target

    def acquire(self, n_pulses: int, upto_bpm: int | None = None) -> Acquisition:
        """Average n_pulses pulses taken under the state set last.

        upto_bpm is accepted and ignored: the machine reads every BPM on
        every pulse, as a real one does.
        """
        if n_pulses < 1:
            raise ValueError("n_pulses must be >= 1")
        first = max(self._effective, self._used_through + 1)
        target = self._target
        taken: list[int] = []
        counted: set[int] = set()

        def collect():
            bx, by = self._frames["x"], self._frames["y"]
            for pid in list(bx):
                if pid < first or pid in counted or len(taken) >= n_pulses:
                    continue
                fy = by.get(pid)
                if fy is None:
                    continue  # its y message not here (yet)
                counted.add(pid)
                if bx[pid].state == target and fy.state == target:
                    taken.append(pid)
                else:
                    self.discarded += 1
            return len(taken) >= n_pulses

        self._wait(collect, f"{n_pulses} pulses under {target} (from pulse {first})",
                   progress=lambda: len(counted))
        with self._cond:
            taken.sort()
            xs = [self._frames["x"][p].readings for p in taken]
            ys = [self._frames["y"][p].readings for p in taken]
            # pulses older than those used are never needed again
            for plane in ("x", "y"):
                buf = self._frames[plane]
                while buf and next(iter(buf)) <= taken[-1]:
                    buf.popitem(last=False)
        self._used_through = taken[-1]
        valid = np.all(np.isfinite(xs), axis=0) & np.all(np.isfinite(ys), axis=0)
        self._acquired += n_pulses
        return average_readings(xs, ys, valid, target, taken)

    def pulses_used(self) -> int:
        """Pulses acquired plus `latency_pulses` per applied request: the
        machine's own settling, counted as `InProcessMachine` counts it. The
        pulses that went by while messages travelled and the program
        computed are in `pulses_elapsed`."""
        return self._acquired + self._requests * self.latency_pulses

    def pulses_elapsed(self) -> int:
        """Machine pulses since this interface connected (wall-clock cost)."""
        with self._cond:
            return self._last_pulse - (self._first_pulse or self._last_pulse)
