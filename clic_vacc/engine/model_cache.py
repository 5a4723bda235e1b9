"""The linear-model responses of one design and beam condition, built once
and shared: by every machine in a process, and across processes and runs
through files on disk.

The responses (BPM and final-macroparticle responses per rad of every
corrector, the largest structure offset per rad, the final beam matrices,
energies and weights) depend on the optics, the wakes and the condition,
not on the misalignments: the energies do not depend on the transverse
motion, the transverse motion is linear in offsets and kicks, and the
difference bunches start on axis in the aligned machine
(`kernels.corrector_responses`). Only the zero-kick base of a linear model
depends on a machine's misalignments (`linear_model.build_linear_model`).

Key: a SHA-256 of everything the build reads, by value: the compiled line,
the condition's kernel inputs (`kernels.Longitudinal`), the initial
energies and beam matrices, the corrector design energies and
macroparticle weights; plus the code that computes with them (the source of
kernels.py, tracking.py, linear_model.py and this module, the package,
numpy and numba versions, the CPU architecture). Two machines that share
the optics and the condition share the responses whatever their machine
file's name, misalignments or BPM resolution; any change of what the
responses depend on is another key.

Files: ``<key>.lm`` in the cache directory, a header (format, key, array
names, dtypes, shapes, SHA-256 of the payload) then the float64 arrays,
bit for bit. A writer writes a temporary file in the same directory and
renames it into place (atomic: a reader sees the old file, the new one or
none); a reader checks the header, the key and the payload's digest, and a
file that fails any check is rebuilt and replaced, never used. Processes
that want the same key at once build it once (a lock file per key; the
others wait for it, then read). Machine A: 22 MB per condition (685
correctors, 1712 BPMs, 155 macroparticles: 2 x 9.4 MB BPM responses,
2 x 1.7 MB final responses); the directory is bounded
(`CLIC_VACC_MODEL_CACHE_MB`, default 1024): beyond it the least recently
used files go. The moving base's structure responses (moving_base.shared_structures,
another design-and-condition property, 22 MB on full A) share the directory, format,
lock and bound through `disk_arrays`, under their own key (a leading 's').

Environment:
  CLIC_VACC_MODEL_CACHE     the directory (default $XDG_CACHE_HOME/clic_vacc/linear_models,
                            else ~/.cache/clic_vacc/linear_models); "off" (or empty) disables
                            the disk cache (the in-process sharing stays)
  CLIC_VACC_MODEL_CACHE_MB  the bound of the directory [MB]
  CLIC_VACC_BUILD_THREADS   threads that build the responses (default: the usable cores)
"""
from __future__ import annotations

import contextlib
import dataclasses
import errno
import hashlib
import json
import os
import platform
import tempfile
import threading
import time
import warnings
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from .. import __version__
from . import kernels
from .misalignment import Misalignment

ENV_DIR = "CLIC_VACC_MODEL_CACHE"
ENV_MAX_MB = "CLIC_VACC_MODEL_CACHE_MB"
ENV_THREADS = "CLIC_VACC_BUILD_THREADS"
DEFAULT_MAX_MB = 1024.0
FORMAT = 1
MAGIC = b"clic_vacc linear-model responses\n"
SUFFIX = ".lm"
BLOCK = 64  # correctors tracked together (kernels.corrector_response_block)
MEMORY_KEEP = 4  # responses kept in memory beyond those a machine holds (DW uses 3 conditions)
LOCK_WAIT_S = 600.0  # longest wait for another process's build before building here too
_OFF = ("", "off", "none", "0", "false", "no")
_SOURCES = ("kernels.py", "tracking.py", "linear_model.py", "model_cache.py")


@dataclass(frozen=True, eq=False)
class Responses:
    """What every machine of one design shares under one condition (arrays read-only).

    resp_x/y (n_bpm, n_quad) [m/rad] are transposed views (resp_x.T is
    C-contiguous, for kernels.affine); final_resp_x/y (n_quad, n_macro, 2)
    [m/rad, rad/rad]; final_sigx/y (n_macro, 3) final beam matrices
    [m^2, m rad, rad^2]; final_energy [eV] and weight [1] per macroparticle;
    resp_max (n_quad,) the largest offset from any structure axis per rad
    of each corrector, either plane [m/rad]."""

    key: str
    resp_x: np.ndarray
    resp_y: np.ndarray
    final_resp_x: np.ndarray
    final_resp_y: np.ndarray
    final_sigx: np.ndarray
    final_sigy: np.ndarray
    final_energy: np.ndarray
    weight: np.ndarray
    resp_max: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays as stored (the BPM responses corrector-major, C-contiguous)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "key"}
        d["resp_x"], d["resp_y"] = self.resp_x.T, self.resp_y.T
        return d

    @classmethod
    def from_arrays(cls, key: str, arrays: dict[str, np.ndarray]) -> "Responses":
        for a in arrays.values():
            a.setflags(write=False)  # shared by every machine: nobody may write
        d = dict(arrays)
        d["resp_x"], d["resp_y"] = d["resp_x"].T, d["resp_y"].T
        return cls(key=key, **d)

    @property
    def nbytes(self) -> int:
        return sum(a.nbytes for a in self.arrays().values())


