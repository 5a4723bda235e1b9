"""Benchmark: the interleaved DW feedback through ROS against the same feedback in-process (issue 14 item 5).

The machine: machine A with the operational profile (ground motion, vibration,
jitter, BPM gain errors and drift, corrector calibration and gradient errors;
quiet site, ``--site noisy`` for the noisy ATL), seed 1, cut at
``--final-energy`` (default 20e9 eV, 148 m: a few minutes on 2 cores;
``--machine-full`` for the whole linac). The start: its static twin (the same
machine with ground motion, vibration and BPM offset drift at zero,
studies/operation.py's MOVING_PARAMETERS) corrected in-process by the DW
procedure; both sides start from these kicks. Then the DW feedback
(correction/feedback.py: a test pulse every ``--every`` pulses, ``--averages``
pattern cycles per step, ``--gain``; responses measured at its start on the
moving machine) runs for ``--seconds`` of machine time [s] at 50 Hz.

With ``--line-every N`` (N >= 2; default 0: the window steps alone, as
before) the whole-line golden-orbit feedback runs beside the window steps,
as the operation study's strategy DW-golden runs it
(correction/strategies.py: N = LINE_PULSES = 10 there, ``--line-gain``
default LINE_GAIN = 0.5, ``--gain`` default DW_GOLDEN_GAIN = 0.1 instead of
0.3; each window step moves the golden orbit over its correctors' span
only). The golden orbit: ``--golden-pulses`` (default the study's
GOLDEN_PULSES = 100) nominal pulses averaged under the start kicks, where
the ROS corrector takes them (dw_corrector.py: right after it connects,
before its response measurement) and so on both sides: in-process after the
start kicks (and the timing runs' later start, below), before run_feedback
measures the responses. Unlike the study, the golden orbit is read on the
moving machine, at the start of the feedback (the study reads it on the
static machine before machine time 0). Parameters on the ROS side:
``feedback_line_every``, ``feedback_line_gain``, ``feedback_golden_pulses``;
in-process: FeedbackSettings(line_every, line_gain, golden). Everything
else (window, figures, noise runs, verdict) is the same with or without it.

Beside the line feedback, ``--window-reference target`` (default ``zero``)
steers each window step's trajectory term toward the golden orbit as the
earlier steps moved it (DW-guarded; ROS ``feedback_window_reference``,
in-process FeedbackSettings.window_reference), and ``--burst-s T`` (default
0: off) runs the window steps for T s of machine time only, then the line
feedback alone holding the orbit they left, the pattern off (the study's
DW-guarded:k/T; ROS ``feedback_burst_s``, in-process
correction/feedback.py run_feedback_burst). The window and the figures are
unchanged; with a burst shorter than the window its test pulses stop inside
it on both sides, and the printout gives each side's burst end.

ROS side: linac_sim (rate_hz 50, parameters ``profile`` and
``machine_overrides``) and ``dw_corrector --ros-args -p mode:=feedback`` as
processes (resolved like ``ros2 run``, bench/dw_ros.py), on a private ROS
domain. The bench sends the start kicks as full x and y setpoints and waits
for the readback before it starts the corrector; it records every pulse's
truth (/clic/truth/emittance) and state tag (/clic/bpm/y), and stops the
corrector (SIGINT, exit 130) once the window below has passed.

In-process side: ``run_feedback(InProcessMachine(Machine(...)), ...)`` with
the same settings, one run per BPM-noise seed (``--runs``, seeds 1001, ...;
jitter, ground motion and static errors come from the machine seed and are
the same in every run), plus a *twin* run with the ROS machine's own noise
stream. The machine time is pulse id / 50 s on both sides and every pulse
draws its jitter, ground motion and BPM noise in turn (so by pulse id when
every id is pulsed, as on both sides here), so the in-process
runs idle (nominal pulses under the start kicks) until the pulse at which
the ROS machine applied the test pattern: both windows then cover the same
pulse ids, the same moving machine and the same jitter. What differs is the
timing: the ROS corrector computes while pulses pass, its requests apply at
later pulses, it discards pulses under old kicks; its start-up (golden orbit,
responses) reads later pulses than the in-process one, which idles after it.

The comparison, fixed before the run:

* window: the ``--seconds`` * 50 pulses from the pulse E at which the test
  pattern was applied (E, E + 1, ..., E + n - 1);
* figure 1, ``mean``: the time-averaged truth gamma eps_y [m rad] of the
  delivered (nominal) pulses in the window;
* figure 2, ``end``: the same average over the window's last ``--end-s`` s;
* noise: the sample standard deviation (ddof 1) of each figure over the
  in-process runs with distinct noise seeds; the in-process mean is theirs;
* z = (ROS - in-process mean) / spread per figure; verdict "agrees within the
  noise" if |z| <= 3 for both figures (for a ROS run that is one more draw of
  the same distribution, z * sqrt(runs / (runs + 1)) follows Student's t
  with runs - 1 degrees of freedom: |z| > 3 has about 5 % probability with 4
  runs, 3 % with 5).

A second reference, a diagnosis added after a 20 s trial (ROS 17 spreads below the BPM-noise
runs): runs that differ in their noise seed (2001, ...) *and* start their
response measurement later by a few pulses (spread over the idle pulses the
ROS start-up leaves). The ROS corrector waits for pulse slots, so its
response readings are other pulses than the in-process ones, with other
jitter draws; the BPM-noise runs share one jitter sequence and cannot show
that. Its z and line are printed beside, labelled "diagnosis"; the verdict
and the last line stay those of the BPM-noise runs, as defined first. Also
printed: the rms kick difference to the twin after the first and the last
feedback step (ROS, a BPM-noise run, a timing run) [rad].

A third reference, a diagnosis added after the DW-guarded runs (ROS 9-11 spreads below): the
ROS run's own timing replayed in-process. The bench records the machine's acknowledgements of
the ROS corrector's requests (each with the pulse it took effect at) and the pulse the corrector
connected at (its log; the golden orbit's first pulse); an in-process run then pulses under the
old state until each request's recorded pulse, as the ROS machine pulsed while the request
travelled (ros_timed_class), so its start-up and every feedback step read the pulses the ROS
corrector read. The *replay twin* (the ROS machine's noise stream) checks the ROS path: with the
same pulses and the same draws it must give the ROS run's kicks at every step bit for bit (printed:
the largest kick difference and the first step that differs; a difference is a defect of one
side). The *replay runs* (BPM-noise seeds 1001, ..., as the first reference's) give the spread of
the same timing; z against them is labelled "diagnosis" too. The ROS record is written to the
run's directory (ros_run.json: kicks and connect pulse, acknowledgements, step kicks).

Printed: the static start, each run's figures, beam account (the machine's
whole life: the start-up response pulses count as other tests) and the
window's test fraction (1 / every on both sides by construction), the
twin's difference to ROS (the same draws by pulse id: what differs is
which pulses the corrector reads and when its kicks apply), the line steps
of each side (with ``--line-every``), the spread and the verdict. Last
line: ``online_ros_agreement: <z of the time-averaged gamma eps_y>``.

    python bench/online_ros.py [--machine A] [--seed 1] [--final-energy 20e9 | --machine-full] [--site noisy]
                               [--seconds 180] [--every 10] [--averages 2] [--gain 0.3] [--runs 4] [--end-s 10]
                               [--line-every 0 | --line-every 10 [--line-gain 0.5] [--golden-pulses 100]
                                                  [--window-reference zero|target] [--burst-s 0]]
"""
from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
for _p in (str(REPO), str(BENCH)):
    if _p not in sys.path:
        sys.path.insert(0, _p)
