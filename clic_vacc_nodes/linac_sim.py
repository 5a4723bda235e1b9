"""linac_sim: the virtual CLIC main linac as a ROS 2 node (the "machine").

It owns the lattice, the misalignments (seed or file) and the physics, and
behaves like a real linac seen through its control system; the topic
contract is msg_docs/topics.md. In short:

* publishes, once and latched, the design configuration (/clic/machine_config,
  no seed, no misalignments) and the layout (/clic/layout, JSON);
* pulses at ``rate_hz`` (0 = as fast as tracking allows) and publishes every
  pulse's BPM readings (/clic/bpm/x, /clic/bpm/y), each tagged with the pulse
  id, stamp and the machine state it was taken under, plus the simulation
  truth (/clic/truth/..., never for a correction);
* accepts corrector setpoints (full arrays or named partial updates), bunch
  population, energy offset and quadrupole chain scaling; every request is
  validated when it arrives, queued with the pulse id it becomes effective at
  (``latency_pulses`` later) and applied just before that pulse; the applied
  kicks are echoed on /clic/corrector/readback;
* rejects bad input (NaN/inf, wrong length, beyond limits, negative charge,
  unknown names) with the reason on /diagnostics, keeping its last good
  state, and keeps running.

Threads: the executor (main thread) runs the subscription callbacks, which
only validate and queue; a pulse thread runs the machine and publishes.
With ``log_dir`` set, an embedded `McapRecorder` logs every topic of the run
to one MCAP file.

    linac_sim --ros-args -p machine:=A -p seed:=3 -p latency_pulses:=2
    linac_sim --ros-args --params-file config/linac_sim.yaml
"""
from __future__ import annotations

import math
import os
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import yaml

import rclpy
import rclpy.utilities
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from clic_vacc_nodes import conversions as cv

NODE_NAME = "linac_sim"
STATUS_PERIOD_S = 1.0  # periodic OK status and readback republish
LINGER_S = 0.5  # after max_pulses: keep serving so reliable messages get out

# name -> (default, description, range (lo, hi) or None). Declared up front,
# read only (restart the node to change them), listed by --help.
PARAMETERS: dict[str, tuple[Any, str, tuple | None]] = {
    "machine": ("A", "machine configuration: 'A', 'B', 'C' (shipped) or a path to a machine YAML file", None),
    "seed": (0, "misalignment seed (10 um rms Gaussian offsets of quadrupoles, structures, BPMs); "
                "also seeds the BPM noise stream", (0, 2 ** 31 - 1)),
    "misalignment_file": ("", "optional .npz/.json misalignment file (m); overrides seed for the offsets", None),
    "rate_hz": (50.0, "pulse rate [Hz]; 0 = as fast as tracking allows", (0.0, 10000.0)),
    "bpm_resolution": (-1.0, "BPM resolution, rms Gaussian noise per reading [m]; negative = the machine "
                             "configuration's value", (-1.0, 1.0e-3)),
    "latency_pulses": (0, "setpoints and condition changes take effect this many pulses after the next one "
                          "(0 = at the next pulse)", (0, 1000)),
    "truth_profile_every": (0, "publish /clic/truth/emittance_profile at pulse 1 and every N pulses (full tracking); 0 = never",
                            (0, 1000000)),
    "log_dir": ("", "if non-empty, record every topic of the run to one MCAP file in this directory", None),
    "max_pulses": (0, "stop after this many pulses (0 = run until SIGINT)", (0, 2 ** 31 - 1)),
}


def usage() -> str:
    return cv.parameter_usage(
        NODE_NAME, ["Virtual CLIC main linac (ROS 2 node); topics documented in msg_docs/topics.md."],
        [(name, default, text, rng) for name, (default, text, rng) in PARAMETERS.items()])


def resolve_machine_file(machine: str) -> str:
    """Path of a machine YAML: an existing file or a shipped name ('A', ...)."""
    from clic_vacc.config import resolve_machine_file as resolve

    return resolve(machine)


@dataclass
class _Change:
    """A validated request waiting for its pulse."""

    kind: str  # x, y, named, population, energy_offset, quad_scaling
    value: Any
    topic: str
    effective: int  # first pulse id it applies to


