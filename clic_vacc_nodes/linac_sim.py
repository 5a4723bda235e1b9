"""linac_sim: the virtual CLIC main linac as a ROS 2 node (the "machine").

It owns the lattice, the misalignments (seed or file) and the physics, and
behaves like a real linac seen through its control system; the topic
contract is msg_docs/topics.md. In short:

* publishes, once and latched, the design configuration (/clic/machine_config,
  no seed, no misalignments) and the layout (/clic/layout, JSON);
* pulses at ``rate_hz`` (0 = as fast as tracking allows) and publishes every
  pulse's BPM readings (/clic/bpm/x, /clic/bpm/y), each tagged with the pulse
  id, stamp and the machine state it was taken under, plus the simulation
  truth (/clic/truth/..., never for a correction; like /clock, only while
  someone subscribes);
* accepts corrector setpoints (full arrays or named partial updates), bunch
  population, energy offset and quadrupole chain scaling; every request is
  validated when it arrives, queued with the pulse id it becomes effective at
  (``latency_pulses`` later) and applied just before that pulse
  (`clic_vacc.control.machine_control.MachineControl`, the same control system the
  in-process machine uses); the applied kicks are echoed on
  /clic/corrector/readback;
* acknowledges every request on /clic/request_ack: accepted with the pulse
  it applies at, or rejected (NaN/inf, wrong length, beyond limits,
  negative charge, unknown names) with the reason, keeping its last good
  state, and keeps running;
* publishes the machine time on /clock (pulse n at n / rate_hz s; 1/50 s
  per pulse when free running) and its health on /diagnostics every second,
  one status per component (machine, pulse_loop, model_builder, requests);
* runs with the operational errors of a profile and/or overrides
  (``profile``, ``machine_overrides``; clic_vacc/engine/imperfections.py),
  the message formats unchanged;
* with ``pulse_on_request`` (a simulation convenience, default off), a
  machine at a fixed rate that is waiting for its next slot pulses as soon
  as it accepts a request, and goes on pulsing at once until the request is
  applied (``latency_pulses`` later); its grid restarts from each such
  pulse, so a program on the same computer does not wait for slots;
* before its first pulse it waits (up to START_MATCH_S) until the stream
  subscriptions the graph already shows are matched, so a client or recorder
  started first gets pulse 1 (stream pulses are best effort, never resent);
* rate_hz, latency_pulses, truth_profile_every and bpm_resolution can be
  set at run time (`ros2 param set`), applied between two pulses;
* refuses to share its topics: at start it exits (status 3) if another node
  publishes on its BPM topics or another node has its name (it watches the
  graph for ``startup_check_s`` before publishing, and, as discovery can be
  slower, gives up within LATE_REFUSAL_S if an older machine's status shows
  the same topics); a
  second machine runs under another namespace (``--ros-args -r __ns:=/m2``:
  its topics are then /m2/clic/...). A publisher that appears later is
  reported as an ERROR on /diagnostics every second.

Threads: the executor (main thread) runs the subscription callbacks, which
only validate and queue; a pulse thread runs the machine and publishes.
Linear models of new beam conditions are built on a worker thread
(``Machine(background_builds=True)``); until one is ready the pulses under
that condition are tracked in full, so a condition change never stalls the
pulse loop for a model build. With ``log_dir`` set, an embedded
`McapRecorder` logs the topics of the run to one MCAP file (every topic, or
those ``log_regex`` / ``log_exclude_regex`` select; ``log_bpm_*``: the
small-log options of ``recorder``, docs/mcap_format.md).

Rejections are acknowledged and counted one by one, but logged (and so on
/rosout) throttled per topic: the first in full, then one count line per
REJECTION_LOG_S. At a fixed rate the pulse slots come from
`clic_vacc.control.pulse_schedule.PulseSchedule`; the start-up (until the first pulse
is made and the start condition's linear model is built) misses no slot.

Exit status: 0 stopped (SIGINT/SIGTERM, max_pulses), 1 error, 2 bad
parameters or configuration (machine, machine YAML, profile,
machine_overrides, misalignment_file, log_dir), 3 another machine on these topics.

    linac_sim --ros-args -p machine:=A -p seed:=3 -p latency_pulses:=2
    linac_sim --ros-args --params-file config/linac_sim.yaml
"""
from __future__ import annotations

import json
import os
import sys
import threading
import time
from typing import Any, Sequence

import numpy as np
import yaml

import rclpy
from rclpy.node import Node
from rclpy.qos import ReliabilityPolicy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import SetParametersResult
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Float64MultiArray, String

from clic_vacc.control.requests import NAMED, REQUESTS
from clic_vacc.control.settings import SettingError
# MAX_LAG_S: at a fixed rate, how late the pulse schedule may run before slots
# are skipped (a slow pulse is made up by the next ones, so the rate holds on
# average; /clock carries every pulse's slot time); the schedule is ROS-free
from clic_vacc.control.pulse_schedule import MAX_LAG_S
from clic_vacc_nodes import conversions as cv
from clic_vacc_nodes.log_throttle import CountingThrottle
from clic_vacc_nodes.node_main import BadParameters, NodeExit, run_main, split_args

