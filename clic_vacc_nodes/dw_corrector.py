"""dw_corrector: beam-based alignment as an operator program over ROS.

Knows only what a control room knows (layout, design configuration, BPM
readings, readbacks of what it set) through `RosMachine`, and runs
`clic_vacc.correction.run_correction` unchanged: the same loop as the
offline studies. Default: dispersive-wakefield correction (DW, seed eq. 3)
with measured responses.

Every ROS parameter mirrors a field of `CorrectionSettings` (same name and
default; `schedule` is a YAML string), plus `timeout_s` and `linger_s`.

* /clic/correction/progress (std_msgs/String, JSON) after every window iteration;
* /clic/correction/summary (std_msgs/String, JSON, transient_local) at the end;
* SIGINT/SIGTERM: the run stops after the current window iteration, leaves
  the machine at the nominal condition, and the summary (status "stopped")
  lists every applied kick (from the readback). A second signal aborts at once.
* Exit status: 0 done or stopped, 3 machine timeout, 2 bad parameters, 1 other error.

    dw_corrector --ros-args -p method:=DW -p pulses:=2
    dw_corrector --ros-args --params-file config/dw_corrector.yaml
"""
from __future__ import annotations

import dataclasses
import json
import signal
import sys
import threading
import time
from typing import Any, Sequence

import yaml

import rclpy
import rclpy.utilities
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import String

from clic_vacc_nodes import conversions as cv

NODE_NAME = "dw_corrector"
EXIT_OK, EXIT_ERROR, EXIT_PARAMS, EXIT_TIMEOUT = 0, 1, 2, 3

# Descriptions and ranges of the CorrectionSettings fields (the dataclass
# gives names, types and defaults; a field missing here still gets declared).
NODE_PARAMS: dict[str, tuple[Any, str, tuple | None]] = {
    "timeout_s": (10.0, "longest wait for the machine (layout, readback, state change, pulses) [s]", (0.1, 3600.0)),
    "linger_s": (2.0, "keep the node (and its latched summary) alive this long after the end [s]", (0.0, 600.0)),
}


def _settings_fields():
    """(name, default, text, range) of every CorrectionSettings field, from its
    metadata (clic_vacc.correction is the one home of docs and ranges)."""
    from clic_vacc.correction import setting_docs

    out = []
    for d in setting_docs():
        default = d["default"]
        if isinstance(default, (list, dict)):
            default = yaml.safe_dump(default, default_flow_style=True).strip()  # YAML string
        text = d["doc"] + (f" [{d['unit']}]" if d["unit"] and d["unit"] != "1" else "")
        if d["choices"]:
            text += f" (one of {', '.join(d['choices'])})"
        rng = None if d["range"] is None else d["range"][:2]
        out.append((d["name"], default, text, rng))
    return out


def parameter_table():
    return _settings_fields() + [(k, d, t, r) for k, (d, t, r) in NODE_PARAMS.items()]


def usage() -> str:
    return cv.parameter_usage(
        NODE_NAME, ["Beam-based alignment over the clic_vacc ROS interface (default DW, measured responses).",
                    "Parameters mirror clic_vacc.correction.CorrectionSettings; topics in msg_docs/topics.md."],
        parameter_table())


def settings_from_node(node: Node):
    """Declare every parameter; -> (CorrectionSettings, node options dict)."""
    from clic_vacc.correction import CorrectionSettings

    values = {}
    for name, default, text, rng in parameter_table():
        node.declare_parameter(name, default, cv.parameter_descriptor(name, default, text, rng))
        values[name] = node.get_parameter(name).value
    opts = {k: values.pop(k) for k in NODE_PARAMS}
    fields = {f.name: f for f in dataclasses.fields(CorrectionSettings)}
    if "schedule" in values and isinstance(values["schedule"], str):
        sched = yaml.safe_load(values["schedule"]) or []
        if not isinstance(sched, list):
            raise ValueError(f"schedule must be a YAML list, got {values['schedule']!r}")
        values["schedule"] = sched
    values = {k: v for k, v in values.items() if k in fields}
    return CorrectionSettings.from_dict(values), opts


class _Stopper:
    """SIGINT/SIGTERM -> stop after the current step; a second one aborts."""

    def __init__(self, node: Node):
        self.node = node
        self.event = threading.Event()

    def __call__(self, signum, frame):
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()
        self.node.get_logger().warning(
            f"{signal.Signals(signum).name}: stopping after the current step (again to abort)")

    def install(self):
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)


