"""dw_corrector: beam-based alignment as an operator program over ROS.

Knows only what a control room knows (layout, design configuration, BPM
readings, readbacks of what it set) through `RosMachine`, and runs
`clic_vacc.correction.loop.run_correction` unchanged: the same loop as the
offline studies. Default: dispersive-wakefield correction (DW, seed eq. 3)
with measured responses; parameter `response` 'paper' takes them from the
models of the design configuration published on /clic/machine_config (the
seed's eqs. 1-3: the design machine with its wakes at full charge, the
wake-free optics for the reduced-charge test beams), 'wakefree' from the
wake-free optics alone; neither reads the live machine.

Every ROS parameter mirrors a field of `CorrectionSettings` (same name and
default; `schedule` is a YAML string), plus `timeout_s` and `linger_s`.

* /clic/correction/progress (std_msgs/String, JSON) after every window iteration;
* /clic/correction/summary (std_msgs/String, JSON, transient_local) at the end;
* logs its phases from the start (connecting, connected, correcting), every
  window iteration, a heartbeat every few seconds in between (pulses used,
  discarded, missed and the missed-pulse rate), and the outcome;
* SIGINT/SIGTERM: the run stops within one pulse wait (0.1 s). A second
  signal aborts at once (status "aborted").
* Someone else changing the machine under it (a condition or corrector
  change, a restart, a second machine on its topics) stops the run at once
  with status "foreign_change" and the cause; it never re-measures over a
  foreign change and never undoes it. A request of someone else's that the
  machine rejected is not ours: reported (WARN, throttled; /diagnostics; the
  summary's `foreign_rejections`), and the correction goes on.
* Every end but success (stop, foreign change, timeout, machine lost,
  error) puts back what the run changed, where the machine still answers
  and nobody else changed that setting: the kicks of the last completed
  window iteration (those found at start if none completed: a completed
  iteration is a consistent correction, a probe kick is not) and the beam
  condition found at start. The summary (`restored`, `unchanged`, `left`
  with the reason) and the log say what was put back and what was left.
  Nothing is put back after a restart of the machine or with a second
  machine on the topics.

Exit status (msg_docs/topics.md): 0 done, 130 stopped by the user
(SIGINT/SIGTERM), 3 timeout, 4 machine lost, 5 foreign change, 2 bad
parameters, 1 other error.

    dw_corrector --ros-args -p method:=DW -p pulses:=2
    dw_corrector --ros-args --params-file config/dw_corrector.yaml
"""
from __future__ import annotations

import dataclasses
import json
import math
import signal
import sys
import threading
import time
from typing import Any, Sequence

import numpy as np
import yaml

from rclpy.node import Node
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_msgs.msg import String

from clic_vacc.control.pulse_matcher import DUPLICATE_NODE, PULSE_IDS_RESET, REVISION_WENT_BACK, SECOND_PUBLISHER
from clic_vacc_nodes import conversions as cv
from clic_vacc_nodes.node_main import BadParameters, run_main, split_args

NODE_NAME = "dw_corrector"
EXIT_OK, EXIT_ERROR, EXIT_PARAMS, EXIT_TIMEOUT, EXIT_MACHINE_LOST, EXIT_FOREIGN = 0, 1, 2, 3, 4, 5
EXIT_STOPPED = 130  # 128 + SIGINT: the shell's "interrupted"
# (status in the summary, exit status, meaning): the --help text and msg_docs/topics.md
EXIT_CODES = (
    ("done", EXIT_OK, "the correction ran to the end"),
    ("stopped / aborted", EXIT_STOPPED, "SIGINT/SIGTERM (aborted: a second one, during the clean-up)"),
    ("timeout", EXIT_TIMEOUT, "the machine did not confirm a request, or sent no pulse under the requested "
                              "state, for timeout_s (also: no machine at start)"),
    ("machine_lost", EXIT_MACHINE_LOST, "the connected machine fell silent for timeout_s"),
    ("foreign_change", EXIT_FOREIGN, "someone else changed the machine (condition, correctors), it restarted "
                                     "(pulse ids or revision went back), or a second machine shares its topics"),
    ("-", EXIT_PARAMS, "bad parameters"),
    ("error", EXIT_ERROR, "any other error (the summary says which)"),
)
HEARTBEAT_S = 5.0  # log a line at least this often while the correction runs
# foreign changes after which nothing is put back: the machine restarted (its
# state is its own start state) or a second machine shares the topics
RESTART_OR_SECOND_MACHINE = (REVISION_WENT_BACK, PULSE_IDS_RESET, SECOND_PUBLISHER, DUPLICATE_NODE)

