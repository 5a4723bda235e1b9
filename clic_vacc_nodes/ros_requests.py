"""`RequestLedger`: the requests `RosMachine` sends and the machine's answers.

The requests/confirmation part of `RosMachine`. Every request is recorded
before it is published, with `conversions.request_digest` of its content;
the machine's acknowledgement on /clic/request_ack carries the digest of
what it received (`value_digest`). An acknowledgement is ours only when it
names a value we sent on that topic and that is still unanswered (contract
guarantee 9); everything else is someone else's:

* our rejection: the wait for that request ends with `SettingError`;
* someone else's acceptance (after we connected): a foreign change of that
  setting (reported through `report_foreign`, remembered in
  `foreign_settings` so a clean-up leaves that setting alone);
* someone else's rejection: not our fault and not a change of the machine:
  counted, logged as a WARN (the first in full, then one count line per
  `FOREIGN_REJECTION_LOG_S` per topic) and reported on /diagnostics; the
  correction goes on.
"""
from __future__ import annotations

import json
import re
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from rclpy.node import Node
from std_msgs.msg import String

from clic_vacc.control import requests as rq
from clic_vacc.control.pulse_matcher import FOREIGN_CONDITION, FOREIGN_CORRECTOR
from clic_vacc_nodes import conversions as cv
from clic_vacc_nodes.log_throttle import CountingThrottle

__all__ = ["FOREIGN_REJECTION_LOG_S", "OwnSettings", "RequestLedger", "SentRequest", "SETTINGS"]

FOREIGN_REJECTION_LOG_S = 5.0
MAX_UNANSWERED = 1000  # per topic: requests whose acknowledgement never came are forgotten beyond this
KEEP_FOREIGN_REJECTIONS = 20  # the last ones, for the corrector's summary
KEEP_SENT_KICKS = 4  # recent kick arrays we set, per plane: a readback showing one of them is ours

# The machine's settings each request kind changes (names as in OwnSettings and the summary).
_CHANGES = {rq.KICKS_X: ("kicks_x",), rq.KICKS_Y: ("kicks_y",), rq.NAMED: ("kicks_x", "kicks_y"),
            rq.POPULATION: ("bunch_population",), rq.ENERGY_OFFSET: ("energy_offset",),
            rq.ENERGY_MODE: ("energy_offset_mode",), rq.QUAD_SCALING: ("quad_scaling",),
            rq.TEST_PATTERN: ("test_pattern",)}
# By request topic, from the request table (control.requests): the settings it
# changes, its message type, and what an acceptance we did not cause means.
SETTINGS = {r.topic: _CHANGES[r.kind] for r in rq.REQUESTS.values()}
_TYPES = {r.topic: cv.REQUEST_MESSAGES[r.message][0] for r in rq.REQUESTS.values()}
_KIND = {r.topic: FOREIGN_CORRECTOR if r.kind in rq.CORRECTOR_KINDS else FOREIGN_CONDITION
         for r in rq.REQUESTS.values()}


@dataclass
class SentRequest:
    """One request we published, and the machine's answer once it came."""

    topic: str  # resolved
    digest: str  # conversions.request_digest of the message
    sent_t: float = 0.0  # time.monotonic() when published
    outcome: str | None = None  # None (no answer yet), "accepted" or "rejected"
    reason: str = ""
    effective: int | None = None


def named_planes(value_text: str) -> tuple[str, ...]:
    """The planes a named setpoint's shown value (`{'QF0012/y': 1e-06, ...}`)
    touches; both if the text was cut (its names are not all shown)."""
    if value_text.endswith("..."):
        return ("kicks_x", "kicks_y")
    planes = sorted(set(re.findall(r"/([xy])'", value_text)))
    return tuple(f"kicks_{p}" for p in planes) or ("kicks_x", "kicks_y")


