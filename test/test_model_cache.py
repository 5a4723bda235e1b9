"""Linear-model responses shared across misalignments (clic_vacc/model_cache.py):
they do not depend on the misalignments, the blocked and threaded build gives
the per-corrector kernel's bits, and pulses and corrections are the same bits
with a cold, a warm and no disk cache; a corrupt or foreign file is rebuilt."""
import os

import numpy as np
import pytest

from clic_vacc.engine import kernels
from clic_vacc.engine import model_cache
from clic_vacc.engine.config import load_machine_config
from clic_vacc.correction.settings import CorrectionSettings
from clic_vacc.correction.loop import run_correction
from clic_vacc.control.in_process import InProcessMachine
from clic_vacc.engine.linear_model import build_linear_model
from clic_vacc.engine.machine import Machine
from clic_vacc.engine.condition import Condition


@pytest.fixture(scope="module")
def short_cfg():
    return load_machine_config("A", final_energy=30e9, bpm_resolution=0.0)


@pytest.fixture
def cache(tmp_path, monkeypatch):
    """A fresh, empty disk cache and nothing shared in memory."""
    d = tmp_path / "models"
    monkeypatch.setenv(model_cache.ENV_DIR, str(d))
    model_cache.clear_memory()
    yield d
    model_cache.clear_memory()


@pytest.fixture
def no_cache(monkeypatch):
    monkeypatch.setenv(model_cache.ENV_DIR, "off")
    model_cache.clear_memory()
    yield
    model_cache.clear_memory()


def bits(a):
    """The exact bits of an array (so -0.0 != 0.0 and NaN payloads count)."""
    return np.ascontiguousarray(a).view(np.uint64)