# ------------------------------------------------------------------ the key
_code_digest: str | None = None


def code_version() -> str:
    """Package, numpy and numba versions, CPU architecture and a digest of the source the build runs."""
    global _code_digest
    if _code_digest is None:
        import numba

        h = hashlib.sha256()
        here = os.path.dirname(os.path.abspath(__file__))
        for name in _SOURCES:
            with open(os.path.join(here, name), "rb") as fh:
                h.update(name.encode() + b"\0" + fh.read() + b"\0")
        _code_digest = (f"clic_vacc {__version__}; numpy {np.__version__}; numba {numba.__version__}; "
                        f"{platform.machine()}; source {h.hexdigest()[:16]}")
    return _code_digest


def _inputs(tracker, lon: kernels.Longitudinal, e0: np.ndarray) -> list[tuple[str, object]]:
    """Everything the build reads, by name."""
    lat = tracker.lattice
    cl = lat.compiled(tracker.cfg.wake_kicks)
    beam = tracker.initial_beam(e0)
    items = [(f"lattice.{n}", v) for n, v in zip(cl.arrays._fields, cl.arrays)]
    items += [("quad_action", cl.quad_action)]
    items += [(f"lon.{n}", v) for n, v in zip(lon._fields, lon)]
    items += [("quad_energy", lat.quad_energy), ("macro_weight", tracker.mweight), ("e0", e0),
              ("initial_sigx", beam.sigx), ("initial_sigy", beam.sigy)]
    return items


