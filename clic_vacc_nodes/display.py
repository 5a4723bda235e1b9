"""display: a live web page of a running (or replayed) clic_vacc machine, for the control room.

    display --ros-args -p port:=8080            # then open http://127.0.0.1:8080/

Subscribes only (it publishes nothing but its node's own parameter services)
to the machine's topics (msg_docs/topics.md): the BPM readings x and y (NaN =
an invalid BPM), the corrector readback, the truth emittance along s and at
the end of the linac, the correction progress and summary, and /diagnostics.
The page shows BPM trajectories [um] with invalid BPMs marked, corrector
strengths [urad], the emittance along s and against the pulse id [nm rad],
the correction progress (window i of n, method) and the health (level and
message of every status on /diagnostics). Works the same on a log played by
`replay`, whose topics are the machine's.

Never slows the machine: the stream topics are subscribed best effort with a
queue of one sample, and the node takes messages only at its own tick
(`poll_hz`): between two ticks DDS keeps the newest sample per topic and drops
the rest, so the node handles at most a few messages per topic per tick
whatever the pulse rate. The emittance history is one point per tick,
thinned by two when full (the span of the whole run is kept).

Served with the Python standard library (http.server): the page and its
script (share/clic_vacc/display/, or the package's own display_assets/),
`/state.json` (everything, once) and `/events` (Server-Sent Events: the parts
that changed, at `update_hz`). Plots are drawn on plain canvases by the page
itself: no JavaScript library, nothing fetched from the network.
"""
from __future__ import annotations

import json
import math
import os
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Sequence

import numpy as np
import yaml

NODE_NAME = "display"
PARTS = ("meta", "layout", "bpm", "kicks", "emittance", "profile", "progress", "summary", "health")
LEVEL_NAMES = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
ASSET_TYPES = {".html": "text/html; charset=utf-8", ".js": "text/javascript; charset=utf-8",
               ".css": "text/css; charset=utf-8"}
# (name, default, text, range): the parameters, the --help table and README.
PARAMS = (
    ("port", 8080, "TCP port of the web page (0: any free port; the log says which)", (0, 65535)),
    ("host", "127.0.0.1", "address to bind (127.0.0.1: this machine only; 0.0.0.0: every interface)", None),
    ("poll_hz", 10.0, "how often the node takes the newest message of each topic [Hz]", (0.5, 100.0)),
    ("update_hz", 5.0, "how often the page gets the parts that changed [Hz]", (0.5, 50.0)),
    ("history_points", 2000, "points kept of the final emittance against the pulse id (thinned by 2 when full)",
     (10, 1000000)),
)


def _nan_to_none(values, scale: float, digits: int) -> list:
    """Floats scaled to display units and rounded (compact JSON); NaN/inf -> null."""
    a = np.asarray(values, dtype=np.float64) * scale
    out = np.round(a, digits).tolist()
    return [v if math.isfinite(v) else None for v in out]


def _json(obj) -> str:
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def asset_dir() -> Path:
    """The page's files: installed share/clic_vacc/display, else the source tree's."""
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
        try:
            d = Path(get_package_share_directory("clic_vacc")) / "display"
            if (d / "index.html").is_file():
                return d
        except PackageNotFoundError:
            pass
    except ImportError:
        pass
    return Path(__file__).resolve().parent.parent / "display"


