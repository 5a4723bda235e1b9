"""Topic names, QoS profiles and message <-> numpy conversions of the clic_vacc
ROS interface (msg_docs/topics.md is the reference).

Shared by the machine (`linac_sim`), the ROS adapter (`ros_machine`) and the
tests, so the index maps of the Float64MultiArray messages live in one place.
Only common_interfaces types are used (contract guarantee 6).
"""
from __future__ import annotations

import array
import hashlib
import json
import math
from typing import Sequence

import numpy as np
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.event_handler import PublisherEventCallbacks, SubscriptionEventCallbacks
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_policy_name_from_kind
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, MultiArrayDimension, String

from clic_vacc.control import requests as rq
from clic_vacc.control.interface import Layout, MachineState
from clic_vacc.control.pulse_matcher import Frame as BpmFrame
from clic_vacc.engine.condition import ENERGY_OFFSET_MODES

# ------------------------------------------------------------------- topics
TOPIC_MACHINE_CONFIG = "/clic/machine_config"
TOPIC_LAYOUT = "/clic/layout"
TOPIC_BPM_X = "/clic/bpm/x"
TOPIC_BPM_Y = "/clic/bpm/y"
TOPIC_READBACK = "/clic/corrector/readback"
# request topics: from the request table (clic_vacc.control.requests)
TOPIC_SETPOINT_X = rq.REQUESTS[rq.KICKS_X].topic
TOPIC_SETPOINT_Y = rq.REQUESTS[rq.KICKS_Y].topic
TOPIC_SETPOINT_NAMED = rq.REQUESTS[rq.NAMED].topic
TOPIC_POPULATION = rq.REQUESTS[rq.POPULATION].topic
TOPIC_ENERGY_OFFSET = rq.REQUESTS[rq.ENERGY_OFFSET].topic
TOPIC_ENERGY_OFFSET_MODE = rq.REQUESTS[rq.ENERGY_MODE].topic
TOPIC_QUAD_SCALING = rq.REQUESTS[rq.QUAD_SCALING].topic
TOPIC_TEST_PATTERN = rq.REQUESTS[rq.TEST_PATTERN].topic
TOPIC_DIAGNOSTICS = "/diagnostics"
TOPIC_TRUTH_EMITTANCE = "/clic/truth/emittance"
TOPIC_TRUTH_PROFILE = "/clic/truth/emittance_profile"
TOPIC_PROGRESS = "/clic/correction/progress"
TOPIC_CLOCK = "/clock"  # machine time (rosgraph_msgs/Clock): relative like the clic topics, so /m2/clock under /m2
TOPIC_REQUEST_ACK = "/clic/request_ack"
TOPIC_SUMMARY = "/clic/correction/summary"

# The ROS message of each request message kind, and its value for the request table's validator.
REQUEST_MESSAGES = {
    rq.FLOAT_ARRAY: (Float64MultiArray, lambda m: from_float_array(m.data)),
    rq.NAMED_POSITIONS: (JointState, lambda m: (list(m.name), from_float_array(m.position))),
    rq.FLOAT: (Float64, lambda m: float(m.data)),
    rq.TEXT: (String, lambda m: m.data),
}


def node_topic(topic: str) -> str:
    """The name a node creates `topic` under: relative (so a node started
    with ``-r __ns:=/m2`` uses /m2/clic/...), except /diagnostics, which
    stays global as ROS diagnostics aggregators expect. In the root
    namespace it resolves to the TOPIC_* name itself."""
    return topic if topic == TOPIC_DIAGNOSTICS else topic.lstrip("/")


def value_text(value) -> str:
    """A request value as the machine's `input` statuses show it (`value`):
    the repr of the value (an array as a list), cut to 200 characters."""
    if isinstance(value, np.ndarray) and value.ndim == 1 and value.size > _SHOWN_VALUES:
        # the same text without spelling out a 685-value array: every float's
        # repr takes >= 3 characters, so the first _SHOWN_VALUES give > 200
        text = "[" + ", ".join(repr(v) for v in value[:_SHOWN_VALUES].tolist())
        return text[:197] + "..."
    text = repr(value.tolist() if isinstance(value, np.ndarray) else value)
    return text if len(text) <= 200 else text[:197] + "..."