NODE_NAME = "linac_sim"
STATUS_PERIOD_S = 1.0  # periodic OK status and readback republish
LINGER_S = 0.5  # after max_pulses: keep serving so reliable messages get out
REJECTION_LOG_S = 5.0  # rejections per topic: the first logged in full, then one count line per this
# At start, watch the graph this long (from node creation, beside the machine
# build) for another machine before claiming the topics: Fast DDS discovery
# on localhost took 0 to 2.7 s here (a missed initial announcement waits for
# the next one).
STARTUP_CHECK_S = 3.0
# Discovery can be slower than that under load (seen: > 3 s at a load average
# of 8-10 on 2 cores). For its first LATE_REFUSAL_S a machine also listens to
# the other machines' status (it carries their start time and BPM topic): the
# younger of two machines on the same topics gives up (exit 3); the older one
# keeps running and reports the shared topics.
LATE_REFUSAL_S = 10.0
# Before the first pulse: how long to wait for the stream subscriptions the
# graph already shows to be matched (the first pulses are not resent).
START_MATCH_S = 5.0
EXIT_TOPICS_TAKEN = 3
MACHINE_TOPICS = (cv.TOPIC_MACHINE_CONFIG, cv.TOPIC_LAYOUT, cv.TOPIC_BPM_X, cv.TOPIC_BPM_Y, cv.TOPIC_READBACK,
                  cv.TOPIC_TRUTH_EMITTANCE, cv.TOPIC_TRUTH_PROFILE, cv.TOPIC_SETPOINT_X, cv.TOPIC_SETPOINT_Y,
                  cv.TOPIC_SETPOINT_NAMED, cv.TOPIC_POPULATION, cv.TOPIC_ENERGY_OFFSET, cv.TOPIC_ENERGY_OFFSET_MODE,
                  cv.TOPIC_QUAD_SCALING, cv.TOPIC_TEST_PATTERN)

# name -> (default, description, range (lo, hi) or None). Declared up front
# with their ranges, listed by --help. RUNTIME ones may be changed while the
# node runs (`ros2 param set`; applied between two pulses), the others are
# read only (restart the node to change them).
PARAMETERS: dict[str, tuple[Any, str, tuple | None]] = {
    "machine": ("A", "machine configuration: 'A', 'B', 'C' (shipped) or a path to a machine YAML file", None),
    "seed": (0, "misalignment seed (10 um rms Gaussian offsets of quadrupoles, structures, BPMs); "
                "also seeds the BPM noise stream", (0, 2 ** 31 - 1)),
    "profile": ("", "optional parameter profile applied to the machine file: a shipped name ('operational', "
                    "'operational:noisy' for a variant) or a path (clic_vacc/machines/profiles; docs/operation.md)", None),
    "machine_overrides": ("", "optional JSON object of machine parameters applied after the profile, units of "
                              "the machine file; quoted for rcl, e.g. "
                              "-p \"machine_overrides:='{\\\"energy_jitter\\\": 1e-3}'\"", None),
    "misalignment_file": ("", "optional .npz/.json misalignment file (m); overrides seed for the offsets", None),
    "rate_hz": (50.0, "pulse rate [Hz]; 0 = as fast as tracking allows", (0.0, 10000.0)),
    "bpm_resolution": (-1.0, "BPM resolution, rms Gaussian noise per reading [m]; negative = the machine "
                             "configuration's value", (-1.0, 1.0e-3)),
    "latency_pulses": (0, "setpoints and condition changes take effect this many pulses after the next one "
                          "(0 = at the next pulse)", (0, 1000)),
    "truth_profile_every": (0, "publish /clic/truth/emittance_profile at pulse 1 and every N pulses (full tracking); 0 = never",
                            (0, 1000000)),
    "log_dir": ("", "if non-empty, record the topics of the run (every one, or those log_regex selects) to one "
                    "MCAP file in this directory", None),
    "log_regex": ("", "with log_dir: record only the topics containing a match of this regular expression "
                      "(ros2 bag record -e); empty = every topic", None),
    "log_exclude_regex": ("", "with log_dir: do not record the topics containing a match (ros2 bag record "
                              "--exclude-regex)", None),
    "log_bpm_quantum": (0.0, "with log_dir: store the BPM readings rounded to this step [m] (rounded down to a "
                             "power of two; the demo: 9.31e-10 = 2**-30); 0 = exact", (0.0, 1.0e-6)),
    "log_bpm_keep_per_state": (0, "with log_dir: store only the first K BPM pulses under each machine state "
                                  "(and those of log_bpm_every); 0 = every pulse (the demo)", (0, 1000000)),
    "log_bpm_every": (0, "with log_dir and log_bpm_keep_per_state: also store the BPM pulses whose id is a "
                         "multiple of this", (0, 1000000)),
    "max_pulses": (0, "stop after this many pulses (0 = run until SIGINT)", (0, 2 ** 31 - 1)),
    "pulse_on_request": (False, "simulation convenience (no real linac does this): at a fixed rate, a machine "
                                "waiting for its next slot pulses as soon as it accepts a request and until that "
                                "request is applied, its slot grid restarting from each such pulse; false = "
                                "pulses on the rate_hz grid only", None),
    "startup_check_s": (STARTUP_CHECK_S, "at start, watch the ROS graph this long (from node creation, during "
                                         "the machine build) for another machine on these topics or under this "
                                         "name before publishing anything (0 = one look)", (0.0, 60.0)),
}