from dw_ros import _spin, command, keeper, machine_arguments  # noqa: E402

PULSE_RATE_HZ = 50.0  # CLIC's repetition rate; machine time of pulse n is n / 50 s on both sides
NOISE_SEED_BASE = 1001  # the in-process runs' BPM-noise seeds: 1001, 1002, ...
TIMING_SEED_BASE = 2001  # those of the start-up timing runs (the diagnosis): 2001, 2002, ...
Z_AGREE = 3.0  # |z| at or below: agrees within the noise


# ------------------------------------------------------------------ the comparison (pure)
def window_figures(pulse_ids, nominal, eps_y, first_pulse: int, n_pulses: int, end_pulses: int) -> dict:
    """Figures of one run over the window of pulse ids first_pulse .. first_pulse + n_pulses - 1.

    pulse_ids, nominal (bool: the nominal luminosity beam), eps_y (truth gamma eps_y [m rad]):
    one entry per recorded pulse (a pulse not recorded is missing; a ROS stream may drop one).
    -> mean: time-averaged eps_y of the delivered pulses with a finite eps_y [m rad]; end: the same over
    the window's last end_pulses pulses; delivered, tests (non-nominal pulses), lost (delivered, eps_y
    not finite), missing (ids of the window not recorded), test_fraction = tests / recorded."""
    if n_pulses < 1 or not 1 <= end_pulses <= n_pulses:
        raise ValueError(f"window: need n_pulses >= 1 and 1 <= end_pulses <= n_pulses, got {n_pulses}, {end_pulses}")
    ids = np.asarray(pulse_ids, dtype=np.int64)
    nom = np.asarray(nominal, dtype=bool)
    eps = np.asarray(eps_y, dtype=float)
    if not ids.shape == nom.shape == eps.shape:
        raise ValueError("window: pulse_ids, nominal and eps_y must have one entry per pulse")
    if np.unique(ids).size != ids.size:
        raise ValueError("window: a pulse id recorded twice")
    last = first_pulse + n_pulses
    inw = (ids >= first_pulse) & (ids < last)
    good = inw & nom & np.isfinite(eps)
    at_end = good & (ids >= last - end_pulses)
    recorded = int(inw.sum())
    tests = int((inw & ~nom).sum())
    return dict(mean=float(eps[good].mean()) if good.any() else math.nan,
                end=float(eps[at_end].mean()) if at_end.any() else math.nan,
                delivered=int((inw & nom).sum()), tests=tests, lost=int((inw & nom & ~np.isfinite(eps)).sum()),
                missing=n_pulses - recorded, test_fraction=tests / recorded if recorded else math.nan)


def agreement(value: float, reference) -> tuple[float, float, float]:
    """(mean, spread, z) of `value` against the reference runs' values: spread = their sample
    standard deviation (ddof 1), z = (value - mean) / spread (same units as the values)."""
    ref = np.asarray(reference, dtype=float)
    if ref.size < 2 or not np.all(np.isfinite(ref)):
        raise ValueError(f"agreement: need >= 2 finite reference values, got {ref.tolist()}")
    mean, spread = float(ref.mean()), float(ref.std(ddof=1))
    if spread == 0.0:
        raise ValueError("agreement: the reference runs do not spread (identical values): no noise to compare with")
    return mean, spread, (float(value) - mean) / spread


# ------------------------------------------------------------------ machine and start
def machine_overrides(args) -> tuple[str, dict]:
    """(linac_sim's profile parameter, the overrides after it) of this run."""
    profile = "operational" + (":" + args.site if args.site else "")
    return profile, ({} if args.final_energy is None else {"final_energy": float(args.final_energy)})


def config_of(args, static: bool = False):
    from clic_vacc.engine.config import load_machine_config
    from clic_vacc.engine.profiles import load_profile
    from clic_vacc.studies.operation import MOVING_PARAMETERS

    profile, over = machine_overrides(args)
    name, _, variant = profile.partition(":")
    params = dict(load_profile(name, variant or None), **over)
    if static:
        params.update({k: 0.0 for k in MOVING_PARAMETERS})
    return load_machine_config(args.machine, **params)


def static_start(args):
    """The static twin DW-corrected in-process: (kicks_x, kicks_y [rad], its gamma eps_y [m rad], pulses, s)."""
    from clic_vacc.control.in_process import InProcessMachine
    from clic_vacc.correction.loop import run_correction
    from clic_vacc.correction.settings import CorrectionSettings
    from clic_vacc.engine.machine import Machine

    t0 = time.perf_counter()
    m = Machine(config_of(args, static=True), seed=args.seed)
    iface = InProcessMachine(m)
    res = run_correction(iface, CorrectionSettings(method="DW"))
    out, _ = m.track_truth()
    return (np.asarray(res.kicks_x, float), np.asarray(res.kicks_y, float), float(out.emittance_y[-1]),
            iface.pulses_used(), time.perf_counter() - t0)