_SHOWN_VALUES = 41  # 41 floats, 40 ", ": at least 203 characters


def named_setpoint(corrector_names: Sequence[str], want: dict, current: tuple[np.ndarray, np.ndarray]):
    """One /clic/corrector/setpoint_named request for a corrector change of
    one or both planes: only the entries of `want` (plane -> full kick array
    [rad]) that differ from `current` (x, y) [rad], as '<corrector>/<plane>';
    None if none differs (an empty named setpoint is rejected)."""
    names: list[str] = []
    positions: list[np.ndarray] = []
    for plane, now in zip(rq.PLANES, current):
        if plane not in want:
            continue
        v = np.asarray(want[plane], dtype=np.float64)
        idx = np.flatnonzero(v != np.asarray(now, dtype=np.float64))
        names += [f"{corrector_names[i]}/{plane}" for i in idx.tolist()]
        positions.append(v[idx])
    if not names:
        return None
    msg = JointState()
    msg.name = names
    msg.position = to_float_array(np.concatenate(positions))
    return msg


def request_digest(msg) -> str:
    """Fingerprint of a request message's content exactly as sent (16 hex
    digits of BLAKE2b over the type name and the float64 bytes / UTF-8 text
    of its fields): the machine puts it in every acknowledgement
    (`value_digest`), and a client knows an acknowledgement is of its own
    request only when it names a value the client sent (contract guarantee 9),
    even where `value` is cut to 200 characters. Layout, header and a
    JointState's velocity/effort are not part of a request and not hashed."""
    h = hashlib.blake2b(digest_size=8)
    h.update(type(msg).__name__.encode())
    if hasattr(msg, "position"):  # sensor_msgs/JointState: a named setpoint
        h.update("\0".join(msg.name).encode())
        h.update(b"\1")
        h.update(np.asarray(msg.position, dtype="<f8").tobytes())
    elif isinstance(msg.data, str):  # std_msgs/String
        h.update(msg.data.encode())
    else:  # std_msgs/Float64 or Float64MultiArray
        h.update(np.asarray(msg.data, dtype="<f8").tobytes())
    return h.hexdigest()


def status_name(node, task: str) -> str:
    """Name of a node's DiagnosticStatus for `task`: the node's namespace and
    name, then the task (linac_sim/machine; linac_a/linac_sim/machine for
    ``-r __ns:=/linac_a``), since /diagnostics is shared by every namespace."""
    return f"{node.get_fully_qualified_name().lstrip('/')}/{task}"


# ---------------------------------------------------------------------- QoS
# Layout, configuration, readback, correction summary: a late joiner (or a
# recorder / replay) gets the last message.
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
# Setpoints, beam/optics condition requests.
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
# Correction progress: a run's history, kept for late joiners. A recorder or
# display that discovers dw_corrector after its first window still gets every
# message (a volatile topic lost the first one when discovery was slow).
PROGRESS_HISTORY = 1000
PROGRESS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=PROGRESS_HISTORY,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)


def reliable_volatile_qos(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# /clic/request_ack: one message per request, reliable; deep enough for a
# burst of requests (a consumer that needs every ack keeps up or asks deeper).
ACK_QOS = reliable_volatile_qos(100)
# /clock: reliable keep_last 1, so both best-effort (rclpy's time source,
# rclcpp's ClockQoS) and reliable subscribers match.
CLOCK_QOS = reliable_volatile_qos(1)
# Per-pulse streams (BPMs, truth): sensor-data style, best effort, volatile.
# The publisher keeps 10 samples; a subscriber should ask for a deeper queue
# (STREAM_SUB_DEPTH) so a burst of pulses while its callback thread is busy
# is queued instead of overwritten (keep_last drops the oldest).
STREAM_PUB_DEPTH = 10
STREAM_SUB_DEPTH = 200
STREAM_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STREAM_PUB_DEPTH,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
STREAM_SUB_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=STREAM_SUB_DEPTH,
                            reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)