def response_key(tracker, lon: kernels.Longitudinal, e0: np.ndarray) -> str:
    """SHA-256 (hex) of the code version and every input of the build, by value."""
    h = hashlib.sha256()
    h.update(f"format {FORMAT}; {code_version()}\0".encode())
    for name, v in _inputs(tracker, lon, e0):
        a = np.ascontiguousarray(np.asarray(v))
        h.update(f"{name} {a.dtype.str} {a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# ---------------------------------------------------------------- building
def build_threads() -> int:
    """Threads for a build: CLIC_VACC_BUILD_THREADS, else the usable cores."""
    raw = os.environ.get(ENV_THREADS, "").strip()
    if raw:
        try:
            n = int(raw)
        except ValueError:
            raise ValueError(f"{ENV_THREADS} must be a whole number >= 1, got {raw!r}") from None
        if n < 1:
            raise ValueError(f"{ENV_THREADS} must be a whole number >= 1, got {raw!r}")
        return n
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def corrector_responses(lat, lon, quad_action, quad_energy_design, macro_weight, quad_energy_snap,
                        resp_x, resp_y, final_x, final_y, resp_max, threads: int | None = None,
                        block: int = BLOCK) -> None:
    """`kernels.corrector_responses` (same arguments, same bits), with the
    correctors tracked in blocks (`kernels.corrector_response_block`) on
    `threads` threads (default `build_threads()`; the kernel releases the
    GIL). Each column is computed by one thread in the order of the
    per-corrector kernel, so the bits do not depend on the thread count.
    Threads are started here, so they inherit the caller's priority (a
    background builder's nice)."""
    n_quads = quad_action.size
    if n_quads == 0:
        return
    firsts = list(range(0, n_quads, int(block)))  # longest first: the blocks start upstream
    threads = build_threads() if threads is None else int(threads)
    lock = threading.Lock()
    results: list[bool] = []
    errors: list[BaseException] = []

    def work():
        try:
            while True:
                with lock:
                    if not firsts or errors or (results and not all(results)):
                        return
                    first = firsts.pop(0)
                ok = kernels.corrector_response_block(lat, lon, quad_action, quad_energy_design, macro_weight,
                                                      quad_energy_snap, first, min(int(block), n_quads - first),
                                                      resp_x, resp_y, final_x, final_y, resp_max)
                with lock:
                    results.append(bool(ok))
        except BaseException as exc:  # noqa: BLE001 - raised again in the caller's thread
            with lock:
                errors.append(exc)

    pool = [threading.Thread(target=work, name=f"responses-{i}", daemon=True) for i in range(max(1, threads) - 1)]
    for t in pool:
        t.start()
    work()
    for t in pool:
        t.join()
    if errors:
        raise errors[0]
    if not all(results):
        # the snapshot is not one track's energies: the columns cannot share them
        kernels.corrector_responses(lat, lon, quad_action, quad_energy_design, macro_weight, quad_energy_snap,
                                    resp_x, resp_y, final_x, final_y, resp_max)


def build_responses(tracker, lon: kernels.Longitudinal, e0: np.ndarray, key: str = "",
                    threads: int | None = None) -> Responses:
    """Track the aligned machine once with zero kicks (energies at every
    quadrupole, final beam matrices) and every corrector's unit kick."""
    lat = tracker.lattice
    zero = np.zeros(lat.n_quads)
    # the aligned machine: energies and beam matrices are those of any misaligned one (no aperture)
    _, fin, snap = tracker.track(lon, e0, zero, zero, Misalignment.zero(lat), want_snap=True, aperture=1e300)
    nb, nq, n = lat.n_bpms, lat.n_quads, tracker.n_macro
    rx, ry = np.zeros((nq, nb)), np.zeros((nq, nb))  # corrector-major: resp.T of the model
    fx, fy = np.zeros((nq, n, 2)), np.zeros((nq, n, 2))
    rmax = np.zeros(nq)
    cl = lat.compiled(tracker.cfg.wake_kicks)
    corrector_responses(cl.arrays, lon, cl.quad_action, lat.quad_energy, tracker.mweight, snap,
                        rx.T, ry.T, fx, fy, rmax, threads=threads)
    return Responses.from_arrays(key, dict(resp_x=rx, resp_y=ry, final_resp_x=fx, final_resp_y=fy,
                                           final_sigx=fin.sigx, final_sigy=fin.sigy, final_energy=fin.energy,
                                           weight=fin.weight, resp_max=rmax))


# ------------------------------------------------------------------- files
def cache_dir() -> str | None:
    """The disk cache directory, or None if disabled (CLIC_VACC_MODEL_CACHE)."""
    raw = os.environ.get(ENV_DIR)
    if raw is None:
        base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        return os.path.join(base, "clic_vacc", "linear_models")
    if raw.strip().lower() in _OFF:
        return None
    return os.path.abspath(os.path.expanduser(raw))


def max_bytes() -> float:
    raw = os.environ.get(ENV_MAX_MB, "").strip()
    if not raw:
        return DEFAULT_MAX_MB * 1e6
    try:
        mb = float(raw)
    except ValueError:
        raise ValueError(f"{ENV_MAX_MB} must be a number of MB >= 0, got {raw!r}") from None
    if not mb >= 0:
        raise ValueError(f"{ENV_MAX_MB} must be a number of MB >= 0, got {raw!r}")
    return mb * 1e6


def _path(directory: str, key: str) -> str:
    return os.path.join(directory, key + SUFFIX)


def write_file(path: str, r: Responses, meta: dict | None = None) -> None:
    """Write r to path atomically (a temporary file in the same directory, then os.replace)."""
    write_arrays(path, r.key, r.arrays(), meta)


def write_arrays(path: str, key: str, arrays: dict[str, np.ndarray], meta: dict | None = None) -> None:
    """Write float64 arrays under `key` to path atomically (the format of the module docstring)."""
    specs, chunks, offset = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        pad = (-offset) % 64
        chunks.append(b"\0" * pad)
        offset += pad
        specs.append(dict(name=name, dtype=a.dtype.str, shape=list(a.shape), offset=offset, nbytes=a.nbytes))
        chunks.append(a.tobytes())
        offset += a.nbytes
    payload = b"".join(chunks)
    header = json.dumps(dict(format=FORMAT, key=key, arrays=specs, payload_bytes=len(payload),
                             sha256=hashlib.sha256(payload).hexdigest(), meta=meta or {}),
                        sort_keys=True).encode()
    header += b" " * ((-(len(MAGIC) + 8 + len(header))) % 64)  # the payload 64-byte aligned in the file
    directory = os.path.dirname(path)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(MAGIC + len(header).to_bytes(8, "little") + header + payload)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def read_file(path: str, key: str) -> Responses | None:
    """The responses in path if it is a whole, valid file of this key; else None."""
    arrays = read_arrays(path, key, [f.name for f in dataclasses.fields(Responses) if f.name != "key"])
    return None if arrays is None else Responses.from_arrays(key, arrays)


def read_arrays(path: str, key: str, names) -> dict[str, np.ndarray] | None:
    """The float64 arrays `names` in path if it is a whole, valid file of this key with exactly
    these arrays; else None (read-only views of one aligned buffer)."""
    try:
        with open(path, "rb") as fh:
            data = np.empty(os.fstat(fh.fileno()).st_size, np.uint8)  # aligned, unlike a bytes object
            if fh.readinto(data) != data.size:
                return None
    except OSError:
        return None
    try:
        n0 = len(MAGIC)
        if len(data) < n0 + 8 or data[:n0].tobytes() != MAGIC:
            return None
        hlen = int.from_bytes(data[n0:n0 + 8].tobytes(), "little")
        start = n0 + 8 + hlen
        if start > len(data) or start % 8:
            return None
        header = json.loads(data[n0 + 8:start].tobytes().decode())
        if not isinstance(header, dict) or header.get("format") != FORMAT or header.get("key") != key:
            return None
        payload = data[start:]
        if header.get("payload_bytes") != len(payload) or hashlib.sha256(payload).hexdigest() != header.get("sha256"):
            return None
        names = list(names)
        specs = {s["name"]: s for s in header["arrays"]}
        if sorted(specs) != sorted(names):
            return None
        arrays = {}
        for name in names:
            s = specs[name]
            dt = np.dtype(s["dtype"])
            shape = tuple(int(v) for v in s["shape"])
            count = int(np.prod(shape, dtype=np.int64))
            off = int(s["offset"])
            if dt != np.float64 or count * dt.itemsize != s["nbytes"] or off % 8 or off + s["nbytes"] > len(payload):
                return None
            arrays[name] = payload[off:off + s["nbytes"]].view(dt).reshape(shape)
        return arrays
    except (ValueError, KeyError, TypeError, AttributeError, UnicodeDecodeError):
        return None


def _evict(directory: str, keep: str) -> None:
    """Delete the least recently used files beyond the bound (never `keep`)."""
    limit = max_bytes()
    files = []
    with contextlib.suppress(OSError):
        for entry in os.scandir(directory):
            if entry.name.endswith(SUFFIX):
                with contextlib.suppress(OSError):
                    st = entry.stat()
                    files.append((st.st_mtime, st.st_size, entry.path))
    total = sum(f[1] for f in files)
    for _, size, path in sorted(files):
        if total <= limit:
            break
        if os.path.basename(path) == keep + SUFFIX:
            continue
        with contextlib.suppress(OSError):
            os.unlink(path)
            total -= size
        with contextlib.suppress(OSError):
            os.unlink(path[:-len(SUFFIX)] + ".lock")


@contextlib.contextmanager
def _file_lock(directory: str, key: str):
    """An exclusive lock on <key>.lock (POSIX flock) while one process builds;
    after LOCK_WAIT_S, or without flock, go on without it (a second build
    writes the same bits)."""
    try:
        import fcntl
    except ImportError:
        yield
        return
    try:
        fd = os.open(os.path.join(directory, key + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    except OSError:
        yield
        return
    try:
        deadline = time.monotonic() + LOCK_WAIT_S
        while True:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError as exc:
                if exc.errno not in (errno.EAGAIN, errno.EACCES, errno.EWOULDBLOCK) or time.monotonic() > deadline:
                    break
                time.sleep(0.05)
        yield
    finally:
        os.close(fd)  # releases the lock


# ------------------------------------------------------------- the caches
_lock = threading.Lock()
_live: "weakref.WeakValueDictionary[str, Responses]" = weakref.WeakValueDictionary()  # held by some model
_recent: "OrderedDict[str, Responses]" = OrderedDict()  # the last few, held here
_building: dict[str, threading.Lock] = {}
_warned: set[str] = set()
stats = dict(built=0, read=0, shared=0, written=0, rejected=0, arrays_read=0, arrays_built=0)  # for tests, benches


def clear_memory() -> None:
    """Forget the responses held in memory (machines keep theirs); the disk cache stays."""
    with _lock:
        _live.clear()
        _recent.clear()


def _remember(r: Responses) -> None:
    with _lock:
        _live[r.key] = r
        _recent[r.key] = r
        _recent.move_to_end(r.key)
        while len(_recent) > MEMORY_KEEP:
            _recent.popitem(last=False)


def _warn_once(what: str, exc: Exception) -> None:
    if what not in _warned:
        _warned.add(what)
        warnings.warn(f"linear-model cache: {what}: {exc} (going on without it)", RuntimeWarning, stacklevel=3)


def _meta(tracker) -> dict:
    lat = tracker.lattice
    return dict(machine=tracker.cfg.name, n_quads=lat.n_quads, n_bpms=lat.n_bpms, n_macro=tracker.n_macro,
                version=code_version(), created=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()))


def responses(tracker, lon: kernels.Longitudinal, e0: np.ndarray) -> Responses:
    """The shared responses of this design and condition: from memory, else
    from the disk cache, else built (and written there)."""
    key = response_key(tracker, lon, e0)
    with _lock:
        r = _live.get(key)
        if r is not None:
            stats["shared"] += 1
            _recent[key] = r
            _recent.move_to_end(key)
            while len(_recent) > MEMORY_KEEP:
                _recent.popitem(last=False)
            return r
        building = _building.setdefault(key, threading.Lock())
    with building:  # one thread of this process builds a key; the others wait for it
        with _lock:
            r = _live.get(key)
        if r is not None:
            with _lock:
                stats["shared"] += 1
            return r
        try:
            r = _from_disk_or_build(tracker, lon, e0, key)
            _remember(r)  # before the build lock goes: a later caller finds it in memory
        finally:
            with _lock:
                _building.pop(key, None)
        return r


def _cache_directory() -> str | None:
    """The disk cache directory, made if missing; None if disabled or it cannot be made (warned once)."""
    directory = cache_dir()
    if directory is not None:
        try:
            os.makedirs(directory, exist_ok=True)
        except OSError as exc:
            _warn_once(f"cannot create {directory}", exc)
            return None
    return directory


def _read_or_build(directory: str, key: str, read, build, write):
    """The value of `key` in `directory`: read(path, first) if a valid file holds it (first: the
    read before the lock), else, under the key's lock (another process may be building it: wait,
    then read again), build() and write(path, value) for the next process (a failed write is
    warned once); then the directory is held to its bound."""
    path = _path(directory, key)
    got = read(path, True)
    if got is not None:
        return got
    with _file_lock(directory, key):
        got = read(path, False)
        if got is not None:
            return got
        got = build()
        try:
            write(path, got)
        except OSError as exc:
            _warn_once(f"cannot write {path}", exc)
    _evict(directory, keep=key)
    return got


def _count(name: str) -> None:
    with _lock:
        stats[name] += 1


def _from_disk_or_build(tracker, lon, e0, key: str) -> Responses:
    def build():
        r = build_responses(tracker, lon, e0, key)
        _count("built")
        return r

    def write(path, r):
        write_file(path, r, _meta(tracker))
        _count("written")

    directory = _cache_directory()
    if directory is None:
        return build()
    # a rejected file is counted once: at the read before the lock
    return _read_or_build(directory, key, lambda path, first: _read(path, key, count_rejected=first), build, write)


def disk_arrays(key: str, names, build, meta: dict | None = None) -> dict[str, np.ndarray]:
    """Arrays of another deterministic build (a design's structure responses, moving_base.py)
    through the same directory, files, lock and bound as the responses: read if a valid file
    of `key` holds exactly `names`, else `build()` (a dict of float64 arrays; the
    same bits wherever it runs), written for the next process. Counted in `stats` as
    'arrays_read' / 'arrays_built'."""
    def read(path, _first):
        got = read_arrays(path, key, names) if os.path.exists(path) else None
        if got is not None:
            _count("arrays_read")
            with contextlib.suppress(OSError):
                os.utime(path)  # recently used: the last to be evicted
        return got

    def counted_build():
        got = build()
        _count("arrays_built")
        return got

    directory = _cache_directory()
    if directory is None:
        return counted_build()
    return _read_or_build(directory, key, read, counted_build, lambda path, got: write_arrays(path, key, got, meta))


def _read(path: str, key: str, count_rejected: bool = True) -> Responses | None:
    if not os.path.exists(path):
        return None
    r = read_file(path, key)
    with _lock:
        if r is not None:
            stats["read"] += 1
        elif count_rejected:
            stats["rejected"] += 1
    if r is not None:
        with contextlib.suppress(OSError):
            os.utime(path)  # recently used: the last to be evicted
    return r
