"""Benchmark: full-linac DW correction through ROS vs the same run offline.

Machine A (3.2 km, 9 -> 250 GeV), measured responses, the default
CorrectionSettings (seed DW set-up). Offline: InProcessMachine +
run_correction in this process. ROS: linac_sim and dw_corrector as separate
processes (resolved like `ros2 run` from the colcon install when it is
built, else `python -m`), on a private ROS domain (leased like the tests'
domains, clic_vacc_nodes.node_processes, unless ROS_DOMAIN_ID is set), the machine at
--rate (rate_hz; 0 = free running) with --pulse-on-request (linac_sim's
pulse_on_request, default on: a request is served by pulses at once). Also
printed: pulses elapsed per pulse used and the CPU seconds of each side. Times are of the correction itself
(machine start-up and the first tracking excluded on both sides); the ROS
figure is dw_corrector's own elapsed_s from its summary. Beside them: the
beam time the same correction takes on the real machine at CLIC's 50 Hz
(pulses used / 50 s).

    python bench/dw_ros.py [--machine A] [--seed 1] [--latency 0] [--pulses 1] [--rate 250] [--pulse-on-request 1]
                           [--floor 1]

With --floor 1 (default) it also times the offline run with every pulse read
at every BPM, as linac_sim's pulses are (offline DW reads each pulse only up
to the BPM the correction needs): the physics alone of the ROS run.

Last lines: ``dw_offline_s:``, ``dw_ros_s:`` and ``dw_ros_ratio: <ROS / offline>``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))


# The machine's rate for the ROS run. Free running floods the corrector with
# pulses it does not need (every one is decoded; at ~450 Hz on the full
# linac it fell behind and missed a third of them, 6x slower than offline).
# At a fixed rate without pulse_on_request a request waits for the next
# slots (250 Hz: 3.4 to 4.2 pulses elapsed per pulse used). With
# pulse_on_request (the default here) a request is served by a pulse at
# once, and the grid is CLIC's 50 Hz: its own pulses (when the corrector
# acquires without a request before, or computes for longer than 20 ms) are
# few, each one the two processes' CPU on two shared cores.
RATE_HZ = 50.0


def keeper(got: dict, cond: threading.Condition):
    """keep(key): a subscription callback that stores the newest message as got[key] and
    notifies `cond` (the benches wait on it for their conditions)."""
    def keep(key):
        def cb(msg):
            with cond:
                got[key] = msg
                cond.notify_all()
        return cb
    return keep


def command(exe: str, params: dict, args=()) -> list[str]:
    """`ros2 run clic_vacc <exe> [args] --ros-args -p ...` (test/ros_helpers.py), or
    `python -m clic_vacc_nodes.<exe>` if the colcon install is not built."""
    sys.path.insert(0, str(REPO / "test"))
    from ros_helpers import Ros2RunError, ros2_run_path

    try:
        cmd = [str(ros2_run_path(exe))]
    except Ros2RunError:
        cmd = [sys.executable, "-m", f"clic_vacc_nodes.{exe}"]
    return cmd + list(args) + (["--ros-args"] + [a for k, v in params.items() for a in ("-p", f"{k}:={v}")]
                               if params else [])


def offline(args):
    from clic_vacc.correction.loop import run_correction
    from clic_vacc.correction.settings import CorrectionSettings
    from clic_vacc.control.in_process import InProcessMachine
    from clic_vacc.engine.machine import Machine

    m = Machine(args.machine, seed=args.seed)
    e0 = m.initial_emittance()[1]
    unc = m.pulse().truth.emittance_y  # also builds the linear model / compiles
    t0, c0 = time.perf_counter(), time.process_time()
    res = run_correction(InProcessMachine(m, latency=args.latency), CorrectionSettings(pulses=args.pulses))
    dt = time.perf_counter() - t0
    offline.cpu_s = time.process_time() - c0
    return dt, res, e0, unc, m.pulse().truth.emittance_y


def offline_full_length(args) -> float:
    """Seconds of the same offline correction with every pulse read at every
    BPM, as linac_sim pulses (the correction's `upto_bpm` ignored): the
    physics floor of the ROS run, without any message."""
    from clic_vacc.correction.loop import run_correction
    from clic_vacc.correction.settings import CorrectionSettings
    from clic_vacc.control.in_process import InProcessMachine
    from clic_vacc.engine.machine import Machine

    class FullLength(InProcessMachine):
        def acquire(self, n_pulses, upto_bpm=None):
            return super().acquire(n_pulses, None)

    m = Machine(args.machine, seed=args.seed)
    m.pulse()
    t0 = time.perf_counter()
    run_correction(FullLength(m, latency=args.latency), CorrectionSettings(pulses=args.pulses))
    return time.perf_counter() - t0


def truth_for(args, kx, ky) -> float:
    from clic_vacc.engine.machine import Machine

    m = Machine(args.machine, seed=args.seed)
    m.set_corrector_kicks(x=kx, y=ky)
    return m.pulse().truth.emittance_y


def ros(args, workdir: Path):
    from clic_vacc_nodes.node_processes import private_domain

    with private_domain() as env:
        return _ros(args, workdir, env)


def _ros(args, workdir: Path, env: dict):
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions
    from std_msgs.msg import Float64MultiArray, String

    from clic_vacc_nodes import conversions as cv

    env["PYTHONUNBUFFERED"] = "1"  # the discovery range and RMW: private_domain (run_env)
    env["ROS_LOG_DIR"] = str(workdir / "ros_log")
    ctx = Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]), signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("dw_ros_bench", context=ctx)
    got = {}
    cond = threading.Condition()

    keep = keeper(got, cond)
    node.create_subscription(String, cv.TOPIC_SUMMARY, keep("summary"), cv.LATCHED_QOS)
    bpm_sub = node.create_subscription(Float64MultiArray, cv.TOPIC_BPM_Y, keep("bpm"), cv.STREAM_SUB_QOS)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spin = threading.Thread(target=lambda: _spin(ex), daemon=True)
    spin.start()
    sim_log = open(workdir / "linac_sim.log", "w")
    sim = subprocess.Popen(command("linac_sim", dict(machine=args.machine, seed=args.seed, rate_hz=float(args.rate),
                                                      latency_pulses=args.latency,
                                                      pulse_on_request=bool(args.pulse_on_request))),
                           env=env, cwd=workdir, stdout=sim_log, stderr=subprocess.STDOUT)
    dw = None
    cpu = {}
    cpu0 = _children_cpu()
    try:
        with cond:
            if not cond.wait_for(lambda: "bpm" in got, timeout=300):
                raise RuntimeError(f"linac_sim never pulsed; see {workdir / 'linac_sim.log'}")
        # one pulse was all it was for: decoding every pulse here would take CPU from the two nodes
        ex.create_task(lambda: node.destroy_subscription(bpm_sub))
        t0 = time.perf_counter()
        with open(workdir / "dw_corrector.log", "w") as dw_log:
            dw = subprocess.Popen(command("dw_corrector", dict(pulses=args.pulses, linger_s=1.0, timeout_s=60.0)),
                                  env=env, cwd=workdir, stdout=dw_log, stderr=subprocess.STDOUT)
            rc = dw.wait(args.timeout)
        wall = time.perf_counter() - t0
        cpu["dw_corrector"] = _children_cpu() - cpu0  # the only child that ended so far
        if rc != 0:
            raise RuntimeError(f"dw_corrector exit {rc}; see {workdir / 'dw_corrector.log'}")
        with cond:
            cond.wait_for(lambda: "summary" in got, timeout=10)
        summary = json.loads(got["summary"].data)
    finally:
        from clic_vacc_nodes.node_processes import stop_process

        for p in (dw, sim):
            if p is not None:
                stop_process(p, 20.0)
        if "dw_corrector" in cpu:
            cpu["linac_sim"] = _children_cpu() - cpu0 - cpu["dw_corrector"]  # its whole life, start-up included
        sim_log.close()
        ex.shutdown(timeout_sec=1.0)
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    return summary, wall, cpu


def _children_cpu() -> float:
    """User + system CPU seconds of the ended child processes."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def machine_arguments(doc: str) -> argparse.ArgumentParser:
    """A bench's parser with --machine (default A) and --seed (default 1)."""
    ap = argparse.ArgumentParser(description=doc.split("\n")[0])
    ap.add_argument("--machine", default="A")
    ap.add_argument("--seed", type=int, default=1)
    return ap


def _spin(ex):
    try:
        ex.spin()
    except Exception:  # noqa: BLE001
        pass


def main() -> int:
    ap = machine_arguments(__doc__)
    ap.add_argument("--latency", type=int, default=0, help="latency_pulses of the machine")
    ap.add_argument("--pulses", type=int, default=1, help="pulses per reading")
    ap.add_argument("--rate", type=float, default=RATE_HZ,
                    help=f"rate_hz of the machine (default {RATE_HZ:g}; 0 = free running)")
    ap.add_argument("--pulse-on-request", type=int, choices=(0, 1), default=1,
                    help="linac_sim's pulse_on_request (default 1: a request is served at once, not at the next "
                         "slot; 0: every pulse on the rate_hz grid)")
    ap.add_argument("--floor", type=int, choices=(0, 1), default=1,
                    help="also time the offline run with full-length pulses (every BPM, as linac_sim pulses): "
                         "the ROS run's physics floor (default 1)")
    ap.add_argument("--timeout", type=float, default=3600.0, help="give up on the ROS run after this [s]")
    ap.add_argument("--out", default=str(REPO / "out" / "bench" / "dw_ros"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    workdir = Path(tempfile.mkdtemp(prefix="run_", dir=args.out))
    import numpy as np

    t_off, res, e0, unc, off_ey = offline(args)
    print(f"machine {args.machine} seed {args.seed}: gamma eps_y {e0:.3g} initial, {unc:.3g} uncorrected [m rad]")
    print(f"offline DW: {t_off:.1f} s, {res.pulses_used} pulses, final gamma eps_y {off_ey:.3g} m rad")
    if args.floor:
        t_full = offline_full_length(args)
        print(f"offline DW with full-length pulses (every BPM read, as linac_sim pulses; the ROS run's physics "
              f"floor): {t_full:.1f} s, {t_full / t_off:.2f}x offline")
    summary, wall, cpu = ros(args, workdir)
    ros_ey = truth_for(args, np.array(summary["kicks_x"]), np.array(summary["kicks_y"]))
    t_ros = float(summary["elapsed_s"])
    print(f"ROS DW:     {t_ros:.1f} s ({wall:.1f} s with dw_corrector start-up), {summary['pulses_used']} pulses used, "
          f"{summary['pulses_elapsed']} machine pulses elapsed, final gamma eps_y {ros_ey:.3g} m rad "
          f"(status {summary['status']}; logs in {workdir})")
    used = summary["pulses_used"]
    print(f"ROS per pulse used: {1e3 * t_ros / used:.2f} ms ({summary['pulses_elapsed'] / used:.2f} "
          f"machine pulses elapsed per pulse used); offline {1e3 * t_off / res.pulses_used:.2f} ms")
    print(f"CPU: offline {offline.cpu_s:.1f} s; ROS dw_corrector {cpu.get('dw_corrector', float('nan')):.1f} s (its "
          f"whole run), linac_sim {cpu.get('linac_sim', float('nan')):.1f} s (its whole life, start-up included)")
    print(f"machine at rate_hz {args.rate:g}, pulse_on_request {bool(args.pulse_on_request)}; measured beside whatever "
          f"else runs on the 2 cores, load average {os.getloadavg()[0]:.1f}")
    print(f"beam time on the real machine at 50 Hz: offline {res.pulses_used / 50:.1f} s, "
          f"ROS {summary['pulses_used'] / 50:.1f} s (pulses used / 50)")
    if args.floor:
        print(f"ROS over its physics floor: {t_ros / t_full:.2f}x (ROS minus floor: "
              f"{1e3 * (t_ros - t_full) / used:.2f} ms per pulse used)")
    print(f"dw_offline_s: {t_off:.2f}")
    print(f"dw_ros_s: {t_ros:.2f}")
    print(f"dw_ros_ratio: {t_ros / t_off:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