class RequestLedger:
    """Publishers of the request topics, the ledger, and the acknowledgements.

    :param node: the client node.
    :param cond: the lock (a Condition) shared with `RosMachine`: acknowledgements
        are handled under it and it is notified after each.
    :param report_foreign: report(kind, cause), called under the lock, for an
        acceptance not ours.
    :param warn: log one WARN line (called without the lock).
    :param diag: publish a WARN status: diag(message, **values) (without the lock).
    """

    def __init__(self, node: Node, cond: threading.Condition, report_foreign: Callable[[str, str], None],
                 warn: Callable[[str], None], diag: Callable[..., None]):
        self.node, self._cond = node, cond
        self.report_foreign, self.warn, self.diag = report_foreign, warn, diag
        self.topic = {k: node.resolve_topic_name(cv.node_topic(k)) for k in SETTINGS}
        self.key = {v: k for k, v in self.topic.items()}
        self.pub = {k: node.create_publisher(_TYPES[k], cv.node_topic(k), cv.COMMAND_QOS,
                                             event_callbacks=cv.publisher_events()) for k in SETTINGS}
        self.ack_topic = node.resolve_topic_name(cv.node_topic(cv.TOPIC_REQUEST_ACK))
        node.create_subscription(String, cv.node_topic(cv.TOPIC_REQUEST_ACK), self.on_ack, cv.ACK_QOS,
                                 event_callbacks=cv.subscription_events(node, self.ack_topic))
        self.connected = False
        self.connect_pulse = 0
        self._unanswered: dict[str, deque[SentRequest]] = {t: deque(maxlen=MAX_UNANSWERED) for t in self.key}
        self.foreign_settings: dict[str, str] = {}  # setting -> what someone else did to it
        self.last_effective = 0  # the latest effective pulse of the accepted requests (ours and others')
        self.foreign_rejections = 0
        self.foreign_rejection_log: deque[dict] = deque(maxlen=KEEP_FOREIGN_REJECTIONS)
        self._throttle = CountingThrottle("rejected requests not ours", FOREIGN_REJECTION_LOG_S)

    def connect(self, pulse: int) -> None:
        """From now on acknowledgements of requests received after `pulse` count (under the lock)."""
        self.connected, self.connect_pulse = True, pulse

    def send(self, key: str, msg) -> SentRequest:
        """Publish one request on the topic of TOPIC_* `key`, recorded first."""
        sent = SentRequest(self.topic[key], cv.request_digest(msg), time.monotonic())
        with self._cond:
            self._unanswered[sent.topic].append(sent)
        self.pub[key].publish(msg)
        return sent

    def on_ack(self, msg: String) -> None:
        """One acknowledgement (msg_docs/topics.md, /clic/request_ack)."""
        try:
            ack = json.loads(msg.data)
            topic = str(ack.get("topic", ""))
            accepted = bool(ack["accepted"])
            after = int(ack.get("received_after_pulse", -1))
            digest = ack.get("value_digest")
        except (ValueError, KeyError, TypeError, AttributeError):
            return
        if topic not in self.key:
            return  # not a request topic of this namespace
        lines, status = [], None
        with self._cond:
            mine = self._match(topic, digest)
            if mine is not None:
                mine.outcome = "accepted" if accepted else "rejected"
                mine.reason = str(ack.get("reason", ""))
                mine.effective = ack.get("effective_pulse")
                if accepted and isinstance(mine.effective, int):
                    self.last_effective = max(self.last_effective, mine.effective)
            elif self.connected and after >= self.connect_pulse:  # before our time: history
                value = str(ack.get("value", "?"))
                if accepted:
                    self._foreign_acceptance(topic, value, ack.get("effective_pulse", "?"))
                else:
                    lines, status = self._foreign_rejection(topic, value, str(ack.get("reason", "")),
                                                            str(ack.get("level", "")))
            self._cond.notify_all()
        for line in lines:
            self.warn(line)
        if status is not None:
            self.diag(*status[0], **status[1])

    def in_flight(self) -> int:
        """Our requests with no answer yet (under the lock): a request sent
        to a machine that stalled is answered when it runs again."""
        return sum(len(q) for q in self._unanswered.values())

    def _match(self, topic: str, digest) -> SentRequest | None:
        """Our oldest unanswered request on `topic` with this digest (taken off the ledger)."""
        queue = self._unanswered[topic]
        for sent in queue:
            if sent.digest == digest:
                queue.remove(sent)
                return sent
        return None

    def _foreign_acceptance(self, topic: str, value: str, effective) -> None:
        if isinstance(effective, int):
            self.last_effective = max(self.last_effective, effective)
        key = self.key[topic]
        kind = _KIND[key]
        cause = (f"a request on {topic} that we did not send ({value}) was accepted by the machine, effective "
                 f"at pulse {effective}: someone else is changing the machine ({kind})")
        for setting in (named_planes(value) if key == cv.TOPIC_SETPOINT_NAMED else SETTINGS[key]):
            self.foreign_settings.setdefault(setting, f"someone else set it ({topic}: {value})")
        self.report_foreign(kind, cause)

    def _foreign_rejection(self, topic: str, value: str, reason: str, level: str):
        """-> (log lines, diagnostics (message,), values) for someone else's rejected request."""
        self.foreign_rejections += 1
        self.foreign_rejection_log.append({"topic": topic, "reason": reason, "value": value})
        lines = self._throttle.event(topic, (
            f"a request on {topic} we did not send was rejected by the machine ({reason}; value {value}): "
            f"someone else's, the correction goes on"))
        status = None
        if lines:  # diagnostics as often as the log, with the count
            status = ((f"requests not ours rejected by the machine: {self.foreign_rejections} so far, last on "
                       f"{topic}: {reason}",), {"foreign_rejections": self.foreign_rejections, "topic": topic,
                                                "reason": reason, "ack_level": level})
        return lines, status

    def flush_log(self) -> None:
        """Write the count lines whose interval is over (called from the waits)."""
        with self._cond:
            lines = self._throttle.flush()
        for line in lines:
            self.warn(line)


