"""Machine API behaviour: linear pulses equal tracking, bad settings change nothing,
noise, beam loss, reproducibility, misalignment files and export."""
import json

import numpy as np
import pytest

from clic_vacc.engine.config import load_machine_config
from clic_vacc.engine.misalignment import Misalignment
from clic_vacc.engine.export import export_machine, rebuild_offsets
from clic_vacc.control.settings import SettingError
from clic_vacc.engine.machine import Machine


@pytest.fixture(scope="module")
def short_cfg():
    return load_machine_config("A", final_energy=30e9, bpm_resolution=0.0)


def corrected_state(m, scale=1.0):
    """Kicks that roughly cancel the quadrupole offsets (a steered machine, within the guard)."""
    ky = np.clip(m.lattice.quad_k1l * m.misalignment.quad_dy * scale, -9e-5, 9e-5)
    kx = np.clip(-m.lattice.quad_k1l * m.misalignment.quad_dx * scale, -9e-5, 9e-5)
    m.set_corrector_kicks(x=kx, y=ky)


@pytest.mark.parametrize("condition", [
    {}, {"population": 0.6e9}, {"delta": 0.01}, {"delta": -0.01, "population": 0.6e9},
    {"scale": (1.01, 0.99)},
])
def test_linear_pulse_equals_tracking(short_cfg, condition):
    m = Machine(short_cfg.replace(structure_offset_rms=0.0), seed=5)
    corrected_state(m)
    if "population" in condition:
        m.set_bunch_population(condition["population"])
    if "delta" in condition:
        m.set_energy_offset(condition["delta"])
    if "scale" in condition:
        m.set_quad_scaling(*condition["scale"])
    m.pulse()  # the first pulse of a new state may be tracked: it becomes the loss-free reference
    m.set_corrector_kicks(y=m.corrector_kicks()[1] + 1e-7)  # new kicks reuse the same responses
    lin2 = m.pulse()
    trk2 = m.pulse(force_tracking=True)
    assert not lin2.tracked, "a small kick change from a loss-free state must come from the linear model"
    assert trk2.tracked
    scale = np.max(np.abs(trk2.bpm_y))
    assert np.max(np.abs(lin2.bpm_y - trk2.bpm_y)) < 1e-9 * scale
    assert np.max(np.abs(lin2.bpm_x - trk2.bpm_x)) < 1e-9 * np.max(np.abs(trk2.bpm_x))
    assert lin2.truth.emittance_y == pytest.approx(trk2.truth.emittance_y, rel=1e-9)
    assert lin2.truth.emittance_x == pytest.approx(trk2.truth.emittance_x, rel=1e-9)


def test_partial_read_matches_full_read(short_cfg):
    m = Machine(short_cfg, seed=2)
    full = m.pulse(force_tracking=True)
    part = m.pulse(force_tracking=True, upto_bpm=40)
    assert np.array_equal(part.bpm_y[:41], full.bpm_y[:41])
    assert np.all(np.isnan(part.bpm_y[41:])) and not part.valid[41:].any()


@pytest.mark.parametrize("call, message", [
    (lambda m: m.set_corrector_kicks(y=np.full(m.n_correctors, np.nan)), "NaN"),
    (lambda m: m.set_corrector_kicks(y=np.zeros(3)), "expected"),
    (lambda m: m.set_corrector_kicks(y=np.full(m.n_correctors, 1.0)), "limit"),
    (lambda m: m.set_corrector_kicks(y=[1e-6], indices=[10 ** 6]), "out of range"),
    (lambda m: m.set_bunch_population(-1e9), "population"),
    (lambda m: m.set_bunch_population(float("inf")), "population"),
    (lambda m: m.set_energy_offset(0.5), "energy offset"),
    (lambda m: m.set_energy_offset(0.01, mode="sideways"), "mode"),
    (lambda m: m.set_quad_scaling(float("nan"), 1.0), "scaling"),
    (lambda m: m.set_quad_scaling(3.0, 1.0), "scaling"),
])
def test_bad_settings_are_rejected_and_change_nothing(short_cfg, call, message):
    m = Machine(short_cfg, seed=1)
    m.set_corrector_kicks(y=np.full(m.n_correctors, 1e-6))
    before = (m.corrector_kicks(), m.condition, m.settings_revision)
    with pytest.raises(SettingError, match=message):
        call(m)
    after = (m.corrector_kicks(), m.condition, m.settings_revision)
    assert np.array_equal(before[0][0], after[0][0]) and np.array_equal(before[0][1], after[0][1])
    assert before[1:] == after[1:]