# ------------------------------------------------------------------ in-process
def line_settings(args) -> dict:
    """The whole-line orbit feedback's FeedbackSettings fields but the golden orbit ({} without it),
    with the window steps' trajectory reference."""
    if args.line_every <= 0:
        return {}
    return dict(line_every=int(args.line_every), line_gain=float(args.line_gain), window_reference=args.window_reference)


def burst_pulses(args) -> int:
    """The burst's machine pulses (0: no burst), as dw_corrector counts feedback_burst_s."""
    from clic_vacc.correction.strategies import machine_pulses as of_seconds

    return of_seconds(args.burst_s) if args.burst_s > 0 else 0


def ros_timing(record: dict) -> dict:
    """The ROS run's timing for a replay in-process (RosTimed): the pulse the start kicks took effect at
    (kicks_pulse), the ROS corrector's connect pulse (its golden orbit's first pulse: connect_pulse), and
    its accepted requests in order [(request kind, effective pulse)] (record["requests"]: the machine's
    acknowledgements; those before the connection, the bench's own start kicks, left out)."""
    from clic_vacc.control.requests import REQUESTS

    kinds = []
    for a in record["requests"]:
        if not a["accepted"] or int(a["effective_pulse"]) <= int(record["connect_pulse"]):
            continue
        kind = next((k for k, r in REQUESTS.items() if a["topic"].endswith(r.topic)), None)
        if kind is None:
            raise ValueError(f"ros_timing: an acknowledgement on {a['topic']!r}, not a request topic")
        kinds.append((kind, int(a["effective_pulse"])))
    return dict(kicks_pulse=int(record["kicks_pulse"]), connect_pulse=int(record["connect_pulse"]), requests=kinds)


def ros_timed_class():
    """RosTimed(machine, timing): an InProcessMachine that applies each request at the pulse the ROS
    machine applied the ROS corrector's same request (timing: ros_timing), pulsing the machine under
    the old state until then, as the ROS machine pulsed while the request travelled. It takes the
    recorded requests in order, as RosMachine sends them (those of one call in any order: their
    topics are acknowledged apart): a corrector change is one named setpoint (full x and y arrays
    when no entry differs from the kicks), a condition change one request per setting that changes
    (none if none does), a test pattern one. Once the record ends or its next request is of another kind (the ROS
    corrector stopped there), requests apply at once, as InProcessMachine's. A request whose recorded
    pulse has passed raises RuntimeError (the replay parted from the ROS run)."""
    from clic_vacc.control import requests as rq
    from clic_vacc.control.in_process import InProcessMachine

    class RosTimed(InProcessMachine):
        def __init__(self, machine, timing):
            super().__init__(machine)
            self.recorded = list(timing["requests"])
            self.replayed = 0  # recorded requests applied at their recorded pulse
            self.idled = 0  # pulses pulsed while a request travelled (recorded pulse > the next pulse)
            self.unreplayed = 0  # recorded requests left when the record ended (the ROS corrector's stop, ...)

        def idle_to(self, pulse: int, what: str, travelling: bool = False) -> None:
            """Pulse (under the current state) until `pulse` is the next one (travelling: while a request
            travelled, counted in idled)."""
            c = self.control
            if c.frozen + 1 > pulse:
                raise RuntimeError(f"replay: {what} at pulse {pulse} on the ROS machine, but pulse {c.frozen + 1} "
                                   f"is next in-process: the replay parted from the ROS run")
            while c.frozen + 1 < pulse:
                c.pulse()
                self.idled += int(travelling)

        def _at_recorded(self, kinds: list[str], what: str) -> None:
            head = self.recorded[:len(kinds)]
            if not kinds or len(head) < len(kinds) or sorted(kinds) != sorted(h[0] for h in head):
                self.unreplayed += len(self.recorded)
                self.recorded = []  # the record ends here: from now on at once
                return
            del self.recorded[:len(kinds)]
            pulses = {h[1] for h in head}
            if len(pulses) != 1:
                raise RuntimeError(f"replay: the {what} requests took effect at pulses {sorted(pulses)} on the ROS "
                                   f"machine, one pulse in-process")
            self.idle_to(pulses.pop(), what, travelling=True)
            self.replayed += len(kinds)

        def set_correctors(self, x=None, y=None):
            now = self.correctors()
            want = [(k, v, n) for k, v, n in ((rq.KICKS_X, x, now[0]), (rq.KICKS_Y, y, now[1])) if v is not None]
            differs = any(np.any(np.asarray(v, dtype=float) != n) for _, v, n in want)
            self._at_recorded([rq.NAMED] if differs else [k for k, _, _ in want], "corrector")
            super().set_correctors(x=x, y=y)

        def set_condition(self, bunch_population=None, energy_offset=None, quad_scaling=None,
                          energy_offset_mode=None):
            t = self.state()
            kinds = []  # in RosMachine.set_condition's order
            if bunch_population is not None and float(bunch_population) != t.bunch_population:
                kinds.append(rq.POPULATION)
            if energy_offset is not None and (energy_offset_mode or "injection") != t.energy_offset_mode:
                kinds.append(rq.ENERGY_MODE)
            if energy_offset is not None and float(energy_offset) != t.energy_offset:
                kinds.append(rq.ENERGY_OFFSET)
            if quad_scaling is not None and tuple(map(float, quad_scaling)) != (t.quad_scale_f, t.quad_scale_d):
                kinds.append(rq.QUAD_SCALING)
            if kinds:  # RosMachine sends nothing for the state it runs in
                self._at_recorded(kinds, "condition")
            super().set_condition(bunch_population, energy_offset, quad_scaling, energy_offset_mode)

        def set_test_pattern(self, pattern):
            self._at_recorded([rq.TEST_PATTERN], "test pattern")
            super().set_test_pattern(pattern)

    return RosTimed