@dataclass
class _Stats:
    rejected: int = 0
    accepted: int = 0
    last_status_t: float = field(default_factory=time.monotonic)
    last_status_pulse: int = 0


class LinacSim(Node):
    """The machine node. `start()` launches the pulse thread; `stop()` ends it."""

    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        from clic_vacc.config import parse_machine_document
        from clic_vacc.interface import InProcessMachine
        from clic_vacc.machine import Machine

        for name, (default, _, _) in PARAMETERS.items():
            self.declare_parameter(name, default, cv.parameter_descriptor(name, *PARAMETERS[name]))
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.params = p
        self.latency = int(p["latency_pulses"])
        self.rate_hz = float(p["rate_hz"])
        self.profile_every = int(p["truth_profile_every"])
        self.max_pulses = int(p["max_pulses"])

        path = resolve_machine_file(str(p["machine"]))
        with open(path, "r", encoding="utf-8") as fh:
            doc = yaml.safe_load(fh)
        cfg = parse_machine_document(doc, source=path)
        resolution = None if p["bpm_resolution"] < 0 else float(p["bpm_resolution"])
        self.machine = Machine(cfg, seed=int(p["seed"]), misalignment=p["misalignment_file"] or None,
                               bpm_resolution=resolution)
        if resolution is not None:
            entry = doc["parameters"]["bpm_resolution"]
            entry["value"] = resolution
            entry["why"] = f"set by the {NODE_NAME} parameter bpm_resolution"
        # The design configuration only: the YAML has no seed and no offsets.
        self.config_text = yaml.safe_dump(doc, sort_keys=False)
        # Layout exactly as the in-process interface reports it.
        self.layout = InProcessMachine(self.machine).layout
        self.n_bpms, self.n_corr = self.layout.n_bpms, self.layout.n_correctors
        self.limit = float(self.layout.corrector_limit)
        self.nominal_population = float(self.layout.nominal_population)
        self._names = cv.named_index(self.layout.corrector_names)
        self.hardware_id = f"clic_vacc/{cfg.name}"

        # state shared between callbacks (executor thread) and the pulse thread
        self._lock = threading.Lock()
        self._queue: deque[_Change] = deque()
        self._frozen = 0  # id of the last pulse whose settings are fixed
        self._revision = 0  # corrector setpoint revision (bumped per pulse with a corrector change)
        self._applied_at = 0
        self._stats = _Stats()
        self._diag_lock = threading.Lock()
        self._stop = threading.Event()
        self.done = threading.Event()  # pulse thread finished (max_pulses, error or stop)
        self._thread: threading.Thread | None = None
        self.pulses = 0
        self.error: BaseException | None = None

        # publishers
        self.pub_config = self.create_publisher(String, cv.TOPIC_MACHINE_CONFIG, cv.LATCHED_QOS)
        self.pub_layout = self.create_publisher(String, cv.TOPIC_LAYOUT, cv.LATCHED_QOS)
        self.pub_bpm_x = self.create_publisher(Float64MultiArray, cv.TOPIC_BPM_X, cv.STREAM_QOS)
        self.pub_bpm_y = self.create_publisher(Float64MultiArray, cv.TOPIC_BPM_Y, cv.STREAM_QOS)
        self.pub_readback = self.create_publisher(Float64MultiArray, cv.TOPIC_READBACK, cv.LATCHED_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, cv.DIAGNOSTICS_QOS)
        self.pub_truth = self.create_publisher(Float64MultiArray, cv.TOPIC_TRUTH_EMITTANCE, cv.STREAM_QOS)
        self.pub_profile = self.create_publisher(Float64MultiArray, cv.TOPIC_TRUTH_PROFILE, cv.STREAM_QOS)

        # subscriptions: validate and queue only
        self.create_subscription(Float64MultiArray, cv.TOPIC_SETPOINT_X,
                                 lambda m: self._on_array(m, "x", cv.TOPIC_SETPOINT_X), cv.COMMAND_QOS)
        self.create_subscription(Float64MultiArray, cv.TOPIC_SETPOINT_Y,
                                 lambda m: self._on_array(m, "y", cv.TOPIC_SETPOINT_Y), cv.COMMAND_QOS)
        self.create_subscription(JointState, cv.TOPIC_SETPOINT_NAMED, self._on_named, cv.COMMAND_QOS)
        self.create_subscription(Float64, cv.TOPIC_POPULATION, self._on_population, cv.COMMAND_QOS)
        self.create_subscription(Float64, cv.TOPIC_ENERGY_OFFSET, self._on_energy_offset, cv.COMMAND_QOS)
        self.create_subscription(Float64MultiArray, cv.TOPIC_QUAD_SCALING, self._on_quad_scaling, cv.COMMAND_QOS)

        self.pub_config.publish(String(data=self.config_text))
        self.pub_layout.publish(String(data=cv.layout_json(self.layout, self.latency)))
        self._publish_readback()
        self.get_logger().info(
            f"machine {cfg.name} ({path}): {self.n_bpms} BPMs, {self.n_corr} correctors, "
            f"{self.layout.bpm_s[-1]:.1f} m; rate {self.rate_hz:g} Hz (0 = free running), "
            f"latency {self.latency} pulses")

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="linac_sim_pulses", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    # ------------------------------------------------------------ diagnostics
    def _diag(self, level: bytes, name: str, message: str, values: dict) -> None:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status.append(DiagnosticStatus(
            level=level, name=name, message=message, hardware_id=self.hardware_id,
            values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()]))
        with self._diag_lock:
            self.pub_diag.publish(msg)

    def _reject(self, topic: str, reason: str, value: Any, level=DiagnosticStatus.ERROR) -> None:
        with self._lock:
            self._stats.rejected += 1
            after = self._frozen
        text = repr(value)
        if len(text) > 200:
            text = text[:197] + "..."
        self._diag(level, f"{NODE_NAME}/input", reason,
                   {"topic": topic, "value": text, "received_after_pulse": after})
        self.get_logger().warning(f"rejected {topic}: {reason}")

    def _queue_change(self, kind: str, value: Any, topic: str) -> None:
        with self._lock:
            after = self._frozen
            eff = after + 1 + self.latency
            self._queue.append(_Change(kind, value, topic, eff))
            self._stats.accepted += 1
        self._diag(DiagnosticStatus.OK, f"{NODE_NAME}/input", f"accepted, effective at pulse {eff}",
                   {"topic": topic, "received_after_pulse": after, "effective_pulse": eff})

    # --------------------------------------------------------------- inputs
    def _on_array(self, msg: Float64MultiArray, plane: str, topic: str) -> None:
        data = cv.from_float_array(msg.data)
        try:
            kicks = cv.check_kicks(data, self.n_corr, self.limit, f"corrector {plane}")
        except ValueError as exc:
            self._reject(topic, str(exc), data)
            return
        self._queue_change(plane, kicks, topic)

    def _on_named(self, msg: JointState) -> None:
        topic = cv.TOPIC_SETPOINT_NAMED
        names, pos = list(msg.name), cv.from_float_array(msg.position)
        value = dict(zip(names, pos.tolist()))
        if not names:
            self._reject(topic, "empty setpoint: no names", value, DiagnosticStatus.WARN)
            return
        if len(names) != pos.size:
            self._reject(topic, f"{len(names)} names but {pos.size} positions", value)
            return
        unknown = [n for n in names if n not in self._names]
        if unknown:
            self._reject(topic, f"unknown corrector name(s) {unknown[:5]} (expected e.g. "
                                f"'{self.layout.corrector_names[0]}/y')", value)
            return
        if len(set(names)) != len(names):
            self._reject(topic, "duplicate corrector names", value)
            return
        for n, v in zip(names, pos):
            if not math.isfinite(v):
                self._reject(topic, f"{n}: NaN or inf", value)
                return
            if abs(v) > self.limit:
                self._reject(topic, f"{n}: |{v:.6g}| rad beyond the corrector limit of {self.limit:g} rad", value)
                return
        self._queue_change("named", [(*self._names[n], float(v)) for n, v in zip(names, pos)], topic)

    def _on_population(self, msg: Float64) -> None:
        topic, v = cv.TOPIC_POPULATION, float(msg.data)
        hi = 2.0 * self.nominal_population
        if not math.isfinite(v):
            self._reject(topic, "bunch population: NaN or inf", v)
        elif v <= 0:
            self._reject(topic, f"bunch population must be > 0 particles, got {v:g}", v)
        elif v > hi:
            self._reject(topic, f"bunch population {v:g} beyond the limit of {hi:g} (2x nominal)", v)
        else:
            self._queue_change("population", v, topic)

    def _on_energy_offset(self, msg: Float64) -> None:
        topic, v = cv.TOPIC_ENERGY_OFFSET, float(msg.data)
        if not math.isfinite(v):
            self._reject(topic, "energy offset: NaN or inf", v)
        elif abs(v) > 0.1:
            self._reject(topic, f"energy offset {v:g} beyond |delta| <= 0.1", v)
        else:
            self._queue_change("energy_offset", v, topic)

    def _on_quad_scaling(self, msg: Float64MultiArray) -> None:
        topic, d = cv.TOPIC_QUAD_SCALING, cv.from_float_array(msg.data)
        if d.size != 2:
            self._reject(topic, f"quad scaling: expected 2 values [scale_f, scale_d], got {d.size}", d.tolist())
        elif not np.all(np.isfinite(d)):
            self._reject(topic, "quad scaling: NaN or inf", d.tolist())
        elif np.any((d < 0.5) | (d > 1.5)):
            self._reject(topic, f"quad scaling {d.tolist()} outside [0.5, 1.5]", d.tolist())
        else:
            self._queue_change("quad_scaling", (float(d[0]), float(d[1])), topic)

    # ---------------------------------------------------------------- pulses
    def _apply(self, changes: list[_Change], pulse_id: int) -> None:
        from clic_vacc.machine import SettingError

        m = self.machine
        corr_changed = False
        for ch in changes:
            try:
                if ch.kind in ("x", "y", "named"):
                    kx, ky = m.corrector_kicks()
                    if ch.kind == "x":
                        kx = ch.value
                    elif ch.kind == "y":
                        ky = ch.value
                    else:
                        for plane, i, v in ch.value:
                            (kx if plane == "x" else ky)[i] = v
                    m.set_corrector_kicks(x=kx, y=ky)
                    corr_changed = True
                elif ch.kind == "population":
                    m.set_bunch_population(ch.value)
                elif ch.kind == "energy_offset":
                    m.set_energy_offset(ch.value, mode="injection")
                elif ch.kind == "quad_scaling":
                    m.set_quad_scaling(*ch.value)
            except SettingError as exc:  # validated on arrival; belt and braces
                self._reject(ch.topic, f"rejected by the machine at pulse {pulse_id}: {exc}", ch.value)
        if corr_changed:
            with self._lock:
                self._revision += 1
                self._applied_at = pulse_id
            self._publish_readback()

    def _publish_readback(self) -> None:
        kx, ky = self.machine.corrector_kicks()
        with self._lock:
            rev, at = self._revision, self._applied_at
        self.pub_readback.publish(cv.readback_message(rev, at, kx, ky))

    def state(self):
        from clic_vacc.interface import MachineState

        c = self.machine.condition
        return MachineState(c.population, c.energy_offset, c.scale_f, c.scale_d, self._revision)

    def pulse_once(self) -> None:
        with self._lock:
            pid = self._frozen + 1
            due = []
            while self._queue and self._queue[0].effective <= pid:
                due.append(self._queue.popleft())
            self._frozen = pid
        if due:
            self._apply(due, pid)
        # the first pulse too, so a log always has the profile before any change
        profile = self.profile_every > 0 and (pid == 1 or pid % self.profile_every == 0)
        p = self.machine.pulse(profile=profile)
        if p.pulse_id != pid:
            raise RuntimeError(f"pulse id mismatch: machine {p.pulse_id}, node {pid}")
        stamp = self.get_clock().now().seconds_nanoseconds()
        st = self.state()
        self.pub_bpm_x.publish(cv.bpm_message(pid, stamp[0], stamp[1], st, p.bpm_x))
        self.pub_bpm_y.publish(cv.bpm_message(pid, stamp[0], stamp[1], st, p.bpm_y))
        self.pub_truth.publish(cv.float_multi_array([pid, p.truth.emittance_x, p.truth.emittance_y],
                                                    "pulse_id+eps_x+eps_y"))
        if profile:
            n = self.n_bpms
            self.pub_profile.publish(cv.float_multi_array(
                np.concatenate([[pid], p.truth.profile_y, p.truth.profile_x]),
                dims=[("pulse_id+eps_y+eps_x", 1 + 2 * n), ("bpm", n)]))
        self.pulses = pid

    def _status(self) -> None:
        now = time.monotonic()
        with self._lock:
            st = self._stats
            dt = now - st.last_status_t
            rate = (self.pulses - st.last_status_pulse) / dt if dt > 0 else 0.0
            st.last_status_t, st.last_status_pulse = now, self.pulses
            pending, rejected, accepted = len(self._queue), st.rejected, st.accepted
        s = self.state()
        self._diag(DiagnosticStatus.OK, f"{NODE_NAME}/machine", "running", {
            "pulse_id": self.pulses, "pulse_rate_hz": f"{rate:.1f}", "rate_hz_requested": self.rate_hz,
            "corrector_revision": s.corrector_revision, "bunch_population": s.bunch_population,
            "energy_offset": s.energy_offset, "quad_scale_f": s.quad_scale_f, "quad_scale_d": s.quad_scale_d,
            "latency_pulses": self.latency, "pending_changes": pending, "accepted_total": accepted,
            "rejected_total": rejected})
        self._publish_readback()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz if self.rate_hz > 0 else 0.0
        next_pulse = time.monotonic()
        next_status = next_pulse
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                if now >= next_status:
                    self._status()
                    next_status = now + STATUS_PERIOD_S
                if period and now < next_pulse:
                    self._stop.wait(min(next_pulse, next_status) - now)
                    continue
                self.pulse_once()
                if not period:
                    # free running: let the executor thread (setpoints) take
                    # the GIL now, not after the 5 ms switch interval
                    time.sleep(0)
                if period:
                    # fixed rate; after a stall, restart the schedule rather than burst
                    next_pulse = max(next_pulse + period, time.monotonic() - period)
                if self.max_pulses and self.pulses >= self.max_pulses:
                    self._status()
                    break
        except Exception as exc:  # noqa: BLE001 - context shut down under us, or a physics error
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                self.error = exc
                self.get_logger().error(f"pulse loop stopped: {type(exc).__name__}: {exc}")
        finally:
            self.done.set()