def test_named_partial_update(short_cfg):
    m = Machine(short_cfg, seed=1)
    m.set_corrector_kicks(y=[2e-6, -3e-6], indices=[4, 7])
    ky = m.corrector_kicks()[1]
    assert ky[4] == 2e-6 and ky[7] == -3e-6 and np.count_nonzero(ky) == 2


def test_bpm_noise_has_the_resolution_and_is_fresh_each_pulse(short_cfg):
    m = Machine(short_cfg.replace(bpm_resolution=1e-6), seed=1)
    a, b = m.pulse(), m.pulse()
    assert a.pulse_id + 1 == b.pulse_id
    d = (a.bpm_y - b.bpm_y) / np.sqrt(2)
    assert np.std(d) == pytest.approx(1e-6, rel=0.15)
    assert np.allclose(a.truth.centroid_y, b.truth.centroid_y)


def test_beam_loss_makes_readings_invalid(short_cfg):
    m = Machine(short_cfg.replace(corrector_limit=1e-2), seed=1)
    m.set_corrector_kicks(y=np.r_[2e-3, np.zeros(m.n_correctors - 1)])
    p = m.pulse()
    assert p.tracked
    assert not p.valid[-1] and np.isnan(p.bpm_y[-1])
    assert p.truth.transmission[-1] < 0.5


def test_same_seed_same_machine_other_seed_other_machine(short_cfg):
    a, b, c = Machine(short_cfg, seed=7), Machine(short_cfg, seed=7), Machine(short_cfg, seed=8)
    assert np.array_equal(a.misalignment.struct_dy, b.misalignment.struct_dy)
    assert np.array_equal(a.pulse().bpm_y, b.pulse().bpm_y)
    assert not np.array_equal(a.misalignment.quad_dy, c.misalignment.quad_dy)
    rms = np.std(np.concatenate([a.misalignment.quad_dy, a.misalignment.struct_dy, a.misalignment.bpm_dy]))
    assert rms == pytest.approx(10e-6, rel=0.1)


@pytest.mark.parametrize("ext", [".npz", ".json"])
def test_misalignment_file_round_trip(short_cfg, tmp_path, ext):
    a = Machine(short_cfg, seed=3)
    path = str(tmp_path / f"mis{ext}")
    a.misalignment.save(path)
    b = Machine(short_cfg, misalignment=path)
    assert np.array_equal(a.pulse().bpm_y, b.pulse().bpm_y)
    bad = str(tmp_path / "bad.json")
    with open(path.replace(ext, ".json") if ext == ".json" else bad, "w") as fh:
        json.dump({"quad_dx": [0.0]}, fh)
    with pytest.raises(ValueError):
        Misalignment.load(bad if ext == ".npz" else path, b.lattice)


@pytest.mark.parametrize("ext", [".json", ".csv"])
def test_export_round_trip(short_cfg, tmp_path, ext):
    m = Machine(short_cfg, seed=3)
    files = export_machine(m, str(tmp_path / f"machine{ext}"))
    if ext == ".json":
        doc = json.load(open(files[0]))
        rows, beam = doc["elements"], doc["beam"]
    else:
        import csv
        rows = list(csv.DictReader(open(files[0])))
        beam = list(csv.DictReader(open(files[1])))
    off = rebuild_offsets(rows)
    assert np.allclose(off["quadrupole_dy"], m.misalignment.quad_dy)
    assert np.allclose(off["structure_dx"], m.misalignment.struct_dx)
    assert np.allclose(off["bpm_dy"], m.misalignment.bpm_dy)
    assert len(rows) == m.lattice.element_type.size
    assert sum(float(b["weight"]) for b in beam) == pytest.approx(1.0)
    s_end = np.array([float(r["s_end"]) for r in rows])
    assert s_end[-1] == pytest.approx(m.lattice.length)