def in_process(args, kicks, pattern_pulse: int, noise_seed: int | None, startup_offset: int = 0,
               timing: dict | None = None) -> dict:
    """One in-process feedback run; the pattern is applied at pulse `pattern_pulse` (idle nominal pulses
    under the start kicks before it, if the start-up took fewer pulses). startup_offset: idle pulses
    before the start-up (so it reads other pulses, as the ROS corrector does). With args.line_every
    the start-up first averages args.golden_pulses nominal pulses (the golden orbit), then measures
    the responses, in the ROS corrector's order. timing (ros_timing of a ROS run; startup_offset 0): the
    replay, every request applied at the pulse the ROS machine applied it (ros_timed_class), the start
    kicks at the ROS run's kicks pulse and the golden orbit from its connect pulse."""
    from clic_vacc.control.in_process import InProcessMachine
    from clic_vacc.correction.feedback import FeedbackSettings, run_feedback, run_feedback_burst
    from clic_vacc.correction.settings import CorrectionSettings
    from clic_vacc.engine.machine import Machine
    from clic_vacc.engine.test_pattern import is_nominal

    t0 = time.perf_counter()
    m = Machine(config_of(args), seed=args.seed, noise_seed=noise_seed)
    nominal_pop = m.cfg.bunch_population
    ids, nominal, eps = [], [], []

    def watch(p):  # every pulse once read, whoever asks for it (the in-process interface defers its blocks)
        ids.append(p.pulse_id)
        nominal.append(is_nominal(p.condition, nominal_pop))
        eps.append(float(p.truth.emittance_y))

    m.watchers.append(watch)
    applied = {}

    base = InProcessMachine if timing is None else ros_timed_class()

    class Aligned(base):
        def set_test_pattern(self, pattern):
            if pattern.active and "on" not in applied and timing is not None:
                applied["idle"] = max(0, pattern_pulse - self.control.frozen - 1)
                super().set_test_pattern(pattern)  # a replay idles to the pattern's recorded pulse itself
                applied["on"], applied["idled_startup"] = self.control.frozen + 1, self.idled
                return
            if pattern.active and "on" not in applied:
                applied["idle"] = max(0, pattern_pulse - self.control.frozen - 1)
                while self.control.frozen + 1 < pattern_pulse:  # idle to the ROS machine's pattern pulse
                    self.control.pulse()
                applied["on"] = self.control.next_effective()
            super().set_test_pattern(pattern)

    if timing is None:
        iface = Aligned(m)
        iface.set_correctors(*kicks)
    else:
        if startup_offset:
            raise ValueError("in_process: a replay of the ROS timing has its own start-up (startup_offset 0)")
        iface = Aligned(m, timing)
        iface.idle_to(timing["kicks_pulse"], "the start kicks")
        InProcessMachine.set_correctors(iface, *kicks)  # the bench's own setpoints, not in the corrector's record
        iface.idle_to(timing["connect_pulse"], "the connection")
    for _ in range(int(startup_offset)):
        iface.control.pulse()
    n = int(round(args.seconds * PULSE_RATE_HZ))
    line = line_settings(args)
    golden_pulses = None
    if line:  # as dw_corrector: the golden orbit first, under the start kicks, then run_feedback's responses
        g = iface.acquire(int(args.golden_pulses))
        line["golden"] = (np.asarray(g.x, float).copy(), np.asarray(g.y, float).copy())
        golden_pulses = (min(g.pulse_ids), max(g.pulse_ids))  # the pulse ids it averaged
    step_kicks = []
    fb = FeedbackSettings(every=args.every, averages=args.averages, gain=args.gain, max_pulses=n, **line)

    def progress(e):
        step_kicks.append(np.concatenate([e["kicks_x"], e["kicks_y"]]))
    burst = burst_pulses(args)
    if burst:  # as dw_corrector with feedback_burst_s
        res = run_feedback_burst(iface, CorrectionSettings(method="DW"), fb, burst, progress=progress)
    else:
        res = run_feedback(iface, CorrectionSettings(method="DW"), fb, progress=progress)
    fig = window_figures(ids, nominal, eps, applied["on"], n, int(round(args.end_s * PULSE_RATE_HZ)))
    return dict(fig, pattern_pulse=applied["on"], steps=len(res.steps), response_pulses=res.response_pulses,
                beam=res.beam, step_kicks=step_kicks, startup_offset=int(startup_offset), idle=applied["idle"],
                line_steps=res.line_steps, golden_pulses=golden_pulses, burst=res.burst, wall_s=time.perf_counter() - t0,
                replayed=None if timing is None else dict(requests=iface.replayed, idled=iface.idled,
                                                          idled_startup=applied["idled_startup"],
                                                          left=iface.unreplayed + len(iface.recorded)))


# ------------------------------------------------------------------ ROS
def ros(args, kicks, workdir: Path) -> dict:
    from clic_vacc_nodes.node_processes import private_domain

    with private_domain() as env:
        return _ros(args, kicks, workdir, env)