class DisplayState:
    """The machine as the page shows it: the newest value of every part (no ROS here).

    Every ``on_*`` method takes decoded message content; ``parts()`` gives
    each part's (version, JSON text), re-encoded only when the part changed.
    Units on the page: positions in um, kicks in urad, emittances in nm rad,
    s in m.
    """

    def __init__(self, history_points: int = 2000):
        self.history_points = int(history_points)
        self._lock = threading.Lock()
        self._data: dict[str, object] = {p: None for p in PARTS}
        self._version = {p: 0 for p in PARTS}
        self._encoded: dict[str, tuple[int, str]] = {}
        self._history: list[tuple[int, float, float]] = []  # (pulse_id, eps_x, eps_y) [m rad]
        self._health: dict[str, dict] = {}
        self._bpm: dict[str, dict] = {}
        self.machine = ""
        self.messages = 0

    def _set(self, part: str, value) -> None:
        with self._lock:
            self._data[part] = value
            self._version[part] += 1
            self.messages += 1

    def on_machine_config(self, text: str) -> None:
        try:
            self.machine = str((yaml.safe_load(text) or {}).get("machine", ""))
        except yaml.YAMLError:
            self.machine = "?"

    def on_layout(self, doc: dict) -> None:
        self._set("layout", {
            "bpm_names": list(doc["bpm_names"]), "bpm_s": [round(float(s), 4) for s in doc["bpm_s"]],
            "corrector_names": list(doc["corrector_names"]),
            "corrector_s": [round(float(s), 4) for s in doc["corrector_s"]],
            "corrector_limit_urad": float(doc["corrector_limit"]) * 1e6,
            "bpm_resolution_um": float(doc["bpm_resolution"]) * 1e6,
            "latency_pulses": int(doc.get("latency_pulses", 0)), "machine": self.machine})

    def on_bpm(self, plane: str, values: np.ndarray, received: float) -> None:
        """values: a BPM message's data (state + readings [m], msg_docs/topics.md)."""
        from clic_vacc_nodes import conversions as cv

        readings = values[cv.N_STATE:]
        plane_data = {
            "pulse_id": int(values[cv.I_PULSE_ID]), "received": received,
            "readings_um": _nan_to_none(readings, 1e6, 3),
            "n_invalid": int(np.count_nonzero(~np.isfinite(readings))),
            "rms_um": float(np.sqrt(np.nanmean(readings ** 2)) * 1e6) if np.isfinite(readings).any() else None,
            "state": {"bunch_population": float(values[cv.I_POPULATION]),
                      "energy_offset": float(values[cv.I_ENERGY_OFFSET]),
                      "energy_offset_mode": cv.ENERGY_OFFSET_MODES[int(values[cv.I_ENERGY_MODE])]
                      if 0 <= int(values[cv.I_ENERGY_MODE]) < len(cv.ENERGY_OFFSET_MODES) else "?",
                      "quad_scale_f": float(values[cv.I_SCALE_F]), "quad_scale_d": float(values[cv.I_SCALE_D]),
                      "corrector_revision": int(values[cv.I_REVISION])}}
        with self._lock:
            previous = self._bpm.get(plane)
            if previous is not None and plane_data["pulse_id"] < previous["pulse_id"]:
                # pulse ids went back: a new run (a restart, a replay); the old run's correction is over
                self._bpm.clear()
                for part in ("progress", "summary"):
                    self._data[part] = None
                    self._version[part] += 1
            self._bpm[plane] = plane_data
            bpm = dict(self._bpm)
        self._set("bpm", bpm)

    def on_readback(self, revision: int, applied_at: int, x: np.ndarray, y: np.ndarray) -> None:
        self._set("kicks", {"revision": int(revision), "applied_at_pulse_id": int(applied_at),
                            "x_urad": _nan_to_none(x, 1e6, 4), "y_urad": _nan_to_none(y, 1e6, 4)})

    def on_emittance(self, pulse_id: int, eps_x: float, eps_y: float) -> None:
        """Final normalised emittance [m rad] of one pulse: one history point."""
        with self._lock:
            if self._history and pulse_id < self._history[-1][0]:
                self._history.clear()  # pulse ids went back: a new run (restart, replay --loop)
            self._history.append((int(pulse_id), float(eps_x), float(eps_y)))
            if len(self._history) > self.history_points:
                # every second point, the newest kept: the whole run at half the density
                self._history = self._history[::-1][::2][::-1]
            hist = list(self._history)
        self._set("emittance", {
            "pulse_id": [h[0] for h in hist], "eps_x_nm": _nan_to_none([h[1] for h in hist], 1e9, 4),
            "eps_y_nm": _nan_to_none([h[2] for h in hist], 1e9, 4)})

    def on_profile(self, values: np.ndarray) -> None:
        """[pulse_id, eps_y at BPM 0..n-1, eps_x at BPM 0..n-1] [m rad]."""
        n = (values.size - 1) // 2
        self._set("profile", {"pulse_id": int(values[0]), "eps_y_nm": _nan_to_none(values[1:1 + n], 1e9, 4),
                              "eps_x_nm": _nan_to_none(values[1 + n:1 + 2 * n], 1e9, 4)})

    def on_progress(self, doc: dict) -> None:
        keep = ("window", "n_windows", "iteration", "pass_index", "method", "corrector_names",
                "residual_before", "residual_after", "pulses_used", "pulses_elapsed", "elapsed_s")
        self._set("progress", {k: doc.get(k) for k in keep} | {"received": time.time()})

    def on_summary(self, doc: dict) -> None:
        keep = ("status", "error", "cause", "method", "n_windows", "pulses_used", "pulses_elapsed", "elapsed_s")
        self._set("summary", {k: doc.get(k) for k in keep})

    def on_diagnostics(self, statuses: Sequence[tuple[str, int, str]], received: float) -> None:
        """(name, level, message) of each status of one DiagnosticArray: the newest per name."""
        with self._lock:
            for name, level, message in statuses:
                self._health[name] = {"name": name, "level": LEVEL_NAMES.get(int(level), str(level)),
                                      "message": message, "received": received}
            health = sorted(self._health.values(), key=lambda h: h["name"])
        self._set("health", health)

    def parts(self, now: float | None = None) -> dict[str, tuple[int, str]]:
        """part -> (version, JSON); 'meta' (server time, message count) changes every call."""
        now = time.time() if now is None else now
        with self._lock:
            self._data["meta"] = {"server_time": now, "machine": self.machine, "messages": self.messages}
            self._version["meta"] += 1
            for p in PARTS:
                v = self._version[p]
                if self._encoded.get(p, (-1, ""))[0] != v:
                    self._encoded[p] = (v, _json(self._data[p]))
            return dict(self._encoded)