# Descriptions and ranges of the CorrectionSettings fields (the dataclass
# gives names, types and defaults; a field missing here still gets declared).
NODE_PARAMS: dict[str, tuple[Any, str, tuple | None]] = {
    "timeout_s": (10.0, "longest wait for the machine (layout, readback, state change, pulses) [s]", (0.1, 3600.0)),
    "linger_s": (2.0, "keep the node (and its latched summary) alive this long after the end [s]", (0.0, 600.0)),
    "mode": ("procedure", "'procedure': one correction on a dedicated machine, then exit; 'feedback': interleaved "
             "test pulses (a test-pulse pattern) and small window steps while the machine delivers beam, until "
             "stopped (clic_vacc.correction.feedback)", None),
    "feedback_every": (10, "feedback: a test pulse every this many pulses", (2, 1000000)),
    "feedback_averages": (2, "feedback: pattern cycles averaged per window step", (1, 100000)),
    "feedback_gain": (0.3, "feedback: fraction of each window's solution applied", (0.001, 1.0)),
    "feedback_line_every": (0, "feedback: 0, or pulses (>= 2) per step of a whole-line orbit feedback beside the window "
                            "steps, toward the golden orbit (the nominal readings averaged at start); each window "
                            "step moves the golden orbit over its correctors' span only (DW-golden)", (0, 1000000)),
    "feedback_line_gain": (0.5, "feedback: gain of the whole-line orbit feedback", (0.001, 1.0)),
    "feedback_golden_pulses": (100, "feedback: nominal pulses averaged at start for the golden orbit (with "
                               "feedback_line_every)", (1, 100000)),
    "feedback_window_reference": ("zero", "feedback (with feedback_line_every): what each window step's trajectory "
                                  "term steers toward, 'zero' (the BPM centres, as the procedure: DW-golden) or "
                                  "'target' (the golden orbit as the earlier window steps moved it: DW-guarded; "
                                  "docs/operation.md, \"The DW-golden runaway\")", None),
    "feedback_burst_s": (0.0, "feedback (with feedback_line_every): 0 (off), or machine time [s] (pulse ids, 50 per s) "
                         "of window steps, after which the test pattern is switched off and the whole-line orbit "
                         "feedback alone holds the golden orbit the window steps left, until stopped (the study's "
                         "DW-guarded:k/T; clic_vacc.correction.feedback.run_feedback_burst)", None),
}
MODES = ("procedure", "feedback")


def _settings_fields():
    """(name, default, text, range) of every CorrectionSettings field, from its
    metadata (clic_vacc.correction.loop is the one home of docs and ranges)."""
    from clic_vacc.correction.settings import setting_docs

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
                    "Parameters mirror clic_vacc.correction.settings.CorrectionSettings; topics in msg_docs/topics.md."],
        parameter_table(),
        ["exit status:"] + [f"  {code:3d}  {status}: {text}" for status, code, text in EXIT_CODES])