# rclpy gives every publisher and subscription two QoS-event handlers by default
# (incompatible QoS, incompatible type). Each is a waitable that the
# SingleThreadedExecutor enters, counts and adds to a new wait set in Python on
# every wait, i.e. for every message: with dw_corrector's 21 publishers and
# subscriptions a wait took 0.36 ms, 0.12 ms without them (issue 16,
# bench/dw_ros.py). The nodes' publishers on the pulse path take none (the
# subscriber at the other end reports an incompatible offer); their
# subscriptions keep the one warning that matters: an incompatible publisher's
# messages will not arrive.


def publisher_events() -> PublisherEventCallbacks:
    """Event callbacks for a publisher: none (no QoS-event waitables)."""
    return PublisherEventCallbacks(use_default_callbacks=False)


def subscription_events(node, topic: str) -> SubscriptionEventCallbacks:
    """Event callbacks for a subscription of `node` on `topic`: only the
    incompatible-QoS warning (rclpy's default text), one waitable."""
    logger = node.get_logger()

    def incompatible_qos(event):
        logger.warning(f"New publisher discovered on topic '{topic}', offering incompatible QoS. No messages will "
                       f"be received from it. Last incompatible policy: "
                       f"{qos_policy_name_from_kind(event.last_policy_kind)}")
    return SubscriptionEventCallbacks(incompatible_qos=incompatible_qos, use_default_callbacks=False)


# -------------------------------------------------------------- machine time
# At rate_hz 0 (free running) the machine clock still advances by the
# period of CLIC's repetition rate per pulse: machine time is then the beam
# time the same pulses take on the real machine.
NOMINAL_RATE_HZ = 50.0


class MachineTime:
    """Machine time of pulse n [ns]: n / rate_hz s from 0, continued
    monotonically when rate_hz changes (from the last pulse's time on);
    at rate_hz 0, n / NOMINAL_RATE_HZ."""

    def __init__(self, rate_hz: float):
        self.base_pulse, self.base_ns = 0, 0
        self.rate = self._effective(rate_hz)

    @staticmethod
    def _effective(rate_hz: float) -> float:
        return float(rate_hz) if rate_hz > 0 else NOMINAL_RATE_HZ

    def ns(self, pulse_id: int) -> int:
        return self.base_ns + int(round((pulse_id - self.base_pulse) * 1e9 / self.rate))

    def set_rate(self, rate_hz: float, last_pulse: int) -> None:
        """A new rate from the pulse after `last_pulse` on."""
        self.base_ns, self.base_pulse = self.ns(last_pulse), last_pulse
        self.rate = self._effective(rate_hz)