def event_text(parts: dict[str, tuple[int, str]], sent: dict[str, int]) -> str:
    """One Server-Sent Event with the parts whose version differs from `sent` (updated in place)."""
    fresh = [(p, text) for p, (v, text) in parts.items() if sent.get(p) != v]
    for p, _ in fresh:
        sent[p] = parts[p][0]
    return "data: {" + ",".join(f'"{p}":{text}' for p, text in fresh) + "}\n\n"


class DisplayServer(ThreadingHTTPServer):
    """The page, /state.json and /events (Server-Sent Events) from a DisplayState."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, address: tuple[str, int], state: DisplayState, update_hz: float, assets: Path):
        self.state, self.period_s, self.assets = state, 1.0 / float(update_hz), Path(assets)
        self.closing = threading.Event()
        self.clients = 0
        super().__init__(address, _Handler)

    def url(self) -> str:
        host, port = self.server_address[:2]
        return f"http://{host}:{port}/"


class _Handler(BaseHTTPRequestHandler):
    server: DisplayServer
    protocol_version = "HTTP/1.1"

    def log_message(self, format, *args):  # noqa: A002 - http.server's name
        pass  # one line per request would flood the node's log at update_hz

    def _send(self, status: int, body: bytes, ctype: str) -> None:
        self.send_response(status)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        self.wfile.write(body)

    def do_GET(self):  # noqa: N802 - http.server's name
        path = self.path.split("?", 1)[0]
        if path == "/events":
            return self._events()
        if path == "/state.json":
            parts = self.server.state.parts()
            return self._send(HTTPStatus.OK, event_text(parts, {})[len("data: "):].strip().encode(),
                              "application/json")
        name = "index.html" if path == "/" else path.lstrip("/")
        f = self.server.assets / name
        if "/" in name or f.suffix not in ASSET_TYPES or not f.is_file():
            return self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
        self._send(HTTPStatus.OK, f.read_bytes(), ASSET_TYPES[f.suffix])

    def _events(self):
        srv = self.server
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", "text/event-stream")
        self.send_header("Cache-Control", "no-store")
        self.end_headers()
        sent: dict[str, int] = {}
        srv.clients += 1
        try:
            while not srv.closing.is_set():
                self.wfile.write(event_text(srv.state.parts(), sent).encode())
                self.wfile.flush()
                srv.closing.wait(srv.period_s)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the page was closed or reloaded
        finally:
            srv.clients -= 1
        self.close_connection = True


def parameter_table():
    return PARAMS


def usage() -> str:
    from clic_vacc_nodes import conversions as cv

    return cv.parameter_usage(
        NODE_NAME, ["Live web page of a running or replayed clic_vacc machine (subscribes only):",
                    "BPM trajectories, correctors, emittance, correction progress, /diagnostics.",
                    "Open http://<host>:<port>/ in a browser; topics in msg_docs/topics.md."],
        parameter_table())


def make_node(state_holder: dict):
    """The rclpy node (imported here so the module loads without ROS for --help)."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.node import Node
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray, String

    from clic_vacc_nodes import conversions as cv

    # Newest sample only: what arrives between two ticks replaces the one before.
    latest_only = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1, reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)

    class DisplayNode(Node):
        def __init__(self):
            super().__init__(NODE_NAME)
            self.params = {}
            for name, default, text, rng in PARAMS:
                self.declare_parameter(name, default, cv.parameter_descriptor(name, default, text, rng))
                self.params[name] = self.get_parameter(name).value
            self.state = DisplayState(self.params["history_points"])
            self.callbacks = 0
            st = self.state

            def sub(topic, msg_type, qos, fn):
                def cb(msg):
                    self.callbacks += 1
                    try:
                        fn(msg)
                    except (ValueError, KeyError, TypeError, IndexError) as exc:
                        self.get_logger().warn(f"{topic}: unreadable message ({type(exc).__name__}: {exc})",
                                               throttle_duration_sec=10.0)
                self.create_subscription(msg_type, cv.node_topic(topic), cb, qos)

            arr = cv.from_float_array
            sub(cv.TOPIC_MACHINE_CONFIG, String, cv.LATCHED_QOS, lambda m: st.on_machine_config(m.data))
            sub(cv.TOPIC_LAYOUT, String, cv.LATCHED_QOS, lambda m: st.on_layout(json.loads(m.data)))
            sub(cv.TOPIC_BPM_X, Float64MultiArray, latest_only, lambda m: st.on_bpm("x", arr(m.data), time.time()))
            sub(cv.TOPIC_BPM_Y, Float64MultiArray, latest_only, lambda m: st.on_bpm("y", arr(m.data), time.time()))
            sub(cv.TOPIC_READBACK, Float64MultiArray, cv.LATCHED_QOS,
                lambda m: st.on_readback(*cv.decode_readback(m)))
            sub(cv.TOPIC_TRUTH_EMITTANCE, Float64MultiArray, latest_only,
                lambda m: st.on_emittance(int(m.data[0]), m.data[1], m.data[2]))
            sub(cv.TOPIC_TRUTH_PROFILE, Float64MultiArray, latest_only, lambda m: st.on_profile(arr(m.data)))
            sub(cv.TOPIC_PROGRESS, String, cv.COMMAND_QOS, lambda m: st.on_progress(json.loads(m.data)))
            sub(cv.TOPIC_SUMMARY, String, cv.LATCHED_QOS, lambda m: st.on_summary(json.loads(m.data)))
            sub(cv.TOPIC_DIAGNOSTICS, DiagnosticArray, cv.reliable_volatile_qos(20),
                lambda m: st.on_diagnostics([(s.name, int.from_bytes(s.level, "little") if isinstance(s.level, bytes)
                                              else int(s.level), s.message) for s in m.status], time.time()))

    state_holder["node"] = node = DisplayNode()
    return node