def _parse_cli(argv: Sequence[str]) -> tuple[bool, list[str]]:
    """(help requested, leftover non-ROS arguments)."""
    rest = rclpy.utilities.remove_ros_args(list(argv))[1:]
    return any(a in ("-h", "--help") for a in rest), [a for a in rest if a not in ("-h", "--help")]


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    want_help, extra = _parse_cli(argv)
    if want_help:
        print(usage())
        return 0
    if extra:
        print(f"{NODE_NAME}: unexpected argument(s) {extra}\n\n{usage()}", file=sys.stderr)
        return 2
    rclpy.init(args=argv)
    node = recorder = None
    executor = SingleThreadedExecutor()
    rc = 0
    try:
        node = LinacSim()
        executor.add_node(node)
        if node.params["log_dir"]:
            from clic_vacc_nodes.recorder import McapRecorder

            recorder = McapRecorder(all_topics=True, log_dir=node.params["log_dir"], prefix=NODE_NAME,
                                    node_name=f"{NODE_NAME}_recorder")
            executor.add_node(recorder)
            # let the recorder discover our topics before the first pulses
            executor.spin_once(timeout_sec=0.05)
        node.start()
        while rclpy.ok() and not node.done.is_set():
            executor.spin_once(timeout_sec=0.1)
        if node.done.is_set():
            deadline = time.monotonic() + LINGER_S
            while rclpy.ok() and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
        if node.error is not None:
            rc = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as exc:  # bad parameters, unreadable machine file ...
        print(f"{NODE_NAME}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        rc = 1
    finally:
        if node is not None:
            node.stop()
        if recorder is not None:
            recorder.close()
            print(f"{NODE_NAME}: wrote {recorder.message_count} messages to {recorder.path}", flush=True)
        if node is not None:
            print(f"{NODE_NAME}: stopped after {node.pulses} pulses", flush=True)
        for n in (recorder, node):
            if n is not None:
                try:
                    executor.remove_node(n)
                    n.destroy_node()
                except Exception:  # noqa: BLE001 - context already shut down by a signal
                    pass
        executor.shutdown(timeout_sec=0)
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