def settings_from_node(node: Node):
    """Declare every parameter; -> (CorrectionSettings, node options dict).

    rclpy refuses values outside the declared ranges (ParameterException,
    with the reason); CorrectionSettings' own checks raise BadParameters."""
    from clic_vacc.correction.feedback import WINDOW_REFERENCES
    from clic_vacc.correction.settings import CorrectionSettings

    values = {}
    for name, default, text, rng in parameter_table():
        node.declare_parameter(name, default, cv.parameter_descriptor(name, default, text, rng))
        values[name] = node.get_parameter(name).value
    opts = {k: values.pop(k) for k in NODE_PARAMS}
    if opts["mode"] not in MODES:
        raise BadParameters(f"bad parameters: mode must be one of {', '.join(MODES)}, got {opts['mode']!r}")
    fields = {f.name: f for f in dataclasses.fields(CorrectionSettings)}
    try:
        if "schedule" in values and isinstance(values["schedule"], str):
            sched = yaml.safe_load(values["schedule"]) or []
            if not isinstance(sched, list):
                raise ValueError(f"schedule must be a YAML list, got {values['schedule']!r}")
            values["schedule"] = sched
        values = {k: v for k, v in values.items() if k in fields}
        settings = CorrectionSettings.from_dict(values)
        if opts["mode"] == "feedback" and opts["feedback_line_every"] == 1 and settings.method != "one-to-one":
            # refused here, before the node touches the machine (run_feedback refuses it too, later)
            raise ValueError(f"feedback_line_every must be 0 or >= 2 pulses beside the test beams of "
                             f"{settings.method!r} (a test pulse pairs with nominal pulses of its own kicks)")
        reference = opts["feedback_window_reference"]
        if reference not in WINDOW_REFERENCES:
            raise ValueError(f"feedback_window_reference must be one of {', '.join(WINDOW_REFERENCES)}, got {reference!r}")
        if reference != "zero" and not (opts["mode"] == "feedback" and opts["feedback_line_every"] > 0):
            # refused before the machine, as FeedbackSettings would refuse it only after the start-up
            raise ValueError(f"feedback_window_reference {reference!r} steers toward the line feedback's golden "
                             f"orbit: it needs mode feedback with feedback_line_every > 0 (got mode "
                             f"{opts['mode']!r}, feedback_line_every {opts['feedback_line_every']})")
        burst = opts["feedback_burst_s"]
        if isinstance(burst, bool) or not isinstance(burst, (int, float)) or not math.isfinite(burst) or burst < 0:
            raise ValueError(f"feedback_burst_s must be 0 (off) or a finite machine time > 0 s, got {burst!r}")
        if burst > 0 and not (opts["mode"] == "feedback" and opts["feedback_line_every"] > 0):
            # the hold after the burst is the line feedback: without it there is nothing to hold the orbit
            raise ValueError(f"feedback_burst_s {burst:g} s ends the window steps and leaves the line feedback "
                             f"holding the orbit: it needs mode feedback with feedback_line_every > 0 (got mode "
                             f"{opts['mode']!r}, feedback_line_every {opts['feedback_line_every']})")
        return settings, opts
    except (ValueError, TypeError, yaml.YAMLError) as exc:
        raise BadParameters(f"bad parameters: {exc}") from None


# the log's words for FeedbackSettings.window_reference
WINDOW_TOWARD = {"zero": "zero (the BPM centres; DW: DW-golden)",
                 "target": "the golden orbit as the earlier steps moved it (DW: DW-guarded)"}


def feedback_settings(opts: dict, settings, golden=None):
    """The FeedbackSettings of the node's feedback_* options (settings: the CorrectionSettings);
    golden: the (x, y) orbit found at start [m], given with feedback_line_every > 0."""
    from clic_vacc.correction.feedback import FeedbackSettings

    line = dict(line_every=None)
    if opts["feedback_line_every"] > 0:
        line = dict(line_every=opts["feedback_line_every"], line_gain=opts["feedback_line_gain"], golden=golden)
    return FeedbackSettings(every=opts["feedback_every"], averages=opts["feedback_averages"],
                            gain=opts["feedback_gain"], responses_from=settings.response,
                            window_reference=opts["feedback_window_reference"], **line)


def burst_pulses(opts: dict) -> int:
    """The burst's machine pulses of the node's feedback_burst_s (0: no burst): pulse n at n / 50 s."""
    from clic_vacc.correction.strategies import machine_pulses as of_seconds

    burst = float(opts.get("feedback_burst_s", 0.0))
    return of_seconds(burst) if burst > 0 else 0


class _Stopper:
    """SIGINT/SIGTERM -> stop (within one pulse wait); a second one aborts."""

    def __init__(self, node: Node):
        self.node = node
        self.event = threading.Event()
        self.count = 0

    def __call__(self, signum, frame):
        self.count += 1
        if self.event.is_set():
            raise KeyboardInterrupt
        self.event.set()
        self.node.get_logger().warning(
            f"{signal.Signals(signum).name}: stopping (again to abort)")

    def install(self):
        signal.signal(signal.SIGINT, self)
        signal.signal(signal.SIGTERM, self)


