"""`run_main`: the one main of every clic_vacc node (linac_sim, dw_corrector,
recorder, replay): ROS init, the node's work, clean shutdown, exit status.

A node's ``main()`` parses its own command line, then hands a `body` to
`run_main`. The body creates its nodes through the `Session` (``add``),
registers what must happen before they are destroyed (``on_close``: close a
file, print a last line; run last-registered first), spins or does its work,
and returns the exit status. `run_main` maps what ends a body:

* return value: the exit status;
* SIGINT/SIGTERM (rclpy's handlers shut the context down) or
  KeyboardInterrupt: ``session.interrupted_rc`` (default 0);
* `NodeExit` (e.g. `BadParameters`) and rclpy's ParameterException: its
  message on stderr, its code (2 for parameters);
* any other exception: ``<name>: error: <type>: <message>`` on stderr, 1.

The close callbacks, destroying the nodes and shutting rclpy down happen
whatever ended the body, each guarded so a context already shut down by a
signal cannot turn a clean exit into a traceback.
"""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from typing import Callable, Sequence

import rclpy
import rclpy.utilities
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.signals import SignalHandlerOptions

EXIT_OK, EXIT_ERROR, EXIT_PARAMS = 0, 1, 2
THREAD_GRACE_S = 2.0  # [s] for threads to end by themselves after the shutdown


class NodeExit(Exception):
    """End a node with this message (stderr) and exit status."""

    def __init__(self, message: str, code: int = EXIT_ERROR):
        super().__init__(message)
        self.code = int(code)


class BadParameters(NodeExit):
    def __init__(self, message: str):
        super().__init__(message, EXIT_PARAMS)


def parameter_error_text(exc: BaseException) -> str:
    """An rclpy parameter exception as one line, with a hint for the usual mistake."""
    hint = " (write doubles with a decimal point, e.g. 100.0)" if "'DOUBLE'" in str(exc) else ""
    return f"bad parameters: {exc}{hint}"


class Session:
    """What a node body works with: the executor, its nodes, close callbacks."""

    def __init__(self, name: str):
        self.name = name
        self.executor = SingleThreadedExecutor()
        self.nodes: list = []
        self.interrupted_rc = EXIT_OK
        self._close = contextlib.ExitStack()

    def add(self, node, spin: bool = True):
        """Keep a node (destroyed at the end); spin=True: spun by `spin()`
        (False: the body spins it itself, e.g. in a background thread)."""
        self.nodes.append(node)
        if spin:
            self.executor.add_node(node)
        return node

    def on_close(self, fn: Callable[[], object]) -> None:
        """Call fn at the end, before the nodes are destroyed (last registered first)."""
        self._close.callback(fn)

    def spin(self, until: Callable[[], bool] | None = None, period_s: float = 0.1) -> None:
        """Spin until the context shuts down (a signal), or until() is true."""
        while rclpy.ok() and not (until is not None and until()):
            try:
                self.executor.spin_once(timeout_sec=period_s)
            except Exception:  # noqa: BLE001
                if rclpy.ok():
                    raise
                # a signal shut the context down between rclpy's check and the wait set
                # (RCLError "failed to initialize wait set"): the same clean stop as
                # ExternalShutdownException
                raise ExternalShutdownException() from None

    def _finish(self) -> None:
        try:
            self._close.close()
        except Exception as exc:  # noqa: BLE001 - report, and still tear down ROS
            print(f"{self.name}: error while closing: {type(exc).__name__}: {exc}", file=sys.stderr)
        for node in reversed(self.nodes):
            with contextlib.suppress(Exception):  # context already shut down by a signal
                self.executor.remove_node(node)
            with contextlib.suppress(Exception):
                node.destroy_node()
        with contextlib.suppress(Exception):
            self.executor.shutdown(timeout_sec=0)
        rclpy.try_shutdown()