def test_linear_pulses_never_hide_a_loss(short_cfg):
    """Random kick states, some close to or beyond beam loss: a pulse from the
    linear model equals tracking exactly, and every lossy state is tracked."""
    m = Machine(short_cfg.replace(corrector_limit=1e-2), seed=2)
    corrected_state(m)  # a steered machine: loss-free
    base = m.corrector_kicks()[1]
    rng = np.random.default_rng(7)
    kinds = {"linear": 0, "lossy": 0}
    for amp in (1e-7, 1e-6, 1e-5, 3e-5, 1e-4, 3e-4):
        for _ in range(4):
            m.set_corrector_kicks(y=base + rng.normal(0.0, amp, m.n_correctors))
            p = m.pulse()
            t = m.pulse(force_tracking=True)
            assert np.array_equal(p.valid, t.valid)
            assert np.allclose(p.bpm_y[p.valid], t.bpm_y[t.valid], rtol=1e-9, atol=1e-15)
            if np.min(t.truth.transmission) < 1.0 - 1e-9:
                kinds["lossy"] += 1
                assert p.tracked, "a pulse that loses charge must be tracked"
            if not p.tracked:
                kinds["linear"] += 1
    assert kinds["linear"] > 0 and kinds["lossy"] > 0, kinds


def test_unchanged_settings_repeat_the_physics_with_fresh_noise(short_cfg):
    """A pulse under the settings of the last one reuses its noise-free result
    (deterministic physics; a lossy uncorrected machine, tracked, then pulses
    as fast as a corrected one): same truth, new noise, exact readings; any
    setting change computes afresh."""
    m = Machine(short_cfg.replace(bpm_resolution=1e-6), seed=3)
    m.set_corrector_kicks(y=np.full(m.n_correctors, 9e-5))  # loses beam: every pulse tracked
    first = m.pulse()
    assert first.tracked and not first.valid.all()
    again = m.pulse()
    ref = m.pulse(force_tracking=True)  # the reference, never from the repeat
    assert again.truth.emittance_y == ref.truth.emittance_y == first.truth.emittance_y
    np.testing.assert_array_equal(again.truth.centroid_y, ref.truth.centroid_y)
    np.testing.assert_array_equal(again.valid, ref.valid)
    ok = again.valid
    assert not np.array_equal(again.bpm_y[ok], first.bpm_y[ok])  # fresh noise
    assert np.std(again.bpm_y[ok] - again.truth.centroid_y[ok] + m.misalignment.bpm_dy[ok]) < 3e-6
    again.truth.centroid_y[:] = 0.0  # a consumer's change does not leak into the next pulse
    assert np.array_equal(m.pulse().truth.centroid_y, ref.truth.centroid_y)
    m.set_corrector_kicks(y=np.zeros(m.n_correctors))
    assert m.pulse().truth.emittance_y != first.truth.emittance_y


