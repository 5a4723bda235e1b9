"""Benchmark: the pulse rate linac_sim holds with a recorder, a corrector and an extra subscriber.

CLIC pulses at 50 Hz. This starts, as separate processes resolved like
`ros2 run` (bench/dw_ros.py `command`) on a leased private ROS domain
(clic_vacc_nodes.node_processes): `linac_sim` (machine A, seed 1 by
default: the uncorrected, misaligned machine, which loses beam), `recorder
--all` (every topic to MCAP) and, later, `dw_corrector`; the bench's own
node is the extra subscriber (it subscribes to /clic/bpm/x and /y and
decodes every message, as a display would) and changes `rate_hz` at run
time through the parameter service (what `ros2 param set` does). Rates
come from the machine's own 1 s status on /diagnostics (pulse_id,
missed_pulses).

1. uncorrected, free running (rate_hz 0, no corrector): pulses per second;
2. one DW pass from the uncorrected machine at bench/dw_ros.py's rate
   (250 Hz): time, pulses used (and the beam time they would take at
   50 Hz); the machine is then corrected, and free running is measured
   again (no corrector);
3. with dw_corrector correcting over and over (passes 1000, so the kicks
   change every few pulses), the highest rate held for --window-s (60 s;
   less with --window-s for a quick look): 50 Hz first, then doubling
   until a rate is missed, then --bisect steps between the last held and
   the first missed rate. Held: pulses >= 99 % of rate x window and missed
   slots <= 1 %. Then free running with the corrector, for the record.

    python bench/rate.py [--machine A] [--seed 1] [--window-s 60] [--free-s 10]

Last line: ``sustained_hz: <highest rate held>``.
"""
from __future__ import annotations

import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from dw_ros import RATE_HZ as DW_RATE_HZ, command, machine_arguments  # noqa: E402
from soak import Processes, Watcher  # noqa: E402
from clic_vacc_nodes.node_processes import private_domain, stop_process  # noqa: E402


class Bench(Watcher):
    """The bench's node (soak.Watcher: machine status, correction summary) plus
    the extra BPM subscriber and the parameter client."""

    def __init__(self, domain_id: int):
        from std_msgs.msg import Float64MultiArray

        from clic_vacc_nodes import conversions as cv

        self.cv = cv
        self.received = {"x": 0, "y": 0}
        self.last_id = {"x": 0, "y": 0}
        super().__init__(domain_id, node_name="rate_bench")
        for plane, topic in (("x", cv.TOPIC_BPM_X), ("y", cv.TOPIC_BPM_Y)):
            self.node.create_subscription(Float64MultiArray, topic, lambda m, p=plane: self._on_bpm(m, p),
                                          cv.STREAM_SUB_QOS)

    def _on_bpm(self, msg, plane):
        f = self.cv.decode_bpm(msg)  # what any consumer does with a reading
        with self.cond:
            self.received[plane] += 1
            self.last_id[plane] = f.pulse_id

    def set_rate(self, rate_hz: float) -> None:
        from rclpy.parameter import Parameter
        from rclpy.parameter_client import AsyncParameterClient

        client = AsyncParameterClient(self.node, "linac_sim")
        if not client.wait_for_services(10.0):
            raise RuntimeError("linac_sim parameter service not found")
        fut = client.set_parameters([Parameter("rate_hz", value=float(rate_hz))])
        deadline = time.monotonic() + 10
        while not fut.done() and time.monotonic() < deadline:
            time.sleep(0.01)
        res = fut.result().results[0] if fut.done() else None
        if res is None or not res.successful:
            raise RuntimeError(f"rate_hz {rate_hz} refused: {res}")

    def fresh_status(self, after: float, timeout: float = 5.0) -> dict:
        """The first machine status received after monotonic time `after`, with its receipt time."""
        if not self.wait(lambda: self.status_t > after, timeout):
            raise RuntimeError("no machine status")
        with self.cond:
            return dict(self.status, _t=self.status_t, _rx=dict(self.received))

    def measure(self, seconds: float) -> dict:
        """Pulses, missed slots and the extra subscriber's messages over about `seconds` (status to status)."""
        a = self.fresh_status(time.monotonic())
        time.sleep(max(0.0, seconds - 1.0))
        b = self.fresh_status(a["_t"] + seconds - 0.5)
        dt = b["_t"] - a["_t"]
        pulses = int(b["pulse_id"]) - int(a["pulse_id"])
        rx = sum(b["_rx"].values()) - sum(a["_rx"].values())
        return dict(seconds=dt, pulses=pulses, rate=pulses / dt, missed=int(b["missed_pulses"]) - int(a["missed_pulses"]),
                    subscriber_fraction=rx / max(2 * pulses, 1))


def held(m: dict, rate: float) -> bool:
    return m["pulses"] >= 0.99 * rate * m["seconds"] and m["missed"] <= 0.01 * rate * m["seconds"]


def fmt(m: dict) -> str:
    return (f"{m['rate']:.1f} Hz ({m['pulses']} pulses in {m['seconds']:.1f} s, {m['missed']} slots missed, "
            f"extra subscriber got {100 * m['subscriber_fraction']:.1f} % of the BPM messages)")