def clock_message(t_ns: int):
    from builtin_interfaces.msg import Time
    from rosgraph_msgs.msg import Clock

    return Clock(clock=Time(sec=t_ns // 1_000_000_000, nanosec=t_ns % 1_000_000_000))


# ------------------------------------------------------------- BPM messages
# data = [pulse_id, stamp_sec, stamp_nanosec, bunch_population, energy_offset,
#         quad_scale_f, quad_scale_d, corrector_revision, energy_offset_mode,
#         reading_0 .. reading_{n-1}]
# energy_offset_mode is an index into ENERGY_OFFSET_MODES (the layout's
# "energy_offset_modes": 0 injection, 1 gradient, 2 constant).
STATE_FIELDS = ("pulse_id", "stamp_sec", "stamp_nanosec", "bunch_population", "energy_offset",
                "quad_scale_f", "quad_scale_d", "corrector_revision", "energy_offset_mode")
N_STATE = len(STATE_FIELDS)
I_PULSE_ID, I_STAMP_SEC, I_STAMP_NSEC, I_POPULATION, I_ENERGY_OFFSET, I_SCALE_F, I_SCALE_D, \
    I_REVISION, I_ENERGY_MODE = range(N_STATE)
BPM_DIM_LABEL = "state+bpm"

# Readback: [corrector_revision, applied_at_pulse_id, x_0..x_{m-1}, y_0..y_{m-1}]
READBACK_HEADER = ("corrector_revision", "applied_at_pulse_id")


def to_float_array(values) -> array.array:
    """float64 values as array.array('d'): the fast path of rosidl's sequence setter."""
    return array.array("d", np.ascontiguousarray(values, dtype=np.float64).tobytes())


def from_float_array(data) -> np.ndarray:
    """msg.data (array.array('d') or a list) -> float64 ndarray (a copy)."""
    if isinstance(data, array.array):
        return np.frombuffer(data, dtype=np.float64).copy()
    return np.asarray(data, dtype=np.float64)


def float_multi_array(values, label: str = "", dims: Sequence[tuple[str, int]] | None = None) -> Float64MultiArray:
    msg = Float64MultiArray()
    msg.data = to_float_array(values)
    n = len(msg.data)
    for name, size in (dims if dims is not None else ([(label, n)] if label else [])):
        msg.layout.dim.append(MultiArrayDimension(label=name, size=int(size), stride=int(size)))
    return msg


def bpm_message(pulse_id: int, stamp_sec: int, stamp_nanosec: int, state: MachineState,
                readings: np.ndarray) -> Float64MultiArray:
    head = (pulse_id, stamp_sec, stamp_nanosec, state.bunch_population, state.energy_offset,
            state.quad_scale_f, state.quad_scale_d, state.corrector_revision,
            ENERGY_OFFSET_MODES.index(state.energy_offset_mode))
    values = np.concatenate([np.asarray(head, dtype=np.float64), np.asarray(readings, dtype=np.float64)])
    return float_multi_array(values, BPM_DIM_LABEL)


def decode_bpm(msg: Float64MultiArray, n_bpms: int | None = None) -> BpmFrame:
    d = from_float_array(msg.data)
    if d.size < N_STATE or (n_bpms is not None and d.size != N_STATE + n_bpms):
        raise ValueError(f"BPM message of {d.size} values, expected {N_STATE} + n_bpms")
    return BpmFrame(int(d[I_PULSE_ID]), int(d[I_STAMP_SEC]) * 1_000_000_000 + int(d[I_STAMP_NSEC]),
                    state_from_values(d), d[N_STATE:])


def state_from_values(d) -> MachineState:
    """The tags of a BPM message (rf_scale is not tagged: it follows the population)."""
    return MachineState(float(d[I_POPULATION]), float(d[I_ENERGY_OFFSET]), float(d[I_SCALE_F]),
                        float(d[I_SCALE_D]), int(d[I_REVISION]), ENERGY_OFFSET_MODES[int(d[I_ENERGY_MODE])])


def readback_message(revision: int, applied_at: int, x: np.ndarray, y: np.ndarray) -> Float64MultiArray:
    values = np.concatenate([[float(revision), float(applied_at)], x, y])
    return float_multi_array(values, dims=[("revision+applied_at+x+y", values.size),
                                           ("correctors", len(x))])


def decode_readback(msg: Float64MultiArray, n_correctors: int | None = None):
    """-> (revision, applied_at_pulse_id, x, y)."""
    d = from_float_array(msg.data)
    m = (d.size - 2) // 2 if n_correctors is None else n_correctors
    if d.size != 2 + 2 * m or m < 0:
        raise ValueError(f"readback of {d.size} values, expected 2 + 2 * {m}")
    return int(d[0]), int(d[1]), d[2:2 + m].copy(), d[2 + m:].copy()


# ------------------------------------------------------------------- layout
def layout_document(layout: Layout, latency_pulses: int, chain_letters=("F", "D")) -> dict:
    return {
        "bpm_names": list(layout.bpm_names),
        "bpm_s": [float(v) for v in layout.bpm_s],
        "bpm_energy": [float(v) for v in layout.bpm_energy],
        "corrector_names": list(layout.corrector_names),
        "corrector_s": [float(v) for v in layout.corrector_s],
        "corrector_energy": [float(v) for v in layout.corrector_energy],
        "corrector_chain": [chain_letters[int(c)] for c in layout.corrector_chain],
        "corrector_limit": float(layout.corrector_limit),
        "nominal_bunch_population": float(layout.nominal_population),
        "bpm_resolution": float(layout.bpm_resolution),
        "latency_pulses": int(latency_pulses),
        "state_fields": list(STATE_FIELDS),
        "energy_offset_modes": list(ENERGY_OFFSET_MODES),
        "units": {"bpm_s": "m", "bpm_energy": "eV", "corrector_s": "m", "corrector_energy": "eV",
                  "corrector_limit": "rad", "nominal_bunch_population": "particles per bunch",
                  "bpm_resolution": "m", "readings": "m", "kicks": "rad"},
    }


def layout_from_document(doc: dict) -> tuple[Layout, int]:
    """-> (Layout, latency_pulses)."""
    chain = np.array([{"F": 0, "D": 1}[c] for c in doc["corrector_chain"]], dtype=np.int64)
    lay = Layout(
        bpm_names=list(doc["bpm_names"]), bpm_s=np.asarray(doc["bpm_s"], dtype=float),
        bpm_energy=np.asarray(doc["bpm_energy"], dtype=float),
        corrector_names=list(doc["corrector_names"]),
        corrector_s=np.asarray(doc["corrector_s"], dtype=float),
        corrector_energy=np.asarray(doc["corrector_energy"], dtype=float), corrector_chain=chain,
        corrector_limit=float(doc["corrector_limit"]),
        nominal_population=float(doc["nominal_bunch_population"]),
        bpm_resolution=float(doc["bpm_resolution"]))
    if list(doc.get("state_fields", STATE_FIELDS)) != list(STATE_FIELDS):
        raise ValueError(f"layout state_fields {doc.get('state_fields')} differ from {list(STATE_FIELDS)}")
    if list(doc.get("energy_offset_modes", ENERGY_OFFSET_MODES)) != list(ENERGY_OFFSET_MODES):
        raise ValueError(f"layout energy_offset_modes {doc.get('energy_offset_modes')} differ from "
                         f"{list(ENERGY_OFFSET_MODES)}")
    return lay, int(doc.get("latency_pulses", 0))


def layout_json(layout: Layout, latency_pulses: int) -> str:
    return json.dumps(layout_document(layout, latency_pulses))


# --------------------------------------------------------------------- JSON
def json_safe(obj):
    """Nested structure with numpy arrays/scalars converted; NaN/inf -> None (strict JSON)."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [json_safe(v) for v in obj.tolist()]
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    return obj


# --------------------------------------------------------------- parameters
def parameter_descriptor(name: str, default, text: str, rng: tuple | None,
                         read_only: bool = True) -> ParameterDescriptor:
    """Descriptor with a description and, for numbers, a range (read only unless told)."""
    d = ParameterDescriptor(name=name, description=text, read_only=read_only)
    if rng is not None:
        if isinstance(default, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(rng[0]), to_value=float(rng[1]), step=0.0)]
        elif isinstance(default, int) and not isinstance(default, bool):
            d.integer_range = [IntegerRange(from_value=int(rng[0]), to_value=int(rng[1]), step=1)]
    return d


def parameter_usage(node_name: str, summary: Sequence[str], table, epilog: Sequence[str] = ()) -> str:
    """--help text: usage line, summary lines, then (name, default, text, range) rows, then epilog lines."""
    lines = [f"usage: {node_name} [--help] [--ros-args -p NAME:=VALUE ... | --params-file FILE]", "",
             *summary, "", "parameters:"]
    for name, default, text, rng in table:
        r = f", range [{rng[0]}, {rng[1]}]" if rng else ""
        lines.append(f"  {name} ({type(default).__name__}, default {default!r}{r})")
        lines.append(f"      {text}")
    if epilog:
        lines += ["", *epilog]
    return "\n".join(lines)