def test_resumed_tracking_equals_a_full_track_to_the_bit(short_cfg):
    """A tracked pulse starts from the last checkpoint upstream of the first
    changed kick (tracking.Tracker.track_resumed): the same bits as tracking
    the whole line (force_tracking), for changes anywhere, on a lossy machine."""
    m = Machine(short_cfg.replace(bpm_resolution=0.0), seed=3)
    n = m.n_correctors
    ky = np.full(n, 9e-5)  # loses beam: every pulse tracked
    rng = np.random.default_rng(0)
    for q in [n - 1, n // 2, 0, n // 3, n // 3 + 1, n - 5]:
        ky[q:q + 3] = rng.uniform(-9e-5, 9e-5, ky[q:q + 3].size)
        m.set_corrector_kicks(x=np.full(n, 1e-6) if q == 0 else None, y=ky)
        p = m.pulse()
        ref = m.pulse(force_tracking=True)
        assert p.tracked and not p.valid.all()
        for a, b in [(p.bpm_y, ref.bpm_y), (p.bpm_x, ref.bpm_x), (p.truth.transmission, ref.truth.transmission)]:
            np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal([p.truth.emittance_x, p.truth.emittance_y],
                                      [ref.truth.emittance_x, ref.truth.emittance_y])
    assert m.conditions.resume(m.condition).states[0] is not None  # the short line has checkpoints


def test_resumed_partial_tracking_equals_a_partial_track_to_the_bit(short_cfg):
    """A tracked pulse read to a BPM (upto_bpm, as a correction window reads)
    resumes from the checkpoints of the last track under its condition, full
    or partial, and leaves its own as far as it reached: the same bits as a
    partial track from the start (force_tracking), for reads shorter and
    longer than the last one and kick changes up- and downstream of them."""
    m = Machine(short_cfg.replace(bpm_resolution=0.0), seed=3)
    n, nb = m.n_correctors, m.n_bpms
    ky = np.full(n, 9e-5)  # loses beam: every pulse tracked
    rng = np.random.default_rng(1)
    cases = [(n // 2, nb - 1), (n // 2 + 2, nb // 2), (0, nb // 3), (n - 5, nb - 10), (n // 3, nb - 1),
             (n // 3 + 1, 47), (n // 4, 48), (n - 3, nb // 2)]
    for q, upto in cases:
        ky[q:q + 3] = rng.uniform(-9e-5, 9e-5, ky[q:q + 3].size)
        m.set_corrector_kicks(y=ky)
        p = m.pulse(upto_bpm=upto)
        ref = m.pulse(force_tracking=True, upto_bpm=upto)
        assert p.tracked
        for a, b in [(p.bpm_y, ref.bpm_y), (p.bpm_x, ref.bpm_x), (p.truth.transmission, ref.truth.transmission)]:
            np.testing.assert_array_equal(a, b)
        assert np.isnan(p.bpm_y[upto + 1:]).all() and not np.isnan(p.bpm_y[:upto + 1]).all()
    states = m.conditions.resume(m.condition).states
    assert states[0] is not None and states[-1] is None  # the last read (nb // 2) passed only the first
    full = m.pulse()  # a full track resumed from a partial one's checkpoints
    np.testing.assert_array_equal(full.bpm_y, m.pulse(force_tracking=True).bpm_y)


def test_final_truth_emittance_resumed_equals_a_full_track_to_the_bit(short_cfg):
    """The truth after a correction window (studies): a track resumed from the
    previous one's checkpoints, with the condition's beam matrices, gives the
    bits of a full track's final bunch, for kick changes up- and downstream and
    a change of condition."""
    from clic_vacc.engine import kernels

    def full_track(m):
        _, fin = m.track_truth()
        return (kernels.projected_emittance(fin.weight, fin.energy, fin.x, fin.xp, fin.sigx),
                kernels.projected_emittance(fin.weight, fin.energy, fin.y, fin.yp, fin.sigy))

    m = Machine(short_cfg, seed=4)
    corrected_state(m)
    n = m.n_correctors
    ky = m.corrector_kicks()[1].copy()
    rng = np.random.default_rng(2)
    resume = None
    for q in (n // 2, n - 4, n // 5, n // 2 + 3):
        ky[q:q + 2] += rng.uniform(-2e-6, 2e-6, 2)
        m.set_corrector_kicks(y=ky)
        ex, ey, resume = m.final_truth_emittance(resume)
        assert (ex, ey) == full_track(m) and resume is not None
    m.set_bunch_population(0.1 * m.condition.population)
    ex, ey, resume = m.final_truth_emittance(resume)  # another condition: its own beam matrices
    assert (ex, ey) == full_track(m)


def _pulses_match(a, b):
    return (np.array_equal(a.bpm_x, b.bpm_x, equal_nan=True) and np.array_equal(a.bpm_y, b.bpm_y, equal_nan=True)
            and np.array_equal(a.valid, b.valid) and a.tracked == b.tracked and a.condition == b.condition
            and np.array_equal(a.truth.emittance_y, b.truth.emittance_y, equal_nan=True)
            and np.array_equal(a.truth.centroid_x, b.truth.centroid_x))


@pytest.mark.parametrize("population_jitter", [0.0, 0.01])
def test_deferred_pulses_have_the_bits_of_pulses_made_one_by_one(population_jitter):
    """Machine.pulse(defer=True) + flush (the in-process interface's blocks, batched matrix
    products) gives every pulse the bits it has when made alone: a moving machine with every
    operational error, a test pattern, kick changes inside a block, a partial read; with
    population jitter the pulses are tracked and the two kinds mix in one block."""
    from clic_vacc.engine.profiles import load_profile
    from clic_vacc.engine.test_pattern import TestBeam, TestPattern

    prof = dict(load_profile("operational"), bunch_population_jitter=population_jitter, energy_jitter=0.0)

    def make():
        m = Machine(load_machine_config("A", final_energy=20e9, **prof), seed=3)
        m.set_test_pattern(TestPattern(every=4, tests=(TestBeam(charge_ratio=0.1),)))
        return m

    one, block = make(), make()
    rng = np.random.default_rng(0)
    made_one, made_block = [], []
    for blk in range(12):
        upto = 40 if blk == 5 else None
        for i in range(9):
            if i == 4 and blk % 4 == 1:  # a kick change inside the block
                k = rng.standard_normal(one.n_correctors) * 2e-7
                one.set_corrector_kicks(k, -k)
                block.set_corrector_kicks(k, -k)
            made_one.append(one.pulse(upto_bpm=upto))
            made_block.append(block.pulse(upto_bpm=upto, defer=True))
            assert made_block[-1].bpm_x is None  # not read yet
        block.flush()
    assert all(_pulses_match(a, b) for a, b in zip(made_one, made_block))
    tracked = sum(p.tracked for p in made_one)
    assert (tracked == 0) if population_jitter == 0.0 else (tracked > 0)
    assert sum(p.condition != one.condition for p in made_one) > 10  # test pulses among them


def test_a_deferred_block_interrupted_in_its_flush_loses_no_pulse_and_makes_none_twice(monkeypatch):
    """Machine.flush that raises (a watcher's error, or in the batched products) leaves the pulses
    not read yet deferred: the next flush reads them, in order, with the bits and the BPM noise
    they have when made one by one, and every watcher sees every pulse once."""
    from clic_vacc.engine import machine as machine_module

    cfg = load_machine_config("A", final_energy=20e9, ground_motion_atl=1e-16)

    class Fault(Exception):
        pass

    def make():
        m = Machine(cfg, seed=2)
        seen = []

        def watch(p):
            seen.append(p.pulse_id)
            if p.pulse_id in (3, 9):
                raise Fault(p.pulse_id)
        m.watchers.append(watch)
        return m, seen

    one, seen_one = make()
    made_one = []
    for _ in range(12):
        try:
            made_one.append(one.pulse())
        except Fault:
            made_one.append(one._pulse_id)  # the pulse is made and read; only its watcher failed
    made_one[2] = made_one[8] = None

    block, seen_block = make()
    made_block = [block.pulse(defer=True) for _ in range(6)]
    with pytest.raises(Fault):
        block.flush()  # pulse 3's watcher
    assert made_block[3].bpm_x is None  # not read yet, still deferred
    block.flush()
    real = machine_module.resolve_pending
    calls = []

    def failing_once(items):
        calls.append(len(items))
        if len(calls) == 1:
            raise Fault("products")
        return real(items)
    monkeypatch.setattr(machine_module, "resolve_pending", failing_once)
    made_block += [block.pulse(defer=True) for _ in range(6)]
    with pytest.raises(Fault):
        block.flush()  # in the products: nothing read
    assert all(p.bpm_x is None for p in made_block[6:])
    with pytest.raises(Fault):
        block.flush()  # pulse 9's watcher
    block.flush()
    assert calls[0] > 0  # the moving machine's linear pulses were batched
    assert seen_block == seen_one == list(range(1, 13))
    for i, (a, b) in enumerate(zip(made_one, made_block)):
        if a is not None:
            assert _pulses_match(a, b), i
    assert block.flush() is None and not block._deferred


def test_a_deferred_pulse_keeps_of_its_offsets_only_the_bpm_ones():
    """A block of deferred pulses holds each pulse's BPM offsets for its readings and truth, not
    its quadrupole and structure offsets (full A: 2 x 6850 structures beside 2 x 1712 BPMs a pulse,
    a few hundred MB for a 2000-pulse block), and still has the bits of pulses made one by one."""
    from clic_vacc.engine.pulse import PendingLinear

    cfg = load_machine_config("A", final_energy=20e9, ground_motion_atl=1e-16)
    one, block = Machine(cfg, seed=2), Machine(cfg, seed=2)
    made_one = [one.pulse() for _ in range(5)]
    made_block = [block.pulse(defer=True) for _ in range(5)]
    pending = [r for _, r, _ in block._deferred if isinstance(r, PendingLinear)]
    assert len(pending) == 5
    nb, ns = block.n_bpms, block.lattice.n_structures
    assert ns != nb
    for it in pending:  # the offsets of the pulse's moment: the BPMs' only
        assert [a.size for a in it.mis] == [nb, nb]
    block.flush()
    assert all(_pulses_match(a, b) for a, b in zip(made_one, made_block))
