"""`MachineFeed`: what `RosMachine` receives from the machine.

The acquisition part of `RosMachine`: the latched layout and design
configuration, the corrector readback and the BPM streams, decoded and fed
to a `clic_vacc.control.PulseMatcher` (which pairs x and y by pulse id and
checks the state tags), under the lock shared with `RosMachine`; plus the
counts a run reports (missed pulses, pulses elapsed) and the time of the
last message (a silent machine is lost).
"""
from __future__ import annotations

import json
import threading
import time

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray, String

from clic_vacc.control.pulse_matcher import PulseMatcher
from clic_vacc_nodes import conversions as cv

__all__ = ["MAX_BUFFERED_PULSES", "MachineFeed"]

MAX_BUFFERED_PULSES = 512  # per plane; older unused pulses are dropped
_OTHER_PLANE = {"x": "y", "y": "x"}


class MachineFeed:
    """Subscriptions to the machine's topics, feeding `matcher` under `cond`."""

    def __init__(self, node: Node, cond: threading.Condition):
        self._cond = cond
        self.matcher = PulseMatcher(max_buffered=MAX_BUFFERED_PULSES)
        self.layout_doc: dict | None = None
        self.config_text: str | None = None
        self.last_msg_t = time.monotonic()
        self.topics = {k: node.resolve_topic_name(cv.node_topic(k)) for k in (
            cv.TOPIC_LAYOUT, cv.TOPIC_MACHINE_CONFIG, cv.TOPIC_READBACK, cv.TOPIC_BPM_X, cv.TOPIC_BPM_Y)}

        def sub(msg_type, key, callback, qos):
            node.create_subscription(msg_type, cv.node_topic(key), callback, qos,
                                     event_callbacks=cv.subscription_events(node, self.topics[key]))

        sub(String, cv.TOPIC_LAYOUT, self._on_layout, cv.LATCHED_QOS)
        sub(String, cv.TOPIC_MACHINE_CONFIG, self._on_config, cv.LATCHED_QOS)
        sub(Float64MultiArray, cv.TOPIC_READBACK, self._on_readback, cv.LATCHED_QOS)
        sub(Float64MultiArray, cv.TOPIC_BPM_X, lambda m: self._on_bpm(m, "x"), cv.STREAM_SUB_QOS)
        sub(Float64MultiArray, cv.TOPIC_BPM_Y, lambda m: self._on_bpm(m, "y"), cv.STREAM_SUB_QOS)

    # ---------------------------------------------------------- callbacks
    def _on_layout(self, msg: String):
        doc = json.loads(msg.data)
        with self._cond:
            self.layout_doc = doc
            self._cond.notify_all()

    def _on_config(self, msg: String):
        with self._cond:
            self.config_text = msg.data
            self._cond.notify_all()

    def _on_readback(self, msg: Float64MultiArray):
        rb = cv.decode_readback(msg)
        with self._cond:
            self.matcher.add_readback(*rb)
            self.last_msg_t = time.monotonic()
            self._cond.notify_all()

    def _on_bpm(self, msg: Float64MultiArray, plane: str):
        f = cv.decode_bpm(msg)
        m = self.matcher
        with self._cond:
            m.add_frame(plane, f)
            self.last_msg_t = time.monotonic()
            # A pulse is read as a pair of planes: a wait woken by the first plane alone
            # finds nothing to take and only delays the second one (a thread switch per
            # pulse); it is woken once both are here, or by a foreign change (and a lost
            # plane is found by its 0.1 s poll).
            if m.foreign is not None or f.pulse_id in m.frames[_OTHER_PLANE[plane]]:
                self._cond.notify_all()

    # ------------------------------------------------------------ queries (under the lock)
    def complete(self) -> bool:
        """Layout, configuration, a readback and a pulse, the readback of the
        revision the newest pulse carries: the machine's state is known."""
        m = self.matcher
        if self.layout_doc is None or self.config_text is None or m.readback is None or not m.newest:
            return False
        s = m.latest_state()
        return s is not None and m.readback[0] == s.corrector_revision

    def missed(self) -> tuple[int, float]:
        """(pulses never received on the worse plane, as a fraction of those published)."""
        m = self.matcher
        plane = max(m.missed, key=m.missed.get)
        worst = m.missed[plane]
        total = worst + m.received[plane]
        return worst, (worst / total if total else 0.0)

    def pulses_elapsed(self) -> int:
        m = self.matcher
        return max(0, m.newest - (m.first_seen or m.newest))