def condition_values(s) -> dict:
    """The condition settings of a MachineState, by setting name (SETTINGS)."""
    return {"bunch_population": s.bunch_population, "energy_offset": s.energy_offset,
            "energy_offset_mode": s.energy_offset_mode, "quad_scaling": (s.quad_scale_f, s.quad_scale_d)}


class OwnSettings:
    """What a client found at connection and the values it set since, per
    setting: a value on the machine that is none of them (and was not just
    echoed from a request of ours) was set by someone else. Not locked:
    the caller holds its lock."""

    def __init__(self):
        self.found = None  # MachineState at connection
        self.found_kicks: tuple[np.ndarray, np.ndarray] | None = None
        self._values: dict[str, set] = {}
        self._kicks = {p: deque(maxlen=KEEP_SENT_KICKS) for p in ("x", "y")}

    def connect(self, state, kicks) -> None:
        self.found, self.found_kicks = state, (np.array(kicks[0], dtype=float), np.array(kicks[1], dtype=float))
        self._values = {k: {v} for k, v in condition_values(state).items()}
        for p, k in zip(("x", "y"), self.found_kicks):
            self._kicks[p].append(k)

    def set_kicks(self, plane: str, kicks) -> None:
        self._kicks[plane].append(np.array(kicks, dtype=float))

    def set_condition(self, state) -> None:
        for k, v in condition_values(state).items():
            self._values.setdefault(k, set()).add(v)

    def not_ours(self, state, kicks) -> dict[str, str]:
        """Settings whose value on the machine (`state`, `kicks` (x, y)) we
        neither found nor set: setting -> why."""
        out = {}
        for k, v in condition_values(state).items():
            if v not in self._values.get(k, ()):
                out[k] = f"the machine shows {v!r}, a value we neither found nor set"
        for p, k in zip(("x", "y"), kicks):
            if not any(np.array_equal(k, o) for o in self._kicks[p]) and not np.array_equal(
                    k, self.found_kicks[0 if p == "x" else 1]):
                out[f"kicks_{p}"] = "the readback shows kicks we neither found nor set"
        return out