def _ros(args, kicks, workdir: Path, env: dict) -> dict:
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray, String

    from clic_vacc_nodes import conversions as cv
    from clic_vacc_nodes.node_processes import stop_process

    env["PYTHONUNBUFFERED"] = "1"
    env["ROS_LOG_DIR"] = str(workdir / "ros_log")
    n = int(round(args.seconds * PULSE_RATE_HZ))
    nominal_pop = config_of(args).bunch_population
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]), signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("online_ros_bench", context=ctx)
    cond = threading.Condition()
    eps: dict[int, float] = {}  # pulse id -> truth gamma eps_y [m rad]
    tags: dict[int, tuple] = {}  # pulse id -> (population, energy offset, scale_f, scale_d)
    got: dict = {"acks": [], "last_pulse": 0}

    def on_truth(msg):
        d = cv.from_float_array(msg.data)
        with cond:
            eps[int(d[0])] = float(d[2])
            got["last_pulse"] = max(got["last_pulse"], int(d[0]))
            cond.notify_all()

    def on_bpm(msg):
        d = cv.from_float_array(msg.data)
        with cond:
            tags[int(d[cv.I_PULSE_ID])] = (float(d[cv.I_POPULATION]), float(d[cv.I_ENERGY_OFFSET]),
                                           float(d[cv.I_SCALE_F]), float(d[cv.I_SCALE_D]))
            cond.notify_all()

    keep = keeper(got, cond)

    def on_ack(msg):
        doc = json.loads(msg.data)
        with cond:
            got["acks"].append(doc)
            cond.notify_all()

    def on_progress(msg):
        doc = json.loads(msg.data)
        if doc.get("event") == "burst_ended":  # feedback_burst_s: the window steps ended, the line feedback holds
            with cond:
                got["burst"] = doc
        elif doc.get("mode") == "feedback":
            with cond:
                got.setdefault("steps", {})[int(doc["step"])] = (np.concatenate([doc["kicks_x"], doc["kicks_y"]]),
                                                                 doc.get("beam"))

    def on_diag(msg):
        for st in msg.status:
            if st.name.endswith("/machine") and st.message == "running":
                with cond:
                    got["machine_status"] = {v.key: v.value for v in st.values}

    node.create_subscription(Float64MultiArray, cv.TOPIC_TRUTH_EMITTANCE, on_truth, cv.STREAM_SUB_QOS)
    node.create_subscription(Float64MultiArray, cv.TOPIC_BPM_Y, on_bpm, cv.STREAM_SUB_QOS)
    node.create_subscription(Float64MultiArray, cv.TOPIC_READBACK, keep("readback"), cv.LATCHED_QOS)
    node.create_subscription(String, cv.TOPIC_SUMMARY, keep("summary"), cv.LATCHED_QOS)
    node.create_subscription(String, cv.TOPIC_REQUEST_ACK, on_ack, cv.ACK_QOS)
    node.create_subscription(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, on_diag, cv.DIAGNOSTICS_QOS)
    node.create_subscription(String, cv.TOPIC_PROGRESS, on_progress, cv.PROGRESS_QOS)
    pub_x = node.create_publisher(Float64MultiArray, cv.TOPIC_SETPOINT_X, cv.COMMAND_QOS)
    pub_y = node.create_publisher(Float64MultiArray, cv.TOPIC_SETPOINT_Y, cv.COMMAND_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    threading.Thread(target=lambda: _spin(ex), daemon=True).start()
    profile, over = machine_overrides(args)
    sim_params = dict(machine=args.machine, seed=args.seed, profile=profile, rate_hz=PULSE_RATE_HZ,
                      pulse_on_request=bool(args.pulse_on_request))
    if over:
        sim_params["machine_overrides"] = "'" + json.dumps(over) + "'"  # a YAML string for rcl
    sim_log = open(workdir / "linac_sim.log", "w")
    sim = subprocess.Popen(command("linac_sim", sim_params), env=env, cwd=workdir, stdout=sim_log,
                           stderr=subprocess.STDOUT)
    dw = dw_log = None
    out: dict = {}
    try:
        def wait(pred, timeout, what, log):
            with cond:
                if not cond.wait_for(lambda: pred() or sim.poll() is not None
                                     or (dw is not None and dw.poll() is not None), timeout=timeout) or not pred():
                    raise RuntimeError(f"{what} (linac_sim exit {sim.poll()}, dw_corrector exit "
                                       f"{None if dw is None else dw.poll()}); see {workdir / log}")

        wait(lambda: got["last_pulse"] > 0 and pub_x.get_subscription_count() > 0
             and pub_y.get_subscription_count() > 0, 300, "linac_sim never pulsed", "linac_sim.log")
        # the start kicks as full setpoints; the readback echoes exactly what was sent
        kx, ky = kicks

        def echoed():
            rb = got.get("readback")
            if rb is None:
                return False
            _, _, x, y = cv.decode_readback(rb)
            return np.array_equal(x, kx) and np.array_equal(y, ky)

        deadline = time.monotonic() + 60
        while not echoed():
            if time.monotonic() > deadline:
                raise RuntimeError(f"linac_sim never echoed the start kicks; see {workdir / 'linac_sim.log'}")
            pub_x.publish(cv.float_multi_array(kx))
            pub_y.publish(cv.float_multi_array(ky))
            with cond:
                cond.wait_for(echoed, timeout=2.0)
        _, out["kicks_pulse"], _, _ = cv.decode_readback(got["readback"])
        n_acks = len(got["acks"])
        dw_log = open(workdir / "dw_corrector.log", "w")
        dw_params = dict(mode="feedback", method="DW", feedback_every=args.every, feedback_averages=args.averages,
                         feedback_gain=float(args.gain), timeout_s=30.0, linger_s=1.0)
        if args.line_every > 0:  # the whole-line golden-orbit feedback beside the window steps (DW-golden)
            dw_params.update(feedback_line_every=int(args.line_every), feedback_line_gain=float(args.line_gain),
                             feedback_golden_pulses=int(args.golden_pulses),
                             feedback_window_reference=args.window_reference, feedback_burst_s=float(args.burst_s))
        dw = subprocess.Popen(command("dw_corrector", dw_params),
                              env=env, cwd=workdir, stdout=dw_log, stderr=subprocess.STDOUT)
        t_dw = time.perf_counter()

        def pattern_acks():
            return [a for a in got["acks"][n_acks:] if a["topic"].endswith(cv.TOPIC_TEST_PATTERN) and a["accepted"]]

        wait(lambda: len(pattern_acks()) > 0, 600, "dw_corrector never set the test pattern", "dw_corrector.log")
        first = out["pattern_pulse"] = int(pattern_acks()[0]["effective_pulse"])
        out["startup_wall_s"] = time.perf_counter() - t_dw
        wait(lambda: got["last_pulse"] >= first + n - 1, 10 * args.seconds + 120,
             f"the machine did not reach pulse {first + n - 1}", "dw_corrector.log")
        out["loop_wall_s"] = time.perf_counter() - t_dw - out["startup_wall_s"]
        dw.send_signal(signal.SIGINT)  # SIGINT: dw_corrector stops the feedback, switches the pattern off, exits 130
        out["dw_exit"] = dw.wait(120)
        wait(lambda: "summary" in got, 10, "no correction summary", "dw_corrector.log")
        out["summary"] = json.loads(got["summary"].data)
        offs = pattern_acks()[1:]
        out["pattern_off_pulse"] = int(offs[0]["effective_pulse"]) if offs else None
        out["burst"] = got.get("burst")
        if out["pattern_off_pulse"] is not None and out["pattern_off_pulse"] < first + n:
            print(f"  NOTE: the ROS pattern went off at pulse {out['pattern_off_pulse']}, inside the window"
                  + (" (the burst's end, as asked)" if args.burst_s > 0 else ""))
        with cond:
            cond.wait_for(lambda: "machine_status" in got, timeout=5)
            out["machine_status"] = dict(got.get("machine_status", {}))
            ids = sorted(set(eps) & set(tags))
            out["records"] = (ids, [is_nominal_tag(tags[i], nominal_pop) for i in ids], [eps[i] for i in ids])
            out["truth_only"] = len(set(eps) - set(tags))  # pulses whose tag never arrived (best effort)
            steps = got.get("steps", {})
            out["step_kicks"] = [steps[k][0] for k in sorted(steps)]
            out["step_beam"] = steps[max(steps)][1] if steps else None
            out["steps_missing"] = (max(steps) + 1 - len(steps)) if steps else 0
            out["requests"] = [dict(a) for a in got["acks"][n_acks:]]  # the corrector's, with their effective pulses
    finally:
        for p in (dw, sim):
            if p is not None:
                stop_process(p, 20.0)
        sim_log.close()
        if dw_log is not None:
            dw_log.close()
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    out["workdir"] = workdir
    # the pulse RosMachine connected at (its log line): the golden orbit's first pulse, for the replay
    found = re.search(r"connected to the machine .* at pulse (\d+)", (workdir / "dw_corrector.log").read_text())
    out["connect_pulse"] = int(found.group(1)) if found else None
    with open(workdir / "ros_run.json", "w") as f:  # what a replay needs, and the steps to compare with
        json.dump(dict(kicks_pulse=int(out["kicks_pulse"]), connect_pulse=out["connect_pulse"],
                       pattern_pulse=first, requests=out["requests"],
                       step_kicks=[np.asarray(k).tolist() for k in out["step_kicks"]]), f)
    return out


def is_nominal_tag(tag: tuple, nominal_population: float) -> bool:
    """Whether a BPM state tag (population, energy offset, scale_f, scale_d) is the nominal beam."""
    pop, de, sf, sd = tag
    return pop == nominal_population and de == 0.0 and sf == 1.0 and sd == 1.0


# ------------------------------------------------------------------ main
def _e(v: float) -> str:
    return f"{v:.4e}"


def parse_args(argv=None):
    """The bench's arguments (argv None: sys.argv), checked; --gain resolved (0.3, or DW_GOLDEN_GAIN with
    --line-every), --final-energy None with --machine-full."""
    from clic_vacc.correction.strategies import DW_GOLDEN_GAIN, LINE_GAIN
    from clic_vacc.studies.operation import GOLDEN_PULSES

    ap = machine_arguments(__doc__)
    ap.add_argument("--final-energy", type=float, default=20e9, help="cut the linac at this energy [eV] (default 20e9)")
    ap.add_argument("--machine-full", action="store_true", help="the whole linac (no --final-energy cut)")
    ap.add_argument("--site", choices=("noisy",), default=None, help="the operational profile's variant")
    ap.add_argument("--seconds", type=float, default=180.0, help="machine time of the compared window [s]")
    ap.add_argument("--every", type=int, default=10, help="a test pulse every this many pulses")
    ap.add_argument("--averages", type=int, default=2, help="pattern cycles averaged per window step")
    ap.add_argument("--gain", type=float, default=None,
                    help=f"fraction of each window's solution applied (default 0.3; {DW_GOLDEN_GAIN:g} with --line-every, "
                         "DW-golden's)")
    ap.add_argument("--runs", type=int, default=4, help="in-process runs with distinct BPM-noise seeds (>= 2)")
    ap.add_argument("--end-s", type=float, default=10.0, help="the end figure averages the window's last this [s]")
    ap.add_argument("--pulse-on-request", type=int, choices=(0, 1), default=0,
                    help="linac_sim's pulse_on_request (default 0: the machine's 50 Hz grid, as a real linac)")
    ap.add_argument("--line-every", type=int, default=0,
                    help="0 (default): the window steps alone; N >= 2: the whole-line golden-orbit feedback every N "
                         "pulses beside them (DW-golden: 10)")
    ap.add_argument("--line-gain", type=float, default=LINE_GAIN,
                    help=f"gain of the whole-line feedback (default {LINE_GAIN:g}, DW-golden's)")
    ap.add_argument("--golden-pulses", type=int, default=GOLDEN_PULSES,
                    help=f"nominal pulses averaged at start for the golden orbit (default {GOLDEN_PULSES}, the study's)")
    ap.add_argument("--window-reference", choices=("zero", "target"), default="zero",
                    help="with --line-every: the window steps' trajectory term toward zero (default, DW-golden) or "
                         "toward the golden orbit as the earlier steps moved it (target, DW-guarded)")
    ap.add_argument("--burst-s", type=float, default=0.0,
                    help="with --line-every: 0 (default, off), or machine time [s] of window steps, then the line "
                         "feedback alone holding the orbit they left, the pattern off (DW-guarded:k/T)")
    ap.add_argument("--out", default=str(REPO / "out" / "bench" / "online_ros"))
    args = ap.parse_args(argv)
    if args.machine_full:
        args.final_energy = None
    if args.runs < 2:
        ap.error("--runs must be >= 2 (the spread needs two runs)")
    if not 0 < args.end_s <= args.seconds:
        ap.error("--end-s must be in (0, --seconds]")
    if args.line_every < 0 or args.line_every == 1:
        ap.error("--line-every must be 0 (off) or >= 2 pulses (a test pulse pairs with nominal pulses of its kicks)")
    if args.line_every > 0 and not 0 < args.line_gain <= 1:
        ap.error("--line-gain must be in (0, 1]")
    if args.line_every > 0 and args.golden_pulses < 1:
        ap.error("--golden-pulses must be >= 1")
    if args.window_reference != "zero" and args.line_every <= 0:
        ap.error("--window-reference target steers toward the line feedback's golden orbit: it needs --line-every")
    if not math.isfinite(args.burst_s) or args.burst_s < 0:
        ap.error("--burst-s must be 0 (off) or a finite machine time > 0 s")
    if args.burst_s > 0 and args.line_every <= 0:
        ap.error("--burst-s needs --line-every (the line feedback holds the orbit after the burst)")
    if args.gain is None:
        args.gain = DW_GOLDEN_GAIN if args.line_every > 0 else 0.3
    return args


def main() -> int:
    from clic_vacc.correction.settings import CorrectionSettings
    from clic_vacc_nodes import conversions as cv

    args = parse_args()
    os.makedirs(args.out, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="run_", dir=args.out))
    profile, over = machine_overrides(args)
    n = int(round(args.seconds * PULSE_RATE_HZ))
    print(f"machine {args.machine} seed {args.seed}, profile {profile}, overrides {over or 'none'}; "
          f"DW feedback: a test pulse every {args.every}, {args.averages} cycles per step, gain {args.gain}; "
          + (f"whole-line golden-orbit feedback every {args.line_every} pulses, gain {args.line_gain}, golden orbit "
             f"of {args.golden_pulses} nominal pulses at start, window steps toward {args.window_reference}"
             + (f", a burst of {args.burst_s:g} s of window steps, then the line feedback alone" if args.burst_s > 0
                else "") + "; " if args.line_every > 0 else "")
          + f"window {args.seconds:g} s = {n} pulses at {PULSE_RATE_HZ:g} Hz, end figure over the last {args.end_s:g} s")
    kx, ky, e_static, p_static, t_static = static_start(args)
    print(f"start: the static twin DW-corrected in-process, {p_static} pulses, {t_static:.1f} s: "
          f"gamma eps_y {_e(e_static)} m rad")

    t0 = time.perf_counter()
    r = ros(args, (kx, ky), workdir)
    ids, nom, eps = r["records"]
    fr = window_figures(ids, nom, eps, r["pattern_pulse"], n, int(round(args.end_s * PULSE_RATE_HZ)))
    s = r["summary"]
    print(f"ROS: start kicks applied at pulse {r['kicks_pulse']}, test pattern at pulse {r['pattern_pulse']} "
          f"(machine time {r['pattern_pulse'] / PULSE_RATE_HZ:.1f} s; dw_corrector start-up {r['startup_wall_s']:.1f} s "
          f"wall), off at pulse {r['pattern_off_pulse']}; window loop {r['loop_wall_s']:.1f} s wall, "
          f"{time.perf_counter() - t0:.1f} s in all; logs in {r['workdir']}")
    print(f"ROS dw_corrector: exit {r['dw_exit']} (status {s.get('status')}), {len(r['step_kicks'])} feedback steps, "
          f"{s.get('pulses_used')} pulses used, {s.get('pulses_elapsed')} elapsed, {s.get('pulses_discarded')} "
          f"discarded, {s.get('pulses_missed')} missed"
          + (f", {s.get('line_steps')} whole-line steps" if args.line_every > 0 else "")
          + (f", window reference {s.get('window_reference')}" if args.line_every > 0 else ""))
    if args.burst_s > 0:
        b = r.get("burst")
        print("ROS burst: " + ("no burst_ended message received (stopped before its end?)" if b is None else
                               f"ended after {b['machine_pulses']} machine pulses of window steps ({b['steps']} steps, "
                               f"{b['line_steps']} line steps), pattern off at pulse {r['pattern_off_pulse']}; "
                               f"summary burst {s.get('burst')}"))
    ms = r["machine_status"]
    print(f"ROS beam account (linac_sim /diagnostics, its whole life): delivered {ms.get('pulses_delivered')}, "
          f"test pattern {ms.get('pulses_test_pattern')}, other tests {ms.get('pulses_other_test')}, test fraction "
          f"{float(ms.get('test_fraction', 'nan')):.4f}; the corrector's own (its last step's progress): {r['step_beam']}")
    print(f"ROS window: {fr['delivered']} delivered, {fr['tests']} test pulses (fraction {fr['test_fraction']:.4f}), "
          f"{fr['lost']} lost, {fr['missing']} not recorded (best-effort stream; {r['truth_only']} truth without tag); "
          f"gamma eps_y mean {_e(fr['mean'])}, end {_e(fr['end'])} m rad")

    ros_settings = s.get("settings", {})
    ours = json.loads(json.dumps(cv.json_safe(dataclasses.asdict(CorrectionSettings(method="DW")))))  # as sent
    differ = sorted(k for k in set(ours) | set(ros_settings) if ours.get(k) != ros_settings.get(k))
    print("ROS correction settings (dw_corrector's summary) "
          + ("equal the in-process ones" if not differ else "DIFFER in " + ", ".join(differ)))

    def show(name, f):
        b = f["beam"]
        print(f"in-process {name}: pattern at pulse {f['pattern_pulse']} ({f['idle']} idle pulses before it, "
              f"{f['startup_offset']} before the start-up), {f['steps']} steps, {f['response_pulses']} response pulses, "
              f"{f['wall_s']:.1f} s; beam account delivered {b['pulses_delivered']}, test pattern "
              f"{b['pulses_test_pattern']}, other tests {b['pulses_other_test']}, test fraction {b['test_fraction']:.4f}; "
              f"window test fraction {f['test_fraction']:.4f}, {f['lost']} lost; gamma eps_y mean {_e(f['mean'])}, "
              f"end {_e(f['end'])} m rad")
        if args.line_every > 0:
            print(f"  its whole-line feedback: {f['line_steps']} steps; golden orbit from pulses "
                  f"{f['golden_pulses'][0]}..{f['golden_pulses'][1]}")
        if f["burst"] is not None:
            b = f["burst"]
            print(f"  its burst: {'ended' if b['ended'] else 'did not end'} after {b['machine_pulses']} machine pulses "
                  f"of window steps ({b['steps']} steps, {b['line_steps']} line steps)")
        if f["pattern_pulse"] != r["pattern_pulse"]:
            print(f"  NOTE: its pattern came at pulse {f['pattern_pulse']}, not the ROS machine's "
                  f"{r['pattern_pulse']}: the windows cover different pulses")

    twin = in_process(args, (kx, ky), r["pattern_pulse"], None)
    show("twin (the ROS machine's noise stream)", twin)
    noise_runs = []
    for i in range(args.runs):
        noise_runs.append(in_process(args, (kx, ky), r["pattern_pulse"], NOISE_SEED_BASE + i))
        show(f"noise seed {NOISE_SEED_BASE + i}", noise_runs[-1])
    # the second reference (a diagnosis): the start-up's response measurement also reads other pulses, as
    # the ROS corrector's does (it waits for slots; jitter is drawn by pulse id)
    slack = twin["idle"]
    timing_runs = []
    for i in range(args.runs if slack > 0 else 0):
        k = int(round((i + 1) * slack / (args.runs + 1)))
        timing_runs.append(in_process(args, (kx, ky), r["pattern_pulse"], TIMING_SEED_BASE + i, startup_offset=k))
        show(f"noise seed {TIMING_SEED_BASE + i}, start-up {k} pulses later", timing_runs[-1])

    # the third reference (a diagnosis added after the DW-guarded runs): the ROS run's own timing replayed
    # in-process (ros_timed_class): its start-up pulses and every request at the pulse it took effect at
    replay_twin, replay_runs = None, []
    if r["connect_pulse"] is not None:
        timing = ros_timing(r)
        replay_twin = in_process(args, (kx, ky), r["pattern_pulse"], None, timing=timing)
        show("replay twin (the ROS machine's noise stream, the ROS run's timing)", replay_twin)
        for i in range(args.runs):
            replay_runs.append(in_process(args, (kx, ky), r["pattern_pulse"], NOISE_SEED_BASE + i, timing=timing))
            show(f"noise seed {NOISE_SEED_BASE + i}, the ROS run's timing", replay_runs[-1])
        rp = replay_twin["replayed"]
        print(f"replay: {rp['requests']} of the ROS corrector's {len(timing['requests'])} requests applied at their "
              f"ROS pulses ({rp['left']} not replayed: from where the in-process run's requests part from the record, "
              f"the ROS corrector's stop or the in-process run's end), {rp['idled']} pulses went by while "
              f"they travelled ({rp['idled_startup']} of them in the start-up), the golden orbit from pulse "
              f"{timing['connect_pulse']} (ROS connected there)")
    else:
        print("replay: no connect pulse in dw_corrector.log: no replay of the ROS timing")

    def kick_rms(a, b, step):
        if step >= min(len(a), len(b)):
            return math.nan
        return float(np.sqrt(np.mean((np.asarray(a[step]) - np.asarray(b[step])) ** 2)))

    last = min(len(r["step_kicks"]), twin["steps"]) - 1
    lines = [("ROS", r["step_kicks"]), (f"noise seed {NOISE_SEED_BASE}", noise_runs[0]["step_kicks"])]
    if timing_runs:
        lines.append((f"noise seed {TIMING_SEED_BASE} (start-up later)", timing_runs[0]["step_kicks"]))
    print(f"ROS feedback steps {len(r['step_kicks'])} (progress messages; {r['steps_missing']} not received), "
          f"in-process {twin['steps']}; rms kick difference to the twin after step 1 / step {last + 1} [rad]: "
          + "; ".join(f"{name} {kick_rms(k, twin['step_kicks'], 0):.3e} / {kick_rms(k, twin['step_kicks'], last):.3e}"
                      for name, k in lines))

    def compare(runs, label):
        z = {}
        for key, text in (("mean", "time-averaged gamma eps_y"), ("end", f"gamma eps_y over the last {args.end_s:g} s")):
            mean, spread, z[key] = agreement(fr[key], [f[key] for f in runs])
            print(f"[{label}] {text}: ROS {_e(fr[key])}, in-process {_e(mean)} +- {_e(spread)} m rad (sample std "
                  f"of {len(runs)} runs): z = {z[key]:+.2f}; ROS - twin {_e(fr[key] - twin[key])} m rad = "
                  f"{(fr[key] - twin[key]) / spread:+.2f} spreads")
        return z

    if replay_twin is not None:
        common = min(len(r["step_kicks"]), replay_twin["steps"])
        diffs = [float(np.max(np.abs(np.asarray(r["step_kicks"][i]) - replay_twin["step_kicks"][i])))
                 for i in range(common)]
        parted = next((i for i, d in enumerate(diffs) if d > 0.0), None)
        print(f"replay twin against ROS: {common} common feedback steps, largest kick difference "
              f"{max(diffs, default=math.nan):.3e} rad ("
              + ("every step's kicks bit-identical" if parted is None else f"first different at step {parted + 1}")
              + f"); figures ROS - replay twin: mean {_e(fr['mean'] - replay_twin['mean'])}, end "
              f"{_e(fr['end'] - replay_twin['end'])} m rad")

    verdicts = compare(noise_runs, "noise: BPM-noise seeds")
    ok = all(abs(z) <= Z_AGREE for z in verdicts.values())
    print(("verdict: ROS agrees with the in-process runs within the noise" if ok else
           "verdict: ROS does NOT agree with the in-process runs within the noise")
          + f" (BPM-noise seeds; |z| <= {Z_AGREE:g} for both figures: "
          + ", ".join(f"{k} {z:+.2f}" for k, z in verdicts.items()) + ")")
    if timing_runs:
        zt = compare(timing_runs, "diagnosis: BPM-noise seeds and start-up timing")
        print("diagnosis: against runs whose start-up also reads other pulses, ROS is "
              + ("within" if all(abs(z) <= Z_AGREE for z in zt.values()) else "NOT within")
              + f" |z| <= {Z_AGREE:g} (" + ", ".join(f"{k} {z:+.2f}" for k, z in zt.items()) + ")")
    else:
        print("diagnosis: no start-up timing runs (the in-process start-up took as many pulses as the ROS one)")
    if replay_runs:
        zr = compare(replay_runs, "diagnosis: BPM-noise seeds, the ROS run's timing replayed")
        print("diagnosis: against runs with the ROS run's own timing, ROS is "
              + ("within" if all(abs(z) <= Z_AGREE for z in zr.values()) else "NOT within")
              + f" |z| <= {Z_AGREE:g} (" + ", ".join(f"{k} {z:+.2f}" for k, z in zr.items()) + ")")
    print(f"online_ros_agreement: {verdicts['mean']:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