RUNTIME_PARAMETERS = ("rate_hz", "latency_pulses", "truth_profile_every", "bpm_resolution")


def usage() -> str:
    return cv.parameter_usage(
        NODE_NAME, ["Virtual CLIC main linac (ROS 2 node); topics documented in msg_docs/topics.md."],
        [(name, default, text + (" (can be changed at run time)" if name in RUNTIME_PARAMETERS else ""), rng)
         for name, (default, text, rng) in PARAMETERS.items()])


def check_log_dir(log_dir: str) -> None:
    """BadParameters unless `log_dir` ('' = no log) is, or can be made, a writable directory."""
    if not log_dir:
        return
    try:
        os.makedirs(log_dir, exist_ok=True)
    except OSError as exc:
        raise BadParameters(f"bad parameters: log_dir {log_dir!r}: {exc.strerror or exc}") from None
    if not os.access(log_dir, os.W_OK | os.X_OK):
        raise BadParameters(f"bad parameters: log_dir {log_dir!r}: not writable")


def resolve_machine_file(machine: str) -> str:
    """Path of a machine YAML: an existing file or a shipped name ('A', ...)."""
    from clic_vacc.engine.config import resolve_machine_file as resolve

    return resolve(machine)


class LinacSim(Node):
    """The machine node. `start()` launches the pulse thread; `stop()` ends it.

    Raises `NodeExit` (status EXIT_TOPICS_TAKEN) at construction if another
    machine already uses its topics or its name.
    """

    def __init__(self, **node_kwargs):
        super().__init__(NODE_NAME, **node_kwargs)
        t_node = time.monotonic()  # discovery of the graph runs from here, beside the machine build
        from clic_vacc.engine.config import parse_machine_document
        from clic_vacc.engine.profiles import apply_to_document
        from clic_vacc.control.machine_control import MachineControl
        from clic_vacc.engine.machine import Machine

        for name, (default, _, _) in PARAMETERS.items():
            self.declare_parameter(name, default, cv.parameter_descriptor(
                name, *PARAMETERS[name], read_only=name not in RUNTIME_PARAMETERS))
        p = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.params = p
        self.latency = int(p["latency_pulses"])
        self.rate_hz = float(p["rate_hz"])
        self.profile_every = int(p["truth_profile_every"])
        self.max_pulses = int(p["max_pulses"])
        self.pulse_on_request = bool(p["pulse_on_request"])
        self.topics = {t: self.resolve_topic_name(cv.node_topic(t)) for t in MACHINE_TOPICS}
        self.bpm_topics = [self.topics[cv.TOPIC_BPM_X], self.topics[cv.TOPIC_BPM_Y]]

        check_log_dir(str(p["log_dir"]))
        # bad configuration (machine, its file, misalignment_file) exits 2, like a bad parameter
        try:
            path = resolve_machine_file(str(p["machine"]))
            with open(path, "r", encoding="utf-8") as fh:
                doc = yaml.safe_load(fh)
            cfg = parse_machine_document(doc, source=path)
        except (OSError, ValueError, KeyError, TypeError, yaml.YAMLError) as exc:
            raise BadParameters(f"bad parameters: machine {p['machine']!r}: {type(exc).__name__}: {exc}") from None
        if p["profile"] or p["machine_overrides"]:  # the published configuration carries them (what the machine runs)
            try:
                overrides = json.loads(p["machine_overrides"]) if p["machine_overrides"] else {}
                if not isinstance(overrides, dict):
                    raise ValueError("machine_overrides: expected a JSON object")
                doc = apply_to_document(doc, str(p["profile"]), overrides, f"the {NODE_NAME} parameter machine_overrides")
                cfg = parse_machine_document(doc, source=path)
            except (OSError, ValueError, KeyError, TypeError, yaml.YAMLError) as exc:
                raise BadParameters(f"bad parameters: profile {p['profile']!r} / machine_overrides "
                                    f"{p['machine_overrides']!r}: {type(exc).__name__}: {exc}") from None
        mis = str(p["misalignment_file"]) or None
        if mis is not None and not os.path.isfile(mis):
            raise BadParameters(f"bad parameters: misalignment_file {mis!r}: no such file")
        resolution = None if p["bpm_resolution"] < 0 else float(p["bpm_resolution"])
        # background builds: a new condition's linear model is built on a
        # worker thread, its pulses tracked meanwhile (no stall of the pulse loop)
        try:
            self.machine = Machine(cfg, seed=int(p["seed"]), misalignment=mis,
                                   bpm_resolution=resolution, background_builds=True)
        except (OSError, ValueError, KeyError) as exc:
            if mis is None:
                raise
            raise BadParameters(f"bad parameters: misalignment_file {mis!r}: {type(exc).__name__}: {exc}") from None
        self.control = MachineControl(self.machine, self.latency)
        self._doc = doc
        self._file_resolution = dict(doc["parameters"]["bpm_resolution"])  # the machine file's entry
        self._resolution_set = resolution is not None
        self._describe()
        self.n_bpms, self.n_corr = self.layout.n_bpms, self.layout.n_correctors
        self.hardware_id = f"clic_vacc/{cfg.name}"

        # Refuse to share the topics (before creating any publisher of ours).
        others = self._wait_for_others(t_node + float(p["startup_check_s"]))
        if others:
            raise NodeExit(f"refusing to start: {others}. Stop the other machine, or run this one under "
                           f"another namespace (--ros-args -r __ns:=/other)", EXIT_TOPICS_TAKEN)

        self._diag_lock = threading.Lock()
        self._param_lock = threading.Lock()
        self._param_pending: dict[str, Any] = {}  # accepted run-time changes, applied before the next pulse
        self._wake = threading.Event()  # a parameter change, a stop or a request: end the wait for the next pulse slot
        self._requested = threading.Event()  # pulse_on_request: a request accepted since the last pulse began
        self.triggered_pulses = 0  # pulses made early for a request (pulse_on_request)
        self._stop = threading.Event()
        self.done = threading.Event()  # pulse thread finished (max_pulses, error or stop)
        self._thread: threading.Thread | None = None
        self.pulses = 0
        self.schedule = None  # the pulse slots (PulseSchedule), made when the pulse thread starts
        self._warmed = False  # start-up over (first pulse made, start condition's model built)
        self.error: BaseException | None = None
        self._last_status_t = time.monotonic()
        self._last_status_pulse = 0
        self._last_status_missed = 0
        self._shared_reported = ""
        self.refused = ""  # why it stopped: an older machine found on its topics just after the start
        self._t_start = time.monotonic()
        self._started_ns = self.get_clock().now().nanoseconds

        # publishers
        def pub(msg_type, topic, qos):
            return self.create_publisher(msg_type, cv.node_topic(topic), qos, event_callbacks=cv.publisher_events())

        self.pub_config = pub(String, cv.TOPIC_MACHINE_CONFIG, cv.LATCHED_QOS)
        self.pub_layout = pub(String, cv.TOPIC_LAYOUT, cv.LATCHED_QOS)
        self.pub_bpm_x = pub(Float64MultiArray, cv.TOPIC_BPM_X, cv.STREAM_QOS)
        self.pub_bpm_y = pub(Float64MultiArray, cv.TOPIC_BPM_Y, cv.STREAM_QOS)
        self.pub_readback = pub(Float64MultiArray, cv.TOPIC_READBACK, cv.LATCHED_QOS)
        self.pub_diag = pub(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, cv.DIAGNOSTICS_QOS)
        self.pub_truth = pub(Float64MultiArray, cv.TOPIC_TRUTH_EMITTANCE, cv.STREAM_QOS)
        self.pub_profile = pub(Float64MultiArray, cv.TOPIC_TRUTH_PROFILE, cv.STREAM_QOS)
        self.pub_clock = pub(Clock, cv.TOPIC_CLOCK, cv.CLOCK_QOS)
        self.pub_ack = pub(String, cv.TOPIC_REQUEST_ACK, cv.ACK_QOS)
        self._ack_lock = threading.Lock()
        self._rejections_since_status: list[str] = []  # for the requests status
        self._reject_log = CountingThrottle("rejections", REJECTION_LOG_S)
        self._queued_digests: dict[int, str | None] = {}  # id(queued Change) -> its request's digest
        self.machine_time = cv.MachineTime(self.rate_hz)

        # subscriptions: validate and queue only
        def sub(msg_type, topic, to_request):
            resolved = self.topics[topic]
            self.create_subscription(msg_type, cv.node_topic(topic),
                                     lambda m: self._on_request(resolved, *to_request(m), cv.request_digest(m)),
                                     cv.COMMAND_QOS, event_callbacks=cv.subscription_events(self, resolved))

        for r in REQUESTS.values():  # the request table: kind, topic, message kind
            msg_type, decode = cv.REQUEST_MESSAGES[r.message]
            sub(msg_type, r.topic, lambda m, kind=r.kind, decode=decode: (kind, decode(m)))

        self._status_sub = self.create_subscription(DiagnosticArray, cv.TOPIC_DIAGNOSTICS, self._on_status,
                                                    cv.DIAGNOSTICS_QOS,
                                                    event_callbacks=cv.subscription_events(self, cv.TOPIC_DIAGNOSTICS))

        self._publish_description()
        self._publish_readback()
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f"machine {cfg.name} ({path}): {self.n_bpms} BPMs, {self.n_corr} correctors, "
            f"{self.layout.bpm_s[-1]:.1f} m; rate {self.rate_hz:g} Hz (0 = free running), "
            f"latency {self.latency} pulses; topics under {self.bpm_topics[0].rsplit('/bpm/', 1)[0]}/")

    # ------------------------------------------------------------ parameters
    def _describe(self) -> None:
        """The design configuration (the YAML has no seed and no offsets; an
        overridden bpm_resolution says so) and the layout, exactly as the
        in-process interface reports it."""
        from clic_vacc.control.machine_control import machine_layout

        doc = self._doc
        entry = doc["parameters"]["bpm_resolution"] = dict(self._file_resolution)
        if self._resolution_set:
            entry["value"] = self.machine.bpm_resolution
            entry["why"] = f"set by the {NODE_NAME} parameter bpm_resolution"
        self.config_text = yaml.safe_dump(doc, sort_keys=False)
        self.layout = machine_layout(self.machine)

    def _publish_description(self) -> None:
        self.pub_config.publish(String(data=self.config_text))
        self.pub_layout.publish(String(data=cv.layout_json(self.layout, self.latency)))

    def _on_set_parameters(self, params) -> SetParametersResult:
        """`ros2 param set`: rclpy has refused read-only parameters, wrong types
        and values outside the declared ranges already (with its reason);
        the run-time ones are queued here and applied between two pulses."""
        changes = {}
        for prm in params:
            if prm.name not in RUNTIME_PARAMETERS:
                return SetParametersResult(successful=False, reason=(
                    f"{prm.name} cannot change at run time (restart {NODE_NAME}); run-time parameters: "
                    f"{', '.join(RUNTIME_PARAMETERS)}"))
            lo, hi = PARAMETERS[prm.name][2]
            if not lo <= prm.value <= hi:  # rclpy checks too; never trust a NaN
                return SetParametersResult(successful=False, reason=f"{prm.name} {prm.value!r} outside [{lo}, {hi}]")
            changes[prm.name] = prm.value
        with self._param_lock:
            self._param_pending.update(changes)
        self._wake.set()
        if self._thread is None:  # not pulsing (yet): nothing to wait for
            self._apply_parameters()
        return SetParametersResult(successful=True, reason="applied before the next pulse")

    def _apply_parameters(self) -> None:
        """Apply accepted run-time parameter changes (between two pulses)."""
        with self._param_lock:
            changes, self._param_pending = self._param_pending, {}
        if not changes:
            return
        describe = False
        for name, value in changes.items():
            if name == "rate_hz":
                self.rate_hz = float(value)
                self.machine_time.set_rate(self.rate_hz, self.pulses)
            elif name == "truth_profile_every":
                self.profile_every = int(value)
            elif name == "latency_pulses":
                self.latency = int(value)
                self.control.set_latency(self.latency)
                describe = True
            elif name == "bpm_resolution":
                v = float(value)
                self._resolution_set = v >= 0
                self.machine.bpm_resolution = v if v >= 0 else self.machine.cfg.bpm_resolution
                describe = True
            self.params[name] = value
        if describe:
            self._describe()
            self._publish_description()
        self.get_logger().info("parameters changed: " + ", ".join(f"{k}={v!r}" for k, v in changes.items()))

    # ------------------------------------------------------------ the graph
    def _others(self, own_publishers: int) -> str:
        """Why another machine shares our topics ('' if none): publishers on
        the BPM topics beyond our own, or a second node with our name."""
        found = []
        for t in self.bpm_topics:
            infos = self.get_publishers_info_by_topic(t)
            if len(infos) > own_publishers:
                nodes = sorted({f"{i.node_namespace.rstrip('/')}/{i.node_name}" for i in infos})
                found.append(f"{len(infos) - own_publishers} other publisher(s) on {t} (nodes {nodes})")
        me = (self.get_name(), self.get_namespace())
        n_named = sum(1 for nn in self.get_node_names_and_namespaces() if nn == me)
        if n_named > 1:
            found.append(f"{n_named - 1} other node(s) named {self.get_fully_qualified_name()} in the graph")
        return "; ".join(found)

    def _wait_for_others(self, deadline: float) -> str:
        """Poll the graph until deadline (discovery takes a moment) for another
        machine; once one is seen, up to 1 s more for the whole picture (a
        publisher is often known before the node that owns it, or the other
        way round)."""
        named_by = None
        while True:
            others = self._others(own_publishers=0)
            now = time.monotonic()
            if others and named_by is None:
                named_by = now + 1.0
            whole = "publisher" in others and "_NODE_NAME_UNKNOWN_" not in others
            if others and (whole or now >= named_by):
                return others
            if not others and now >= deadline:
                return ""
            time.sleep(0.05)

    def _on_status(self, msg: DiagnosticArray) -> None:
        """Another machine's status on our BPM topic, started before us: we are
        the newcomer whose start-up check discovery outran; give the topics back."""
        if time.monotonic() - self._t_start > LATE_REFUSAL_S:
            self.destroy_subscription(self._status_sub)  # in the executor thread: safe
            return
        for st in msg.status:
            if not st.name.endswith("/machine") or st.message != "running":  # any machine's; bpm_topic decides
                continue
            kv = {v.key: v.value for v in st.values}
            try:
                theirs = int(kv.get("started_at_ns", ""))
            except ValueError:
                continue
            if kv.get("bpm_topic") == self.bpm_topics[0] and theirs < self._started_ns and not self.refused:
                self.refused = (f"a machine started {(self._started_ns - theirs) * 1e-9:.1f} s before this one "
                                f"publishes on {self.bpm_topics[0]} ({self._others(own_publishers=1)})")
                self._stop.set()

    # ------------------------------------------------------------ lifecycle
    def start(self) -> None:
        self._t_start = time.monotonic()
        self._thread = threading.Thread(target=self._run, name="linac_sim_pulses", daemon=True)
        self._thread.start()

    def _await_stream_subscribers(self, timeout_s: float) -> None:
        """Wait (bounded) until every best-effort subscription the graph shows on
        the per-pulse streams is matched to our publisher: a client or recorder
        started before the machine then gets pulse 1 (a volatile stream does not
        resend, and at a slow rate the next pulse may be far away)."""
        pubs = (self.pub_bpm_x, self.pub_bpm_y, self.pub_truth, self.pub_profile)
        deadline = time.monotonic() + timeout_s

        def unmatched():
            for pub in pubs:
                known = sum(1 for info in self.get_subscriptions_info_by_topic(pub.topic_name)
                            if info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT)
                if pub.get_subscription_count() < known:
                    return pub.topic_name
            return None

        while (topic := unmatched()) is not None and not self._stop.is_set():
            if time.monotonic() >= deadline:
                self.get_logger().info(f"starting without waiting longer for the subscriptions of {topic} to match")
                return
            time.sleep(0.01)

    def stop(self, timeout: float = 30.0) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout)
        self.machine.conditions.close()

    # ------------------------------------------------------------ diagnostics
    def _diag(self, level: bytes, name: str, message: str, values: dict) -> None:
        self._diag_array([(level, name, message, values)])

    def _diag_array(self, statuses, stamp=None) -> None:
        """One DiagnosticArray of (level, name, message, values) statuses,
        stamped now or at `stamp` (builtin_interfaces/Time)."""
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg() if stamp is None else stamp
        for level, name, message, values in statuses:
            msg.status.append(DiagnosticStatus(
                level=level, name=name, message=message, hardware_id=self.hardware_id,
                values=[KeyValue(key=str(k), value=str(v)) for k, v in values.items()]))
        with self._diag_lock:
            self.pub_diag.publish(msg)

    def _ack(self, topic: str, accepted: bool, reason: str, value: Any, after: int, effective: int | None = None,
             level: str = "OK", stage: str = "arrival", digest: str | None = None) -> None:
        """Publish one acknowledgement on the request_ack topic (msg_docs/topics.md);
        `digest`: `conversions.request_digest` of the request as received."""
        doc = {"topic": topic, "accepted": accepted, "level": level, "reason": reason, "stage": stage,
               "received_after_pulse": after, "effective_pulse": effective, "value": cv.value_text(value),
               "value_digest": digest}
        with self._ack_lock:
            if not accepted:
                self._rejections_since_status.append(f"{topic}: {reason}")
            self.pub_ack.publish(String(data=json.dumps(doc)))

    def _reject(self, topic: str, reason: str, value: Any, after: int, level: str = "ERROR",
                stage: str = "arrival", digest: str | None = None) -> None:
        self._ack(topic, False, reason, value, after, level=level, stage=stage, digest=digest)
        # the first in full, then one line per REJECTION_LOG_S per topic (a flood is not a log flood)
        with self._ack_lock:
            lines = self._reject_log.event(topic, f"rejected {topic}: {reason}")
        for line in lines:
            self.get_logger().warning(line)

    # --------------------------------------------------------------- inputs
    def _on_request(self, topic: str, kind: str, value, digest: str | None = None) -> None:
        """Validate (clic_vacc.control.settings, through the control) and queue, or reject with the reason."""
        from clic_vacc.control.requests import EmptyRequest

        try:
            ch = self.control.submit(kind, value, topic)
        except SettingError as exc:
            level = "WARN" if isinstance(exc, EmptyRequest) else "ERROR"
            shown = dict(zip(value[0], value[1].tolist())) if kind == NAMED else value
            self._reject(topic, str(exc), shown, self.control.frozen, level, digest=digest)
            return
        with self._ack_lock:
            self._queued_digests[id(ch)] = digest  # for a refusal at application (should not happen)
        self._ack(topic, True, f"accepted, effective at pulse {ch.effective}", ch.value, ch.received_after,
                  ch.effective, digest=digest)
        if self.pulse_on_request:
            self._requested.set()
            self._wake.set()

    # ---------------------------------------------------------------- pulses
    def _publish_readback(self) -> None:
        self.pub_readback.publish(cv.readback_message(*self.control.readback()))

    def _before_pulse(self, prep) -> None:
        with self._ack_lock:
            for ch in prep.applied:
                self._queued_digests.pop(id(ch), None)
            refused = [(ch, reason, self._queued_digests.pop(id(ch), None)) for ch, reason in prep.rejected]
        for ch, reason, digest in refused:
            self._reject(ch.source, reason, ch.value, prep.pulse_id - 1, stage="application", digest=digest)
        if prep.corrector_changed:
            self._publish_readback()  # just before the first pulse under the new kicks

    def state(self):
        return self.control.state()

    def pulse_once(self) -> None:
        pid = self.control.frozen + 1
        # the first pulse too, so a log always has the profile before any change
        profile = self.profile_every > 0 and (pid == 1 or pid % self.profile_every == 0)
        p, st, prep = self.control.pulse(before=self._before_pulse, profile=profile)
        if p.pulse_id != prep.pulse_id:
            raise RuntimeError(f"pulse id mismatch: machine {p.pulse_id}, control {prep.pulse_id}")
        pid = prep.pulse_id
        # /clock and the truth only when someone subscribes (a correction does neither): a
        # message nobody is matched to reaches nobody, and building and publishing it
        # cost the pulse loop about 0.1 ms (issue 16)
        if self.pub_clock.get_subscription_count():
            self.pub_clock.publish(cv.clock_message(self.machine_time.ns(pid)))  # before the pulse's messages
        stamp = self.get_clock().now().seconds_nanoseconds()
        self.pub_bpm_x.publish(cv.bpm_message(pid, stamp[0], stamp[1], st, p.bpm_x))
        self.pub_bpm_y.publish(cv.bpm_message(pid, stamp[0], stamp[1], st, p.bpm_y))
        if self.pub_truth.get_subscription_count():
            self.pub_truth.publish(cv.float_multi_array([pid, p.truth.emittance_x, p.truth.emittance_y],
                                                        "pulse_id+eps_x+eps_y"))
        if profile:
            n = self.n_bpms
            self.pub_profile.publish(cv.float_multi_array(
                np.concatenate([[pid], p.truth.profile_y, p.truth.profile_x]),
                dims=[("pulse_id+eps_y+eps_x", 1 + 2 * n), ("bpm", n)]))
        self.pulses = pid

    @property
    def missed_slots(self) -> int:
        """Fixed-rate pulse slots skipped after a slow pulse (not during start-up), in total."""
        return self.schedule.missed if self.schedule is not None else 0

    def _status(self) -> None:
        # slots a stall has already put beyond the catch-up window count now, not at the next pulse
        self.schedule.account()
        # stamped when the counts are read: building the statuses can take a while on a starved box
        stamp = self.get_clock().now().to_msg()
        now = time.monotonic()
        dt = now - self._last_status_t
        rate = (self.pulses - self._last_status_pulse) / dt if dt > 0 else 0.0
        missed = self.missed_slots - self._last_status_missed
        self._last_status_t, self._last_status_pulse, self._last_status_missed = now, self.pulses, self.missed_slots
        c = self.control
        s = c.state()
        OK, WARN = DiagnosticStatus.OK, DiagnosticStatus.WARN
        with self._ack_lock:
            rejections, self._rejections_since_status = self._rejections_since_status, []
            throttled = self._reject_log.flush()
        for line in throttled:
            self.get_logger().warning(line)
        pending_models = self.machine.conditions.pending()
        rate_text = f"{rate:.1f} Hz" + (f" of {self.rate_hz:g} Hz requested" if self.rate_hz else " (free running)")
        # one status per component, all in one array (as diagnostic aggregators expect)
        self._diag_array(stamp=stamp, statuses=[
            (OK, cv.status_name(self, "machine"), "running", {
                "pulse_id": self.pulses, "pulse_rate_hz": f"{rate:.1f}", "rate_hz_requested": self.rate_hz,
                "missed_pulses": self.missed_slots, "corrector_revision": s.corrector_revision,
                "bunch_population": s.bunch_population, "energy_offset": s.energy_offset,
                "energy_offset_mode": s.energy_offset_mode, "rf_scale": s.rf_scale,
                "quad_scale_f": s.quad_scale_f, "quad_scale_d": s.quad_scale_d, "latency_pulses": self.latency,
                "pending_changes": c.pending(), "accepted_total": c.accepted, "rejected_total": c.rejected,
                "models_pending": pending_models, "started_at_ns": self._started_ns,
                "pulse_on_request": self.pulse_on_request, "triggered_pulses": self.triggered_pulses,
                "bpm_topic": self.bpm_topics[0],
                # beam delivered (nominal) and spent on tests (engine/test_pattern.py)
                "test_pattern_every": self.machine.test_pattern.every, **self.machine.beam_account.as_dict()}),
            (WARN if missed else OK, cv.status_name(self, "pulse_loop"),
             (f"missed {missed} pulse slots: " if missed else "") + rate_text, {
                 "pulse_rate_hz": f"{rate:.1f}", "rate_hz_requested": self.rate_hz, "missed_pulses": self.missed_slots,
                 "missed_last_period": missed, "machine_time_s": f"{self.machine_time.ns(self.pulses) * 1e-9:.6f}"}),
            (OK, cv.status_name(self, "model_builder"),
             f"{pending_models} linear model(s) waiting or building" if pending_models else "idle", {
                 "models_pending": pending_models, "models_built": self.machine.conditions.builds}),
            (WARN if rejections else OK, cv.status_name(self, "requests"),
             f"{len(rejections)} rejected in the last period, last: {rejections[-1]}" if rejections else
             "no rejection in the last period", {
                 "accepted_total": c.accepted, "rejected_total": c.rejected, "pending_changes": c.pending(),
                 "ack_topic": self.resolve_topic_name(cv.node_topic(cv.TOPIC_REQUEST_ACK))}),
        ])
        if missed:
            self.get_logger().warning(
                f"missed {missed} pulse slots in the last {dt:.1f} s: {rate:.1f} Hz of {self.rate_hz:g} Hz "
                f"requested ({self.missed_slots} missed in total)")
        self._publish_readback()
        others = self._others(own_publishers=1)
        if others:
            self._diag(DiagnosticStatus.ERROR, cv.status_name(self, "machine"), f"topics shared: {others}", {})
            if others != self._shared_reported:
                self.get_logger().error(f"another machine shares the topics: {others}")
        self._shared_reported = others

    def _warming_up(self) -> bool:
        """Start-up: until the start condition's linear model is built (the
        first build; later conditions' builds do not prolong it), pulses are
        tracked in full (slow); their slots are not missed pulses."""
        c = self.machine.conditions
        return not self._warmed and c.builds == 0 and c.pending() > 0

    def _run(self) -> None:
        from clic_vacc.control.pulse_schedule import PulseSchedule

        self._await_stream_subscribers(START_MATCH_S)
        schedule = self.schedule = PulseSchedule(self.rate_hz, max_lag_s=MAX_LAG_S)
        next_status = time.monotonic()
        try:
            while not self._stop.is_set():
                self._wake.clear()
                self._apply_parameters()
                if self.rate_hz != schedule.rate_hz:  # rate_hz changed: a new schedule from now
                    schedule.set_rate(self.rate_hz)
                now = time.monotonic()
                if now >= next_status:
                    self._status()
                    next_status = now + STATUS_PERIOD_S
                wait = schedule.wait_s()
                # pulse_on_request: a request accepted, or one still queued (latency_pulses > 0: the
                # pulses up to its effective one follow at once)
                triggered = wait > 0 and self.pulse_on_request and (self._requested.is_set() or self.control.pending() > 0)
                if wait > 0 and not triggered:
                    self._wake.wait(min(wait, next_status - now))
                    continue
                self._requested.clear()  # a request from now on asks for the pulse after this one
                if triggered:  # pulse_on_request: this pulse now, the next slot one period after it
                    schedule.set_rate(self.rate_hz)
                    self.triggered_pulses += 1
                self.pulse_once()
                # fixed rate on a fixed grid of slots (clic_vacc.control.pulse_schedule): after a
                # slow pulse the machine catches up up to MAX_LAG_S; slots further back
                # are skipped and count as missed pulses, except during the start-up
                warming = self._warming_up()
                self._warmed = self._warmed or not warming
                schedule.pulse_done(warming_up=warming)
                if not schedule.period:
                    # free running: let the executor thread (setpoints) take
                    # the GIL now, not after the 5 ms switch interval
                    time.sleep(0)
                if self.max_pulses and self.pulses >= self.max_pulses:
                    self._status()
                    break
        except Exception as exc:  # noqa: BLE001 - context shut down under us, or a physics error
            if rclpy.ok(context=self.context) and not self._stop.is_set():
                self.error = exc
                self.get_logger().error(f"pulse loop stopped: {type(exc).__name__}: {exc}")
        finally:
            self.done.set()


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    rc = split_args(NODE_NAME, argv, usage)
    if rc is not None:
        return rc

    def body(session) -> int:
        node = session.add(LinacSim())
        session.on_close(lambda: print(f"{NODE_NAME}: stopped after {node.pulses} pulses", flush=True))
        if node.params["log_dir"]:
            from clic_vacc_nodes.recorder import McapRecorder

            p = node.params
            try:
                recorder = McapRecorder(all_topics=not p["log_regex"], regex=p["log_regex"],
                                        exclude_regex=p["log_exclude_regex"], bpm_quantum_m=p["log_bpm_quantum"],
                                        bpm_keep_per_state=p["log_bpm_keep_per_state"], bpm_every=p["log_bpm_every"],
                                        log_dir=p["log_dir"], prefix=NODE_NAME, node_name=f"{NODE_NAME}_recorder")
            except ValueError as exc:  # a pattern that does not compile: nothing recorded, no pulse
                raise BadParameters(f"log_*: {exc}") from None
            except OSError as exc:  # checked at start; the directory can still go away or fill up
                raise BadParameters(f"bad parameters: log_dir {p['log_dir']!r}: {exc}") from None
            session.add(recorder)

            def close_log():
                recorder.close()
                print(f"{NODE_NAME}: wrote {recorder.message_count} messages to {recorder.path}"
                      + (f" ({recorder.bpm_dropped} BPM messages thinned out)" if recorder.bpm_dropped else ""),
                      flush=True)

            session.on_close(close_log)
            # let the recorder discover our topics before the first pulses
            session.executor.spin_once(timeout_sec=0.05)
        session.on_close(node.stop)  # first: no pulses while the log closes
        node.start()
        session.spin(until=node.done.is_set)
        if node.refused:
            raise NodeExit(f"refusing to go on: {node.refused}. Stop the other machine, or run this one under "
                           f"another namespace (--ros-args -r __ns:=/other)", EXIT_TOPICS_TAKEN)
        if node.done.is_set():
            deadline = time.monotonic() + LINGER_S
            session.spin(until=lambda: time.monotonic() >= deadline, period_s=0.05)
        return 1 if node.error is not None else 0

    return run_main(NODE_NAME, argv, body, exit_if_threads_left=True)


if __name__ == "__main__":
    sys.exit(main())