def _settings_now(it) -> dict:
    """The machine's settings as the interface knows them (readback, state), by setting name."""
    kx, ky = it.correctors()
    s = it.state()
    return {"kicks_x": kx, "kicks_y": ky, "bunch_population": s.bunch_population,
            "energy_offset_mode": s.energy_offset_mode, "energy_offset": s.energy_offset,
            "quad_scaling": (s.quad_scale_f, s.quad_scale_d)}


def exit_status(exc: BaseException | None, stopped: bool = False) -> tuple[str, int]:
    """(summary status, exit status) of a run that ended with `exc` (None: it returned)."""
    from clic_vacc_nodes.ros_machine import ForeignChange, MachineLost, MachineTimeout, StopRequested

    if exc is None:
        return ("stopped", EXIT_STOPPED) if stopped else ("done", EXIT_OK)
    for typ, status, code in ((StopRequested, "stopped", EXIT_STOPPED), (KeyboardInterrupt, "aborted", EXIT_STOPPED),
                              (ForeignChange, "foreign_change", EXIT_FOREIGN),
                              (MachineLost, "machine_lost", EXIT_MACHINE_LOST),
                              (MachineTimeout, "timeout", EXIT_TIMEOUT)):
        if isinstance(exc, typ):
            return status, code
    return "error", EXIT_ERROR