def main() -> int:
    ap = machine_arguments(__doc__)
    ap.add_argument("--window-s", type=float, default=60.0, help="how long a rate must hold (default 60)")
    ap.add_argument("--free-s", type=float, default=10.0, help="free-running measurements (default 10)")
    ap.add_argument("--bisect", type=int, default=2, help="bisection steps after the first missed rate")
    ap.add_argument("--max-hz", type=float, default=3200.0, help="stop doubling here")
    ap.add_argument("--out", default=str(REPO / "out" / "bench" / "rate"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="run_", dir=args.out))
    load = os.getloadavg()
    print(f"2 cores shared with whatever else runs (load average {load[0]:.1f} at the start); logs in {workdir}",
          flush=True)

    with private_domain() as env:
        env["PYTHONUNBUFFERED"] = "1"
        env["ROS_LOG_DIR"] = str(workdir / "ros_log")
        started = Processes(workdir, env)
        procs, logs, start = started.procs, started.logs, started.start

        def alive():
            dead = {n: p.returncode for n, p in procs.items() if p.poll() is not None and n != "dw_pass"}
            if dead:
                raise RuntimeError(f"exited early: {dead}; see {workdir}")

        bench = Bench(int(env["ROS_DOMAIN_ID"]))
        rates: list[tuple[float, dict, bool]] = []
        try:
            start("recorder", command("recorder", {}, ["--all", "--log-dir", str(workdir), "--prefix", "rate"]))
            start("linac_sim", command("linac_sim", dict(machine=args.machine, seed=args.seed, rate_hz=50.0)))
            if not bench.wait(lambda: bench.status, 300):
                raise RuntimeError(f"linac_sim never reported its status; see {workdir / 'linac_sim.log'}")
            time.sleep(3.0)  # the recorder has found every topic
            m50 = bench.measure(min(args.free_s, args.window_s))
            print(f"uncorrected at rate_hz 50: {fmt(m50)}", flush=True)
            bench.set_rate(0.0)
            free_unc = bench.measure(args.free_s)
            print(f"uncorrected, free running: {fmt(free_unc)}", flush=True)

            bench.set_rate(DW_RATE_HZ)
            t0 = time.monotonic()
            start("dw_pass", command("dw_corrector", dict(passes=1, timeout_s=60.0, linger_s=1.0)))
            rc = procs["dw_pass"].wait(3600)
            dw_s = time.monotonic() - t0
            bench.wait(lambda: bench.summary is not None, 10)
            s = bench.summary or {}
            bench.set_rate(0.0)
            print(f"DW pass (rate_hz {DW_RATE_HZ:g}, recorder and extra subscriber on): exit {rc}, {s.get('elapsed_s', 0):.1f} s "
                  f"({dw_s:.1f} s with start-up), {s.get('pulses_used')} pulses used "
                  f"(= {s.get('pulses_used', 0) / 50:.1f} s of beam time at 50 Hz), "
                  f"{s.get('pulses_elapsed')} machine pulses elapsed", flush=True)
            alive()
            free_cor = bench.measure(args.free_s)
            print(f"corrected, free running: {fmt(free_cor)}", flush=True)

            bench.set_rate(50.0)
            start("dw_corrector", command("dw_corrector", dict(passes=1000, timeout_s=60.0, linger_s=1.0)))
            time.sleep(5.0)  # connected and correcting
            lo, hi = 0.0, None
            rate = 50.0
            while True:
                alive()
                bench.set_rate(rate)
                time.sleep(2.0)
                m = bench.measure(args.window_s)
                ok = held(m, rate)
                rates.append((rate, m, ok))
                print(f"rate_hz {rate:g} with dw_corrector correcting: {fmt(m)}: {'held' if ok else 'MISSED'}",
                      flush=True)
                if ok:
                    lo = rate
                else:
                    hi = rate
                if hi is None:
                    if rate * 2 > args.max_hz:
                        break
                    rate *= 2
                else:
                    if not args.bisect or (lo and hi - lo <= max(5.0, 0.05 * lo)) or len(
                            [r for r in rates if r[0] > 0]) > 100:
                        break
                    args.bisect -= 1
                    rate = round((lo + hi) / 2) if lo else hi / 2
                    if rate < 1:
                        break
            alive()
            bench.set_rate(0.0)
            free_dw = bench.measure(args.free_s)
            print(f"free running with dw_corrector correcting: {fmt(free_dw)}", flush=True)
        finally:
            for name in ("dw_corrector", "dw_pass", "linac_sim", "recorder"):
                if name in procs:
                    stop_process(procs[name], 20.0)
            for fh in logs.values():
                fh.close()
            bench.close()
    print(f"free_running_uncorrected_hz: {free_unc['rate']:.0f}")
    print(f"free_running_corrected_hz: {free_cor['rate']:.0f}")
    print(f"free_running_correcting_hz: {free_dw['rate']:.0f}")
    best = max((r for r, _, ok in rates if ok), default=0.0)
    print(f"sustained_hz: {best:g}")
    return 0 if best >= 50 else 1


if __name__ == "__main__":
    sys.exit(main())