def main(argv: Sequence[str] | None = None) -> int:
    from clic_vacc_nodes.node_main import NodeExit, run_main, split_args

    argv = list(sys.argv if argv is None else argv)
    rc = split_args(NODE_NAME, argv, usage)
    if rc is not None:
        return rc

    def body(session) -> int:
        import rclpy

        holder: dict = {}
        node = session.add(make_node(holder))
        p = node.params
        assets = asset_dir()
        try:
            server = DisplayServer((p["host"], int(p["port"])), node.state, p["update_hz"], assets)
        except OSError as exc:
            raise NodeExit(f"cannot serve on {p['host']}:{p['port']}: {exc.strerror or exc}") from exc
        thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.2}, daemon=True)
        thread.start()

        def close():
            server.closing.set()
            server.shutdown()
            server.server_close()

        session.on_close(close)
        node.get_logger().info(f"serving {server.url()} (page files in {assets}; "
                               f"namespace {node.get_namespace()})")
        print(f"display: serving {server.url()}", flush=True)
        period = 1.0 / p["poll_hz"]
        next_tick = time.monotonic()
        while rclpy.ok():
            # Take what is queued (one sample per stream topic), then sleep to the next tick.
            for _ in range(100):
                before = node.callbacks
                try:
                    session.executor.spin_once(timeout_sec=0)
                except Exception:  # noqa: BLE001
                    if rclpy.ok():
                        raise
                    return 0  # a signal shut the context down mid-spin: the clean stop
                if node.callbacks == before:
                    break
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay < 0:
                next_tick, delay = time.monotonic(), 0.0
            while delay > 0 and rclpy.ok():
                time.sleep(min(delay, 0.1))
                delay = next_tick - time.monotonic()
        return 0

    return run_main(NODE_NAME, argv, body, exit_if_threads_left=True)


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