class DwCorrector:
    """Runs one correction over a `RosMachine`, publishing progress and summary."""

    def __init__(self, node: Node, settings, opts: dict):
        self.node, self.settings, self.opts = node, settings, opts
        self.pub_progress = node.create_publisher(String, cv.node_topic(cv.TOPIC_PROGRESS), cv.PROGRESS_QOS,
                                                  event_callbacks=cv.publisher_events())
        self.pub_summary = node.create_publisher(String, cv.node_topic(cv.TOPIC_SUMMARY), cv.LATCHED_QOS,
                                                 event_callbacks=cv.publisher_events())
        self.pub_diag = node.create_publisher(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, cv.DIAGNOSTICS_QOS,
                                              event_callbacks=cv.publisher_events())
        self.iface = None
        self.t0 = time.monotonic()
        self.windows: list[dict] = []  # from the progress events (a stopped run has no result)
        self.n_windows = 0
        self.last_kicks = None  # kicks after the last completed window iteration (feedback: the last step applied)
        self.line_steps = 0  # the feedback's whole-line steps applied so far (feedback_line_every)
        self.burst_end = None  # feedback_burst_s: the burst's end (run_feedback_burst's dict, and when)
        self._last_log = time.monotonic()

    def info(self, line: str) -> None:
        self._last_log = time.monotonic()
        self.node.get_logger().info(line)

    def diag(self, level: bytes, message: str, **values):
        msg = DiagnosticArray()
        msg.header.stamp = self.node.get_clock().now().to_msg()
        msg.status.append(DiagnosticStatus(level=level, name=cv.status_name(self.node, "run"), message=message,
                                           hardware_id="clic_vacc",
                                           values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))
        self.pub_diag.publish(msg)

    def _names(self, first: int, last: int) -> list[str]:
        names = self.iface.layout.corrector_names
        return [names[first], names[last]]

    def _counts(self) -> str:
        it = self.iface
        missed, rate = it.missed()
        return (f"{it.pulses_used()} pulses used, {it.pulses_elapsed()} elapsed, {it.discarded} discarded, "
                f"{missed} missed ({100 * rate:.2f} % missed-pulse rate)")

    def on_progress(self, ev) -> None:
        d = dataclasses.asdict(ev)
        d["corrector_names"] = self._names(ev.first_corrector, ev.last_corrector)
        d["corrector_range"] = [ev.first_corrector, ev.last_corrector]
        d["pulses_elapsed"] = self.iface.pulses_elapsed()
        d["elapsed_s"] = time.monotonic() - self.t0
        self.pub_progress.publish(String(data=json.dumps(cv.json_safe(d))))
        self.windows.append({k: d[k] for k in ("window", "iteration", "pass_index", "method", "first_corrector",
                                                "last_corrector", "residual_before", "residual_after",
                                                "pulses_used")})
        self.last_kicks = (np.array(ev.kicks_x), np.array(ev.kicks_y))
        self._last_step = f"window {ev.window + 1}/{ev.n_windows}, iteration {ev.iteration}"
        self.info(
            f"window {ev.window + 1}/{ev.n_windows} it {ev.iteration} ({ev.method}, correctors "
            f"{ev.first_corrector}-{ev.last_corrector}): rms {ev.residual_before * 1e6:.2f} -> "
            f"{ev.residual_after * 1e6:.2f} um, {ev.pulses_used} pulses")

    def on_feedback_step(self, entry: dict) -> None:
        """One window step of the feedback: progress message, the kicks known, a line every 10 steps."""
        d = dict(entry, method=self.settings.method, mode="feedback",
                 corrector_names=self._names(entry["first_corrector"], entry["last_corrector"]),
                 corrector_range=[entry["first_corrector"], entry["last_corrector"]],
                 pulses_elapsed=self.iface.pulses_elapsed(), elapsed_s=time.monotonic() - self.t0,
                 beam=self.iface.beam_account())
        self.pub_progress.publish(String(data=json.dumps(cv.json_safe(d))))
        self.windows.append({k: v for k, v in entry.items() if not k.startswith("kicks")})
        self.last_kicks = (np.array(entry["kicks_x"]), np.array(entry["kicks_y"]))
        self._last_step = f"feedback step {entry['step']}"
        if entry["step"] % 10 == 0:
            self.info(f"feedback step {entry['step']} (window {entry['window'] + 1}/{self.n_windows}): rms nominal y "
                      f"{entry['rms_nominal_y'] * 1e6:.2f} um, {entry['pulses_used']} pulses, beam {d['beam']}")

    def on_feedback_kicks(self, applied: dict) -> None:
        """Every kick change of the feedback the machine confirmed, a whole-line step as a window
        step: after a stop or a fault these are the kicks of the last completed step."""
        self.last_kicks = (np.array(applied["kicks_x"]), np.array(applied["kicks_y"]))
        self.line_steps = int(applied["line_steps"])
        n = self.line_steps
        self._last_step = (f"feedback line step {n}, after {len(self.windows)} window step(s)" if n
                           else f"feedback step {len(self.windows)}")  # the window step about to be reported

    def on_burst_end(self, burst: dict) -> None:
        """The burst of window steps ended (feedback_burst_s): the pattern is off, the line feedback alone
        holds the golden orbit from here. Said in the log, on /diagnostics, on progress (event
        'burst_ended') and, at the end, in the summary (`burst`)."""
        from clic_vacc.engine.ground_motion import PULSE_RATE

        it = self.iface
        end = dict(burst, burst_s=float(self.opts["feedback_burst_s"]), ended=True,
                   machine_s=burst["machine_pulses"] / PULSE_RATE, pulses_elapsed=it.pulses_elapsed(),
                   elapsed_s=time.monotonic() - self.t0)
        self.burst_end = end
        b = end["beam"]
        self.info(f"feedback burst ended after {end['machine_s']:.1f} s of machine time of window steps "
                  f"({end['machine_pulses']} pulses by pulse ids, {end['steps']} window steps, {end['line_steps']} "
                  f"line steps; {end['pulses_elapsed']} pulses since connecting); test pattern off, the whole-line "
                  f"orbit feedback alone holds the golden orbit the steps left; beam {b}")
        self.diag(DiagnosticStatus.OK, "feedback burst ended: test pattern off, line feedback holding",
                  burst_s=end["burst_s"], machine_s=f"{end['machine_s']:.2f}", window_steps=end["steps"],
                  line_steps=end["line_steps"], pulses_elapsed=end["pulses_elapsed"],
                  pulses_test_pattern=b.get("pulses_test_pattern"), test_fraction=b.get("test_fraction"))
        msg = dict(end, event="burst_ended", method=self.settings.method, mode="feedback")
        self.pub_progress.publish(String(data=json.dumps(cv.json_safe(msg))))

    def _heartbeat(self, done: threading.Event) -> None:
        """A line at least every HEARTBEAT_S while the correction runs."""
        while not done.wait(min(1.0, HEARTBEAT_S / 5)):
            if self.iface is None or time.monotonic() - self._last_log < HEARTBEAT_S:
                continue
            w = self.windows[-1]["window"] + 2 if self.windows else 1
            doing = f"working on window {w}/{self.n_windows}" if self.burst_end is None else \
                f"holding the golden orbit ({self.line_steps} line steps; the burst ended)"
            try:
                self.info(f"{doing}: {self._counts()}")
            except Exception:  # noqa: BLE001 - shutting down
                return

    def _restore(self, failure: BaseException | None, summary: dict) -> None:
        """After any end but success: put back what the run changed, where the
        machine still answers and nobody else changed that setting: the
        kicks of the last completed window iteration (those found at start
        if none completed) and the beam condition found at start.
        summary gets `restored`, `unchanged` and `left` (setting, value, why).
        Waits without the stop check (a second signal aborts)."""
        from clic_vacc_nodes.ros_machine import StopRequested

        it = self.iface
        it.stop = None
        found = it.found
        if self.last_kicks is not None:
            kicks, kicks_from = self.last_kicks, f"the last completed window iteration ({self._last_step})"
        else:
            kicks, kicks_from = it.found_kicks, "as found at start (no window iteration completed)"
        wanted = [("kicks_x", kicks[0], kicks_from), ("kicks_y", kicks[1], kicks_from),
                  ("bunch_population", found.bunch_population, "as found at start"),
                  ("energy_offset_mode", found.energy_offset_mode, "as found at start"),
                  ("energy_offset", found.energy_offset, "as found at start"),
                  ("quad_scaling", (found.quad_scale_f, found.quad_scale_d), "as found at start")]
        restored, unchanged, left = [], [], []
        summary.update(restored=restored, unchanged=unchanged, left=left)

        def leave(settings, why):
            left.extend({"setting": k, "wanted": v, "why": why} for k, v, _ in settings)

        kind = getattr(failure, "kind", "")
        if kind in RESTART_OR_SECOND_MACHINE:
            leave(wanted, f"not ours to set: {kind} (a restarted machine has its own state; two machines "
                          f"on the topics would both take a request)")
            self._log_restore(summary)
            return
        try:
            if isinstance(failure, StopRequested) or failure is None:
                it.finish_pending()  # a request the stop interrupted: its effect first
            else:
                it.resync()  # the state as it is now, after the failure
            if self.opts.get("mode") == "feedback":
                from clic_vacc.engine.test_pattern import TestPattern
                it.set_test_pattern(TestPattern())  # no test pulse outlives the feedback
                summary["test_pattern"] = "off"
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - the machine does not answer: nothing can be put back
            leave(wanted, f"the machine does not answer ({type(exc).__name__}: {exc})")
            self._log_restore(summary)
            return
        others = it.changed_by_others()
        now = _settings_now(it)
        todo = []
        for k, v, source in wanted:
            if k in others:
                left.append({"setting": k, "wanted": v, "now": now[k], "why": others[k]})
            else:
                todo.append((k, v, source))
        try:
            s = it.state()
            todo_map = {k: v for k, v, _ in todo}
            for k, v, source in todo:
                same = np.array_equal(now[k], v) if k.startswith("kicks") else now[k] == v
                (unchanged if same else restored).append({"setting": k, "value": v, "source": source})
            set_kicks = {k[-1]: todo_map[k] for k in ("kicks_x", "kicks_y") if k in todo_map
                         and not np.array_equal(now[k], todo_map[k])}
            if set_kicks:
                it.set_correctors(**set_kicks)
            cond = {}
            if "bunch_population" in todo_map:
                cond["bunch_population"] = todo_map["bunch_population"]
            if "energy_offset" in todo_map or "energy_offset_mode" in todo_map:
                cond["energy_offset"] = todo_map.get("energy_offset", s.energy_offset)
                cond["energy_offset_mode"] = todo_map.get("energy_offset_mode", s.energy_offset_mode)
            if "quad_scaling" in todo_map:
                cond["quad_scaling"] = todo_map["quad_scaling"]
            if cond:
                it.set_condition(**cond)
        except (KeyboardInterrupt, SystemExit):
            raise
        except Exception as exc:  # noqa: BLE001 - reported; what was not confirmed is left
            why = f"{type(exc).__name__}: {exc}"
            summary["restore_error"] = why
            now = _settings_now(it)
            for entry in list(restored):
                k = entry["setting"]
                done = np.array_equal(now[k], entry["value"]) if k.startswith("kicks") else now[k] == entry["value"]
                if not done:
                    restored.remove(entry)
                    left.append({"setting": k, "wanted": entry["value"], "now": now[k],
                                 "why": f"the restore failed: {why}"})
        self._log_restore(summary)

    def _log_restore(self, summary: dict) -> None:
        def names(entries, with_why=False):
            return ", ".join(e["setting"] + (f" ({e['why']})" if with_why else "") for e in entries) or "nothing"

        line = (f"clean-up: restored {names(summary['restored'])}; unchanged {names(summary['unchanged'])}; "
                f"left {names(summary['left'], with_why=True)}")
        (self.node.get_logger().warning if summary["left"] else self.info)(line)

    def run(self, stop: threading.Event) -> tuple[int, dict]:
        from clic_vacc.correction.loop import run_correction
        from clic_vacc.correction.solver import windows_for
        from clic_vacc_nodes.ros_machine import ForeignChange, RosMachine, StopRequested

        s = self.settings
        summary: dict = {"status": "error", "stopped": False, "method": s.method, "mode": self.opts.get("mode"),
                         "response": s.response, "settings": dataclasses.asdict(s)}
        if self.opts.get("mode") == "feedback":
            summary["window_reference"] = self.opts["feedback_window_reference"]
            summary["burst_s"] = float(self.opts.get("feedback_burst_s", 0.0))
        result = None
        failure: BaseException | None = None
        beat_done = threading.Event()
        beat = threading.Thread(target=self._heartbeat, args=(beat_done,), name="heartbeat", daemon=True)
        beat.start()
        try:
            try:
                self.iface = RosMachine(self.node, timeout_s=self.opts["timeout_s"], stop=stop.is_set,
                                        log=self.info)
                self.start_kicks = self.iface.correctors()
                self.n_windows = len(windows_for(self.iface.layout, s)) * s.passes
                self.t0 = time.monotonic()
                self.diag(DiagnosticStatus.OK, "correction started", method=s.method, response=s.response)
                self.info(f"correcting: {s.method}, {s.response} responses, {self.n_windows} window(s), "
                          f"{s.pulses} pulse(s) per reading")
                if self.opts.get("mode") == "feedback":
                    from clic_vacc.correction.feedback import run_feedback
                    golden = None
                    if self.opts["feedback_line_every"] > 0:  # the golden orbit: the orbit found at start
                        g = self.iface.acquire(self.opts["feedback_golden_pulses"])
                        golden = (g.x, g.y)
                        self.info(f"feedback: whole-line orbit feedback every {self.opts['feedback_line_every']} "
                                  f"pulses, gain {self.opts['feedback_line_gain']}, toward the orbit of {g.n_pulses} "
                                  f"pulses at start")
                    fb = feedback_settings(self.opts, s, golden)
                    self.info(f"feedback: a test pulse every {fb.every} pulses, gain {fb.gain}, until stopped"
                              + ("" if fb.line_every is None else
                                 f"; window steps toward {WINDOW_TOWARD[fb.window_reference]} "
                                 f"(feedback_window_reference {fb.window_reference!r})"))
                    burst = burst_pulses(self.opts)
                    if burst:
                        from clic_vacc.correction.feedback import run_feedback_burst
                        self.info(f"feedback: a burst: window steps for {self.opts['feedback_burst_s']:g} s of machine "
                                  f"time ({burst} pulses by pulse ids), then the test pattern off and the whole-line "
                                  f"orbit feedback alone holding the golden orbit they left, until stopped")
                        result = run_feedback_burst(self.iface, s, fb, burst, stop=stop.is_set,
                                                    progress=self.on_feedback_step, applied=self.on_feedback_kicks,
                                                    burst_ended=self.on_burst_end)
                    else:
                        result = run_feedback(self.iface, s, fb, stop=stop.is_set, progress=self.on_feedback_step,
                                              applied=self.on_feedback_kicks)
                    summary.update(mode="feedback", beam=self.iface.beam_account(), steps=len(result.steps),
                                   line_steps=result.line_steps)
                else:
                    result = run_correction(self.iface, s, progress=self.on_progress, stop=stop.is_set)
            except ForeignChange as exc:
                failure = exc
                summary.update(foreign_change=exc.kind, cause=exc.cause)
            except Exception as exc:  # noqa: BLE001 - reported in the summary and on diagnostics
                failure = exc
            if self.iface is not None and (failure is not None or result.stopped):
                self._restore(failure, summary)  # every end but success puts back what it changed
        except KeyboardInterrupt as exc:
            failure = exc
        finally:
            beat_done.set()
        status, rc = exit_status(failure, stopped=bool(result is not None and result.stopped))
        summary.update(status=status, stopped=rc == EXIT_STOPPED)
        if failure is not None and not isinstance(failure, StopRequested):
            text = "aborted by a second signal" if isinstance(failure, KeyboardInterrupt) else (
                str(failure) if status != "error" else f"{type(failure).__name__}: {failure}")
            summary["error"] = text
        summary["elapsed_s"] = time.monotonic() - self.t0
        if self.iface is not None:
            kx, ky = self.iface.correctors()  # what the machine echoed as applied
            missed, rate = self.iface.missed()
            summary.update(kicks_x=kx, kicks_y=ky, corrector_revision=self.iface.revision,
                           pulses_used=self.iface.pulses_used(), pulses_elapsed=self.iface.pulses_elapsed(),
                           pulses_discarded=self.iface.discarded, pulses_missed=missed, missed_pulse_rate=rate,
                           foreign_rejections=self.iface.foreign_rejections,
                           foreign_rejected_requests=list(self.iface.requests.foreign_rejection_log))
            if summary["mode"] == "feedback":  # a feedback ends by a stop, which raises out of run_feedback
                summary.setdefault("beam", self.iface.beam_account())
                summary.setdefault("steps", len(self.windows))
                summary.setdefault("line_steps", self.line_steps)
                if summary.get("burst_s"):  # when the burst ended (ended False: stopped before its end)
                    summary["burst"] = self.burst_end or dict(burst_s=summary["burst_s"], ended=False)
            self.info(f"{status}: {self._counts()}")
        windows = getattr(result, "windows", self.windows) if result is not None else self.windows
        summary.update(windows=windows, n_windows=len({w["window"] for w in windows}))
        level = DiagnosticStatus.OK if rc in (EXIT_OK, EXIT_STOPPED) else DiagnosticStatus.ERROR
        self.diag(level, f"correction {summary['status']}" + (f": {summary['error']}" if "error" in summary else ""))
        self.pub_summary.publish(String(data=json.dumps(cv.json_safe(summary))))
        return rc, summary


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    rc = split_args(NODE_NAME, argv, usage)
    if rc is not None:
        return rc

    def body(session) -> int:
        session.interrupted_rc = EXIT_STOPPED
        # spun by RosMachine's own executor thread, not by the session
        node = session.add(Node(NODE_NAME), spin=False)
        node.get_logger().info("starting: reading parameters")
        stopper = _Stopper(node)
        stopper.install()
        settings, opts = settings_from_node(node)
        corrector = DwCorrector(node, settings, opts)
        session.on_close(lambda: corrector.iface is not None and corrector.iface.close())
        rc, summary = corrector.run(stopper.event)
        session.interrupted_rc = rc  # a signal during the linger keeps the run's status
        print(f"{NODE_NAME}: {summary['status']} after {summary['elapsed_s']:.1f} s, "
              f"{summary.get('pulses_used', 0)} pulses used"
              + (f" ({summary['error']})" if "error" in summary else ""), flush=True)
        deadline = time.monotonic() + opts["linger_s"]
        signals = stopper.count
        while time.monotonic() < deadline and stopper.count == signals:  # a signal ends this early
            time.sleep(0.05)
        return rc

    return run_main(NODE_NAME, argv, body, own_signals=True, exit_if_threads_left=True)


if __name__ == "__main__":
    sys.exit(main())