def same_bits(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(bits(a), bits(b))


def per_machine_build(m, c):
    """The linear model as it was built before the responses were shared: the
    misaligned machine tracked with zero kicks (its own energy snapshot and
    beam matrices), then every corrector one at a time (kernels.corrector_responses)."""
    tr, lat = m.tracker, m.lattice
    lon, e0 = tr.longitudinal(c)
    zero = np.zeros(lat.n_quads)
    out, fin, snap = tr.track(lon, e0, zero, zero, m.misalignment, want_snap=True, aperture=1e300)
    nb, nq, n = lat.n_bpms, lat.n_quads, tr.n_macro
    rx, ry = np.zeros((nq, nb)).T, np.zeros((nq, nb)).T
    fx, fy = np.zeros((nq, n, 2)), np.zeros((nq, n, 2))
    rmax = np.zeros(nq)
    cl = lat.compiled(tr.cfg.wake_kicks)
    kernels.corrector_responses(cl.arrays, lon, cl.quad_action, lat.quad_energy, tr.mweight, snap,
                                rx, ry, fx, fy, rmax)
    return dict(base_x=out.x, base_y=out.y, resp_x=rx, resp_y=ry, final_base_x=np.stack([fin.x, fin.xp], 1),
                final_base_y=np.stack([fin.y, fin.yp], 1), final_resp_x=fx, final_resp_y=fy,
                final_sigx=fin.sigx, final_sigy=fin.sigy, final_energy=fin.energy, weight=fin.weight,
                resp_max=rmax, cum_max=np.maximum.accumulate(out.max_offset))


CONDITIONS = [dict(), dict(population=0.4e9, energy_offset=-0.01, energy_offset_mode="constant")]


@pytest.mark.parametrize("changes", CONDITIONS)
def test_responses_do_not_depend_on_the_misalignments(short_cfg, no_cache, changes):
    """The claim the sharing rests on: two machines with other misalignments
    (quadrupoles, structures, BPMs) have bit-identical responses, final beam
    matrices, energies and weights when each is built the old way from its
    own misaligned track; only the zero-kick base differs."""
    a, b = Machine(short_cfg, seed=1), Machine(short_cfg, seed=2)
    c = Condition(**{"population": short_cfg.bunch_population, **changes})
    ma, mb = per_machine_build(a, c), per_machine_build(b, c)
    for name in ("resp_x", "resp_y", "final_resp_x", "final_resp_y", "final_sigx", "final_sigy",
                 "final_energy", "weight", "resp_max"):
        assert same_bits(ma[name], mb[name]), name
    assert np.any(ma["resp_y"] != 0.0) and np.all(np.isfinite(ma["resp_y"]))
    assert not same_bits(ma["base_y"], mb["base_y"])  # the base is the machine's own


@pytest.mark.parametrize("changes", CONDITIONS)
def test_shared_model_equals_the_per_machine_build(short_cfg, cache, changes):
    """build_linear_model (shared responses from the aligned machine, blocked
    kernel on two threads, then a per-machine base) gives every array of the
    old per-machine build bit for bit, for two misalignment seeds that share
    one set of responses."""
    models = []
    for seed in (1, 2):
        m = Machine(short_cfg, seed=seed)
        c = Condition(**{"population": short_cfg.bunch_population, **changes})
        lon, e0 = m.tracker.longitudinal(c)
        lm = build_linear_model(m.tracker, lon, e0, m.misalignment)
        ref = per_machine_build(m, c)
        for name, v in ref.items():
            got = lm.base_reach.cum_max if name == "cum_max" else getattr(lm, name)
            assert same_bits(got, v), f"seed {seed}: {name}"
        models.append(lm)
    assert models[0].responses is models[1].responses  # built once, shared in memory
    assert model_cache.stats["built"] >= 1


@pytest.mark.parametrize("threads,block", [(1, 1), (1, 7), (2, 16), (3, 64)])
def test_blocked_kernel_gives_the_per_corrector_bits(short_cfg, threads, block):
    """Any block size and thread count: the same bits as one corrector at a time."""
    m = Machine(short_cfg.replace(n_slices=7, n_energies=3), seed=4)
    tr, lat = m.tracker, m.lattice
    lon, e0 = tr.longitudinal(m.condition)
    zero = np.zeros(lat.n_quads)
    _, _, snap = tr.track(lon, e0, zero, zero, m.misalignment, want_snap=True, aperture=1e300)
    cl = lat.compiled(tr.cfg.wake_kicks)
    nb, nq, n = lat.n_bpms, lat.n_quads, tr.n_macro

    def run(fn, **kw):
        out = (np.zeros((nq, nb)).T, np.zeros((nq, nb)).T, np.zeros((nq, n, 2)), np.zeros((nq, n, 2)), np.zeros(nq))
        fn(cl.arrays, lon, cl.quad_action, lat.quad_energy, tr.mweight, snap, *out, **kw)
        return out

    old = run(kernels.corrector_responses)
    new = run(model_cache.corrector_responses, threads=threads, block=block)
    for a, b in zip(old, new):
        assert same_bits(a, b)


def test_blocked_kernel_refuses_a_foreign_energy_snapshot(short_cfg):
    """Energies that are not one track's (here the snapshot's last quadrupole
    perturbed) cannot be shared by the columns: the block kernel says so and
    the wrapper falls back to the per-corrector kernel (same bits as it)."""
    m = Machine(short_cfg.replace(n_slices=5, n_energies=1), seed=4)
    tr, lat = m.tracker, m.lattice
    lon, e0 = tr.longitudinal(m.condition)
    zero = np.zeros(lat.n_quads)
    _, _, snap = tr.track(lon, e0, zero, zero, m.misalignment, want_snap=True, aperture=1e300)
    snap[-1] *= 1.0 + 1e-12
    cl = lat.compiled(tr.cfg.wake_kicks)
    nb, nq, n = lat.n_bpms, lat.n_quads, tr.n_macro

    def bufs():
        return np.zeros((nq, nb)).T, np.zeros((nq, nb)).T, np.zeros((nq, n, 2)), np.zeros((nq, n, 2)), np.zeros(nq)

    args = (cl.arrays, lon, cl.quad_action, lat.quad_energy, tr.mweight, snap)
    assert not kernels.corrector_response_block(*args, 0, nq, *bufs())
    old, new = bufs(), bufs()
    kernels.corrector_responses(*args, *old)
    model_cache.corrector_responses(*args, *new, threads=2, block=8)
    for a, b in zip(old, new):
        assert same_bits(a, b)


def _correct(cfg, seed):
    """A short DW correction (two conditions) and a few pulses after it."""
    m = Machine(cfg, seed=seed)
    res = run_correction(InProcessMachine(m), CorrectionSettings(method="DW"))
    kx, ky = m.corrector_kicks()
    pulses = [m.pulse() for _ in range(3)]
    return kx, ky, res.pulses_used, pulses, m.conditions.builds


def _assert_same_run(a, b):
    assert same_bits(a[0], b[0]) and same_bits(a[1], b[1])
    assert a[2] == b[2]
    for p, q in zip(a[3], b[3]):
        assert same_bits(p.bpm_y, q.bpm_y) and same_bits(p.bpm_x, q.bpm_x) and p.tracked == q.tracked
        assert same_bits(p.truth.emittance_y, q.truth.emittance_y)


def test_cold_warm_and_no_cache_give_the_same_bits(short_cfg, tmp_path, monkeypatch):
    """A DW correction on the short machine: the same kicks, pulses used and
    readings with an empty disk cache (it builds and writes), with the
    files it wrote (it reads them: nothing built) and with the cache off."""
    cfg = short_cfg.replace(bpm_resolution=1e-7)
    monkeypatch.setenv(model_cache.ENV_DIR, "off")
    model_cache.clear_memory()
    none = _correct(cfg, 3)

    d = tmp_path / "models"
    monkeypatch.setenv(model_cache.ENV_DIR, str(d))
    model_cache.clear_memory()
    built = model_cache.stats["built"]
    cold = _correct(cfg, 3)
    assert model_cache.stats["built"] > built
    files = sorted(p.name for p in d.glob("*" + model_cache.SUFFIX))
    assert len(files) == model_cache.stats["built"] - built >= 2  # nominal and the test beams

    model_cache.clear_memory()
    built, read = model_cache.stats["built"], model_cache.stats["read"]
    warm = _correct(cfg, 3)
    assert model_cache.stats["built"] == built  # everything from the files
    assert model_cache.stats["read"] - read == len(files)
    _assert_same_run(none, cold)
    _assert_same_run(none, warm)
    model_cache.clear_memory()


def test_a_corrupt_truncated_or_foreign_file_is_rebuilt(short_cfg, cache):
    """Each damaged file is rejected by its digest, length or key, rebuilt,
    and replaced by a whole file; the model is the same bits."""
    m = Machine(short_cfg, seed=1)
    lon, e0 = m.tracker.longitudinal(m.condition)
    good = build_linear_model(m.tracker, lon, e0, m.misalignment)
    key = good.responses.key
    path = cache / (key + model_cache.SUFFIX)
    whole = path.read_bytes()
    flipped = bytearray(whole)
    flipped[len(whole) - 100] ^= 0x01  # one bit of the payload
    foreign = whole.replace(key.encode(), ("0" * len(key)).encode(), 1)
    for damaged in (bytes(flipped), whole[: len(whole) // 2], whole[:10], foreign, b""):
        path.write_bytes(damaged)
        model_cache.clear_memory()
        rejected, built = model_cache.stats["rejected"], model_cache.stats["built"]
        lm = build_linear_model(m.tracker, lon, e0, m.misalignment)
        assert model_cache.stats["rejected"] == rejected + 1
        assert model_cache.stats["built"] == built + 1
        assert same_bits(lm.resp_y, good.resp_y) and same_bits(lm.final_resp_x, good.final_resp_x)
        assert model_cache.read_file(str(path), key) is not None  # replaced by a whole file
    assert not [p for p in os.listdir(cache) if p.endswith(".tmp")]  # no temporary file left


def test_the_key_follows_what_the_responses_depend_on(short_cfg, no_cache):
    """Other misalignments, another machine-file name or BPM resolution: the
    same key. Another condition, slicing or optics: another key."""
    a = Machine(short_cfg, seed=1)
    b = Machine(short_cfg.replace(name="other", bpm_resolution=1e-6, quadrupole_offset_rms=1e-5), seed=9)

    def key(m, **changes):
        c = Condition(**{"population": m.cfg.bunch_population, **changes})
        lon, e0 = m.tracker.longitudinal(c)
        return model_cache.response_key(m.tracker, lon, e0)

    k = key(a)
    assert key(b) == k
    assert key(a, population=0.4e9) != k
    assert key(a, energy_offset=0.01) != k
    assert key(a, transverse_wake=False) != k
    assert key(Machine(short_cfg.replace(n_slices=15), seed=1)) != k
    assert key(Machine(short_cfg.replace(phase_advance=80.0), seed=1)) != k


def test_the_directory_is_bounded(short_cfg, cache, monkeypatch):
    """Beyond CLIC_VACC_MODEL_CACHE_MB the least recently used files go; the newest stays."""
    m = Machine(short_cfg.replace(n_slices=5, n_energies=1), seed=1)
    keys = []
    for p in (0.5e9, 0.6e9, 0.7e9):
        lon, e0 = m.tracker.longitudinal(Condition(p))
        keys.append(model_cache.responses(m.tracker, lon, e0).key)
    sizes = [os.path.getsize(cache / (k + model_cache.SUFFIX)) for k in keys]
    monkeypatch.setenv(model_cache.ENV_MAX_MB, str((sizes[0] + sizes[1] + 1) / 1e6))
    os.utime(cache / (keys[0] + model_cache.SUFFIX), (1, 1))  # the least recently used
    lon, e0 = m.tracker.longitudinal(Condition(0.8e9))
    newest = model_cache.responses(m.tracker, lon, e0).key
    left = {p.name[:-len(model_cache.SUFFIX)] for p in cache.glob("*" + model_cache.SUFFIX)}
    assert newest in left and keys[0] not in left and len(left) == 2


def test_bad_settings_are_refused(monkeypatch):
    monkeypatch.setenv(model_cache.ENV_THREADS, "two")
    with pytest.raises(ValueError, match=model_cache.ENV_THREADS):
        model_cache.build_threads()
    monkeypatch.setenv(model_cache.ENV_MAX_MB, "-1")
    with pytest.raises(ValueError, match=model_cache.ENV_MAX_MB):
        model_cache.max_bytes()


def test_structure_responses_come_from_disk_with_the_bits_of_a_build_whatever_machine_comes_first(cache):
    """The moving base's structure responses (moving_base.shared_structures) are a property of the
    design and condition: built on the aligned machine, so two machines of other seeds get the same
    bits in either order; kept on disk, a later process (here: the in-process share emptied) reads
    them instead of tracking 2 x 16 + 2 per quadrupole, and a corrupted file is rebuilt, not used."""
    from clic_vacc.engine import moving_base as mb

    cfg = load_machine_config("A", final_energy=20e9)

    def structures(seed):
        m = Machine(cfg, seed=seed)
        lon, e0 = m.conditions.longitudinal(m.condition)
        return mb.shared_structures(m.tracker, lon, e0, m.misalignment)

    def as_arrays(got):
        sr, hc, hr = got
        return [*sr.resp_t, *sr.final, np.array([hc, hr])]

    mb._SHARED_STRUCTURES.clear()
    built0 = model_cache.stats["arrays_built"]
    first = as_arrays(structures(1))
    assert model_cache.stats["arrays_built"] == built0 + 1
    files = sorted(cache.glob("s*.lm"))
    assert len(files) == 1
    mb._SHARED_STRUCTURES.clear()
    read0 = model_cache.stats["arrays_read"]
    again = structures(2)  # another machine, from disk
    assert model_cache.stats["arrays_read"] == read0 + 1 and again[0].tracks == 0
    assert all(same_bits(a, b) for a, b in zip(first, as_arrays(again)))
    # built by the other machine first: the same bits
    files[0].unlink()
    mb._SHARED_STRUCTURES.clear()
    assert all(same_bits(a, b) for a, b in zip(first, as_arrays(structures(2))))
    # a damaged file is not used
    data = bytearray(files[0].read_bytes())
    data[-9] ^= 0xFF
    files[0].write_bytes(bytes(data))
    mb._SHARED_STRUCTURES.clear()
    built1 = model_cache.stats["arrays_built"]
    assert all(same_bits(a, b) for a, b in zip(first, as_arrays(structures(3))))
    assert model_cache.stats["arrays_built"] == built1 + 1
    mb._SHARED_STRUCTURES.clear()


def test_structure_key_follows_the_positions_the_structure_build_reads():
    """The structure build reads the quadrupole and structure positions itself (hat nodes and
    weights, the error scales' steps along s), beside the tracks the linear-model key covers:
    a change of either is another key, even where the compiled line is the same."""
    from clic_vacc.engine import moving_base as mb

    m = Machine(load_machine_config("A", final_energy=20e9), seed=1)
    lat = m.tracker.lattice
    lat.compiled(m.cfg.wake_kicks)  # compiled and kept: the tracks (and the linear-model key) stay the same
    lon, e0 = m.conditions.longitudinal(m.condition)
    key, lin = mb.structure_key(m.tracker, lon, e0), model_cache.response_key(m.tracker, lon, e0)
    assert mb.structure_key(m.tracker, lon, e0) == key  # deterministic
    for name in ("struct_s", "quad_s"):
        before = getattr(lat, name)
        moved = before.copy()
        moved[len(moved) // 2] += 0.05  # one element 5 cm along s: other hat weights or nodes
        setattr(lat, name, moved)
        try:
            assert model_cache.response_key(m.tracker, lon, e0) == lin
            assert mb.structure_key(m.tracker, lon, e0) != key, name
        finally:
            setattr(lat, name, before)