class DwCorrector:
    """Runs one correction over a `RosMachine`, publishing progress and summary."""

    def __init__(self, node: Node, settings, opts: dict):
        self.node, self.settings, self.opts = node, settings, opts
        self.pub_progress = node.create_publisher(String, cv.TOPIC_PROGRESS, cv.COMMAND_QOS)
        self.pub_summary = node.create_publisher(String, cv.TOPIC_SUMMARY, cv.LATCHED_QOS)
        self.pub_diag = node.create_publisher(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, cv.DIAGNOSTICS_QOS)
        self.iface = None
        self.t0 = time.monotonic()

    def diag(self, level: bytes, message: str, **values):
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status.append(DiagnosticStatus(level=level, name=f"{NODE_NAME}/run", message=message,
                                           hardware_id="clic_vacc",
                                           values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))
        self.pub_diag.publish(msg)

    def _names(self, first: int, last: int) -> list[str]:
        names = self.iface.layout.corrector_names
        return [names[first], names[last]]

    def on_progress(self, ev) -> None:
        d = dataclasses.asdict(ev)
        d["corrector_names"] = self._names(ev.first_corrector, ev.last_corrector)
        d["corrector_range"] = [ev.first_corrector, ev.last_corrector]
        d["pulses_elapsed"] = self.iface.pulses_elapsed()
        d["elapsed_s"] = time.monotonic() - self.t0
        self.pub_progress.publish(String(data=json.dumps(cv.json_safe(d))))
        self.node.get_logger().info(
            f"window {ev.window + 1}/{ev.n_windows} it {ev.iteration} ({ev.method}, correctors "
            f"{ev.first_corrector}-{ev.last_corrector}): rms {ev.residual_before * 1e6:.2f} -> "
            f"{ev.residual_after * 1e6:.2f} um, {ev.pulses_used} pulses")

    def run(self, stop) -> tuple[int, dict]:
        from clic_vacc.correction import run_correction
        from clic_vacc_nodes.ros_machine import MachineTimeout, RosMachine

        summary: dict = {"status": "error", "stopped": False, "method": self.settings.method,
                         "response": self.settings.response, "settings": dataclasses.asdict(self.settings)}
        rc = EXIT_ERROR
        result = None
        try:
            self.iface = RosMachine(self.node, timeout_s=self.opts["timeout_s"])
            self.t0 = time.monotonic()
            self.diag(DiagnosticStatus.OK, "correction started", method=self.settings.method,
                      response=self.settings.response)
            result = run_correction(self.iface, self.settings, progress=self.on_progress, stop=stop)
            summary.update(status="stopped" if result.stopped else "done", stopped=bool(result.stopped))
            rc = EXIT_OK
        except MachineTimeout as exc:
            summary.update(status="timeout", error=str(exc))
            rc = EXIT_TIMEOUT
        except KeyboardInterrupt:
            summary.update(status="aborted", stopped=True, error="aborted by a second signal")
            rc = EXIT_OK
        except Exception as exc:  # noqa: BLE001 - reported in the summary and on diagnostics
            summary.update(error=f"{type(exc).__name__}: {exc}")
            rc = EXIT_ERROR
        summary["elapsed_s"] = time.monotonic() - self.t0
        if self.iface is not None:
            kx, ky = self.iface.correctors()  # what the machine echoed as applied
            summary.update(kicks_x=kx, kicks_y=ky, corrector_revision=self.iface.revision,
                           pulses_used=self.iface.pulses_used(), pulses_elapsed=self.iface.pulses_elapsed(),
                           pulses_discarded=self.iface.discarded)
        if result is not None:
            summary.update(windows=result.windows, n_windows=len({w["window"] for w in result.windows}))
        level = DiagnosticStatus.OK if rc == EXIT_OK else DiagnosticStatus.ERROR
        self.diag(level, f"correction {summary['status']}" + (f": {summary['error']}" if "error" in summary else ""))
        self.pub_summary.publish(String(data=json.dumps(cv.json_safe(summary))))
        return rc, summary


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    rest = rclpy.utilities.remove_ros_args(argv)[1:]
    if any(a in ("-h", "--help") for a in rest):
        print(usage())
        return EXIT_OK
    if rest:
        print(f"{NODE_NAME}: unexpected argument(s) {rest}\n\n{usage()}", file=sys.stderr)
        return EXIT_PARAMS
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    node = Node(NODE_NAME)
    stopper = _Stopper(node)
    stopper.install()
    rc = EXIT_ERROR
    corrector = None
    try:
        try:
            settings, opts = settings_from_node(node)
        except Exception as exc:  # noqa: BLE001 - rclpy parameter exceptions and ValueError
            hint = " (write doubles with a decimal point, e.g. 100.0)" if "'DOUBLE'" in str(exc) else ""
            print(f"{NODE_NAME}: bad parameters: {exc}{hint}", file=sys.stderr)
            return EXIT_PARAMS
        corrector = DwCorrector(node, settings, opts)
        rc, summary = corrector.run(stopper.event.is_set)
        print(f"{NODE_NAME}: {summary['status']} after {summary['elapsed_s']:.1f} s, "
              f"{summary.get('pulses_used', 0)} pulses used"
              + (f" ({summary['error']})" if "error" in summary else ""), flush=True)
        deadline = time.monotonic() + opts["linger_s"]
        while time.monotonic() < deadline:  # a second signal ends this early
            time.sleep(0.05)
    except KeyboardInterrupt:
        rc = EXIT_OK
    finally:
        if corrector is not None and corrector.iface is not None:
            corrector.iface.close()
        try:
            node.destroy_node()
        except Exception:  # noqa: BLE001
            pass
        rclpy.try_shutdown()
    return rc


if __name__ == "__main__":
    sys.exit(main())