def limit_thread_pools():
    """One thread per native pool (OpenBLAS/MKL, OpenMP) for the whole process.

    The nodes share 2 cores with each other and with whatever else runs: a
    BLAS call with two threads then waits for a thread that has no core
    (spin-waiting), e.g. a 0.64 ms matrix product took 16 ms with two
    OpenBLAS threads beside a busy process. Numba starts no threads here:
    no kernel is parallel (kernels.py has no ``parallel=True``/``prange``),
    so its pool is never launched; NUMBA_NUM_THREADS=1 is set anyway for
    anything that might (read when numba's threading layer starts)."""
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    import numpy  # noqa: F401 - load its BLAS, so the limit reaches it
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=1)  # kept for the life of the process (-> the limiter)


def run_main(name: str, argv: Sequence[str], body: Callable[[Session], int], *,
             own_signals: bool = False, exit_if_threads_left: bool = False) -> int:
    """Init rclpy with argv, run body(session), shut down; -> exit status.

    own_signals: do not install rclpy's SIGINT/SIGTERM handlers (the body
    installs its own, e.g. dw_corrector's stop-after-this-step handler).
    Native thread pools are limited to one thread first (`limit_thread_pools`).
    exit_if_threads_left: the process is this node's (its executable): end it
    at once if a thread still runs after the shutdown (`_exit_if_threads_left`).
    """
    limit_thread_pools()
    rclpy.init(args=list(argv), signal_handler_options=SignalHandlerOptions.NO if own_signals
               else SignalHandlerOptions.ALL)
    session = Session(name)
    rc = EXIT_ERROR
    try:
        rc = int(body(session))
    except (KeyboardInterrupt, ExternalShutdownException):
        rc = session.interrupted_rc
    except NodeExit as exc:
        print(f"{name}: {exc}", file=sys.stderr, flush=True)
        rc = exc.code
    except ParameterException as exc:
        print(f"{name}: {parameter_error_text(exc)}", file=sys.stderr, flush=True)
        rc = EXIT_PARAMS
    except Exception as exc:  # noqa: BLE001 - unreadable machine file, physics error ...
        print(f"{name}: error: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        rc = EXIT_ERROR
    finally:
        session._finish()
    if exit_if_threads_left:
        _exit_if_threads_left(name, rc)
    return rc


def _exit_if_threads_left(name: str, rc: int) -> None:
    """End the process now if a thread is still running after the shutdown.

    A daemon thread can be inside native code that cannot be interrupted,
    such as numba compiling a kernel for a linear-model build on a cold
    cache (seen once: linac_sim aborted in LLVM while the interpreter tore
    down the modules under it). Every close callback has run and the logs
    are closed, so nothing is lost by skipping the interpreter's teardown."""
    deadline = time.monotonic() + THREAD_GRACE_S  # a server or heartbeat thread ending on its own
    for t in threading.enumerate():
        if t is not threading.main_thread():
            t.join(timeout=max(0.0, deadline - time.monotonic()))
    left = [t.name for t in threading.enumerate() if t is not threading.main_thread() and t.is_alive()]
    if not left:
        return
    print(f"{name}: exiting while thread(s) {', '.join(left)} still run", file=sys.stderr, flush=True)
    logging.shutdown()
    with contextlib.suppress(Exception):
        sys.stdout.flush()
        sys.stderr.flush()
    os._exit(rc)


def split_args(name: str, argv: Sequence[str], usage: Callable[[], str]) -> int | None:
    """--help (print usage: 0) and unexpected non-ROS arguments (2), before
    any ROS start-up; None if the node should run."""
    rest = rclpy.utilities.remove_ros_args(list(argv))[1:]
    if any(a in ("-h", "--help") for a in rest):
        print(usage())
        return EXIT_OK
    if rest:
        print(f"{name}: unexpected argument(s) {rest}\n\n{usage()}", file=sys.stderr)
        return EXIT_PARAMS
    return None
