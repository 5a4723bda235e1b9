"""Operational errors (engine/imperfections.py) on a short machine A (cut at 20 GeV).

Each error's effect is checked against what it is defined to do: the BPM
gain scales a reading by exactly (1 + g), a calibration error scales the
applied kick, the BPM drift is a random walk of the stated rms, an
incoming-jitter pulse from the linear model equals tracking the offset
bunch, a population/energy-jittered pulse equals tracking at its own
condition. Zero errors leave machine A bit-identical (digests of the code
before the error models), the streams are independent, bad values are
rejected.
"""
import dataclasses
import hashlib

import numpy as np
import pytest

from clic_vacc.control.in_process import InProcessMachine
from clic_vacc.correction.loop import run_correction
from clic_vacc.correction.settings import CorrectionSettings
from clic_vacc.engine.config import ConfigError, load_machine_config
from clic_vacc.engine.ground_motion import PULSE_RATE
from clic_vacc.engine.imperfections import injection_beam_sizes
from clic_vacc.engine.machine import Machine
from clic_vacc.engine.misalignment import Misalignment
from clic_vacc.engine.profiles import load_profile
from clic_vacc.engine.pulse import final_emittance

SHORT = dict(final_energy=20e9)


def short(seed=1, **errors):
    return Machine(load_machine_config("A", **SHORT, **errors), seed=seed, bpm_resolution=0.0)


def kicks(m, rms=1e-6, seed=3):
    rng = np.random.default_rng(seed)
    return rng.normal(0, rms, m.n_correctors), rng.normal(0, rms, m.n_correctors)


# digests of the code without error models, computed on the platform named: the kernel's floating point
# is compiled for the host CPU, so elsewhere the in-process comparison checks it. First computed on 15ff12a
# (before the error models); recomputed once after the beam-loading compensation was made exact at the
# design population (RF amplitude 1 exactly instead of 1 - 4e-16, suite2 6a66bf2): that change alone moved
# the last bits (the short-A DW final emittance by 4e-15 relative), the error models changed none
DIGEST_PLATFORM = ("x86_64", "znver3", "0.68.1", "2.4.6")  # machine, LLVM host CPU, numba, numpy
DIGEST_A_PULSES = "7f6a4428f847fe727c11b135f253821887ed3a42a052becde8c2c6a37b1b64b3"
DIGEST_SHORT_A_DW = "16d298892d5845a2b1db23a031f96736a0c58962ff117214f191bc4f64c21416"


def _platform():
    import platform

    import llvmlite.binding
    import numba

    return platform.machine(), llvmlite.binding.get_host_cpu_name(), numba.__version__, np.__version__


def _six_pulses(m, pulse):
    h = hashlib.sha256()
    rng = np.random.default_rng(3)
    for i in range(6):
        if i == 2:
            m.set_corrector_kicks(rng.normal(0, 1e-6, m.n_correctors), rng.normal(0, 1e-6, m.n_correctors))
        if i == 4:
            m.set_bunch_population(0.1 * m.cfg.bunch_population)
        p = pulse(m)
        for a in (p.bpm_x, p.bpm_y, p.truth.centroid_x, p.truth.centroid_y, [p.truth.emittance_x, p.truth.emittance_y]):
            h.update(np.asarray(a, float).tobytes())
    return h.hexdigest()


class _NoErrorLayer:
    """The errors layer as identity: Machine.pulse then runs the path of before the error models."""

    gradient_errors = None

    def next_pulse(self, c):
        return None

    def applied_kicks(self, kx, ky):
        return kx, ky

    def read(self, bx, by, drift=None):
        return bx, by

    def drift_now(self):
        return None


def _without_error_layer(m):
    m.errors = _NoErrorLayer()
    return m


def test_zero_errors_leave_machine_a_bit_identical():
    """Six pulses of machine A (kicks set, then the N/10 test beam) and one DW
    correction of a short A with noise: the same bits as before the error
    models (their digests, on the platform they were made on), and the same
    bits as with the errors layer replaced by identity (any platform)."""
    digest = _six_pulses(Machine("A", seed=1), lambda m: m.pulse())
    assert digest == _six_pulses(_without_error_layer(Machine("A", seed=1)), lambda m: m.pulse())
    m = Machine(load_machine_config("A", final_energy=15e9), seed=4)
    res = run_correction(InProcessMachine(m), CorrectionSettings(pulses=2))
    t = m.pulse().truth
    h = hashlib.sha256(res.kicks_x.tobytes() + res.kicks_y.tobytes()
                       + np.array([t.emittance_x, t.emittance_y, res.pulses_used], float).tobytes())
    if _platform() == DIGEST_PLATFORM:
        assert digest == DIGEST_A_PULSES and h.hexdigest() == DIGEST_SHORT_A_DW


def test_bad_error_levels_are_rejected():
    for key in ("incoming_jitter_position", "incoming_jitter_angle", "bunch_population_jitter", "energy_jitter",
                "bpm_scale_error_rms", "bpm_offset_drift", "corrector_calibration_error_rms",
                "quadrupole_gradient_error_rms"):
        for bad in (-0.01, float("nan"), float("inf"), "0.1"):
            with pytest.raises(ConfigError, match=key):
                load_machine_config("A", **{key: bad})


def test_bpm_gain_scales_readings_by_exactly_one_plus_g():
    ref, m = short(), short(bpm_scale_error_rms=0.05)
    g = np.concatenate([m.errors.bpm_gain_x, m.errors.bpm_gain_y])
    assert abs(np.std(g) / 0.05 - 1) < 4 / np.sqrt(2 * g.size) and abs(np.mean(g)) < 0.05 * 4 / np.sqrt(g.size)
    for mm in (ref, m):
        mm.set_corrector_kicks(*kicks(mm))
    p, q = ref.pulse(), m.pulse()
    assert np.array_equal((1 + m.errors.bpm_gain_x) * p.bpm_x, q.bpm_x)
    assert np.array_equal((1 + m.errors.bpm_gain_y) * p.bpm_y, q.bpm_y)
    assert np.array_equal(p.truth.centroid_y, q.truth.centroid_y)  # the truth has no gain
    assert not np.array_equal(p.bpm_y, q.bpm_y)


def test_calibration_scales_the_applied_kick_and_the_readback_shows_the_set_one():
    ref, m = short(), short(corrector_calibration_error_rms=0.02)
    c = m.errors.calibration_y
    all_c = np.concatenate([m.errors.calibration_x, c])
    assert abs(np.std(all_c) / 0.02 - 1) < 4 / np.sqrt(2 * all_c.size)  # 4 standard errors of an rms
    kx, ky = kicks(m)
    m.set_corrector_kicks(kx, ky)
    ref.set_corrector_kicks(kx * (1 + m.errors.calibration_x), ky * (1 + c))
    p, q = ref.pulse(), m.pulse()
    assert np.array_equal(p.bpm_y, q.bpm_y) and np.array_equal(p.bpm_x, q.bpm_x)
    assert p.truth.emittance_y == q.truth.emittance_y
    sx, sy = m.corrector_kicks()
    assert np.array_equal(sx, kx) and np.array_equal(sy, ky)


def test_bpm_offset_drift_is_a_random_walk_of_the_stated_rms():
    d = 1e-6  # [m/s^0.5]
    ref, m = short(), short(bpm_offset_drift=d)
    for n in range(1, 101):
        p, q = ref.pulse(), m.pulse()
        if n in (1, 25, 100):
            drift = np.concatenate([p.bpm_x - q.bpm_x, p.bpm_y - q.bpm_y])
            expected = d * np.sqrt(n / PULSE_RATE)
            rms = np.sqrt(np.mean(drift ** 2))  # about zero: a walk from the surveyed offsets
            assert abs(rms / expected - 1) < 4 / np.sqrt(2 * drift.size), n
            assert np.array_equal(q.bpm_x, p.bpm_x - m.errors.drift_x)
    assert np.array_equal(p.truth.centroid_x, q.truth.centroid_x)


def test_incoming_jitter_statistics_and_independent_streams():
    m = short(incoming_jitter_position=0.3, incoming_jitter_angle=0.1)
    sizes = injection_beam_sizes(m.cfg, m.lattice)
    offsets = []
    for _ in range(300):
        m.errors.next_pulse(m.condition)
        offsets.append(m.errors.last_beam.offset / sizes)
    r = np.std(offsets, axis=0) / np.array([0.3, 0.1, 0.3, 0.1])
    assert np.all(np.abs(r - 1) < 0.15), r
    # another error on, or another level, does not change these draws
    other = short(incoming_jitter_position=0.6, incoming_jitter_angle=0.1, bpm_scale_error_rms=0.05,
                  bunch_population_jitter=0.01)
    other.errors.next_pulse(other.condition)
    assert np.array_equal(other.errors.last_beam.offset[1::2] / sizes[1::2], offsets[0][1::2])
    assert np.allclose(other.errors.last_beam.offset[::2] / sizes[::2], 2 * offsets[0][::2], rtol=1e-15)
    assert np.array_equal(other.errors.bpm_gain_y, short(bpm_scale_error_rms=0.05).errors.bpm_gain_y)


def _tracked_truth(m, lon, e0, kx, ky, offset):
    out, fin, _ = m.tracker.track(lon, e0, kx, ky, m.misalignment, initial=offset)
    ex, ey = final_emittance(fin.weight, fin.energy, np.stack([fin.x, fin.xp], 1), np.stack([fin.y, fin.yp], 1),
                             fin.sigx, fin.sigy)
    return out, ex, ey


def test_incoming_jitter_pulse_equals_tracking_the_offset_bunch():
    """Large jitter (1 beam size) so the check is not trivially met: a linear
    pulse's readings and final emittance equal a track of the offset bunch."""
    # the aligned machine with kicks: an uncorrected misaligned one comes too close to the iris for the bound
    m = short(None, incoming_jitter_position=1.0, incoming_jitter_angle=1.0)
    kx, ky = kicks(m, 2e-7)
    m.set_corrector_kicks(kx, ky)
    m.pulse()  # the first may be tracked (the linear model's reference)
    for _ in range(3):
        p = m.pulse()
        assert not p.tracked
        offset = m.errors.last_beam.offset
        lon, e0 = m.conditions.longitudinal(m.condition)
        out, ex, ey = _tracked_truth(m, lon, e0, kx, ky, offset)
        scale = np.max(np.abs(out.y))
        assert np.max(np.abs(p.bpm_y - out.y)) < 1e-9 * scale and np.max(np.abs(p.bpm_x - out.x)) < 1e-9 * scale
        assert abs(p.truth.emittance_y / ey - 1) < 1e-9 and abs(p.truth.emittance_x / ex - 1) < 1e-9
    # the jitter moves the orbit by far more than the rounding
    still = short(None)
    still.set_corrector_kicks(kx, ky)
    assert np.max(np.abs(still.pulse().bpm_y - p.bpm_y)) > 1e-3 * scale
    # a tracked pulse starts with the offset bunch too
    q = m.pulse(force_tracking=True)
    out, ex, ey = _tracked_truth(m, lon, e0, kx, ky, m.errors.last_beam.offset)
    assert q.tracked and np.array_equal(q.bpm_y, out.y) and q.truth.emittance_y == ey


def test_population_and_energy_jitter_pulses_are_tracked_at_their_own_condition():
    m = short(bunch_population_jitter=0.02, energy_jitter=1e-3)
    kx, ky = kicks(m)
    m.set_corrector_kicks(kx, ky)
    factors = []
    for _ in range(3):
        p = m.pulse()
        beam = m.errors.last_beam
        assert p.tracked and p.condition == m.condition  # the state shows the set condition
        lon, e0 = m.tracker.longitudinal(dataclasses.replace(m.condition, population=beam.condition.population))
        out, ex, ey = _tracked_truth(m, lon, e0 * beam.energy_factor, kx, ky, None)
        assert np.array_equal(p.bpm_y, out.y) and p.truth.emittance_y == ey
        factors.append((beam.condition.population / m.cfg.bunch_population - 1, beam.energy_factor - 1))
    assert len({f for f in factors}) == 3
    f = np.array([(m.errors.next_pulse(m.condition).condition.population / m.cfg.bunch_population - 1,
                   m.errors.last_beam.energy_factor - 1) for _ in range(400)])
    r = np.std(f, axis=0) / np.array([0.02, 1e-3])
    assert np.all(np.abs(r - 1) < 0.12), r


def test_operational_profile_runs_the_machine():
    over = load_profile("operational")
    m = Machine(load_machine_config("A", **SHORT, **over), seed=2)
    assert m.errors.per_pulse_beam and m.errors.bpm_gain_x is not None and m.errors.calibration_x is not None
    p, q = m.pulse(), m.pulse()
    assert np.all(np.isfinite(p.bpm_y)) and np.isfinite(q.truth.emittance_y)
    assert not np.array_equal(p.truth.centroid_y, q.truth.centroid_y)  # the beam jitters
    assert isinstance(m.misalignment, Misalignment)


def test_profile_and_overrides_in_the_machine_document():
    """What linac_sim publishes as its configuration: the profile's entries
    with their provenance, then the overrides; the machine runs with them."""
    import yaml

    from clic_vacc.engine.config import parse_machine_document, resolve_machine_file
    from clic_vacc.engine.profiles import apply_to_document, profile_provenance

    with open(resolve_machine_file("A"), encoding="utf-8") as fh:
        doc = yaml.safe_load(fh)
    out = apply_to_document(doc, "operational", {"incoming_jitter_position": 0.3}, "a test")
    cfg = parse_machine_document(out, final_energy=20e9)
    assert cfg.incoming_jitter_position == 0.3 and out["parameters"]["incoming_jitter_position"]["why"] == "set by a test"
    assert out["parameters"]["bpm_scale_error_rms"] == profile_provenance("operational")["bpm_scale_error_rms"]
    assert cfg.bpm_scale_error_rms == load_profile("operational")["bpm_scale_error_rms"] > 0
    assert doc["parameters"]["bpm_scale_error_rms"]["value"] == 0.0  # the file's document is left alone
    noisy = parse_machine_document(apply_to_document(doc, "operational:noisy"))
    assert noisy.ground_motion_atl == load_profile("operational", "noisy")["ground_motion_atl"]
    for bad, text in (({"energy_jitter": -1.0}, "energy_jitter"), ({"nope": 1.0}, "nope")):
        with pytest.raises(ConfigError, match=text):
            parse_machine_document(apply_to_document(doc, "", bad))
    with pytest.raises(ConfigError, match="no profile"):
        apply_to_document(doc, "nope")


def test_study_and_correct_take_a_profile_and_one_error_at_a_level():
    from clic_vacc.cli import _machine_overrides, build_parser
    from clic_vacc.studies.study import make_tasks

    parser = build_parser()
    args = parser.parse_args(["study", "--profile", "operational", "--set", '{"energy_jitter": 0.0}'])
    over = _machine_overrides(args)
    assert over == {**load_profile("operational"), "energy_jitter": 0.0}
    one = _machine_overrides(parser.parse_args(["correct", "--set", '{"incoming_jitter_position": 0.1}']))
    assert one == {"incoming_jitter_position": 0.1}
    keys = {make_tasks(["A"], ["DW"], [1], [1e-7], machine_overrides=o)[0].key for o in ({}, one, over)}
    assert len(keys) == 3  # the error level is part of the resume key
    with pytest.raises(ConfigError, match="no profile"):
        _machine_overrides(parser.parse_args(["correct", "--profile", "nope"]))


def test_gradient_errors_scale_every_quadrupole_and_the_responses_are_the_machines_own():
    from clic_vacc.engine import model_cache
    from clic_vacc.engine.optics import chain_strengths

    ref, m = short(), short(quadrupole_gradient_error_rms=1e-3)
    e = m.errors.gradient_errors
    assert e.shape == (m.n_correctors,) and abs(np.std(e) / 1e-3 - 1) < 4 / np.sqrt(2 * e.size)
    lon, e0 = m.conditions.longitudinal(m.condition)
    assert np.array_equal(lon.quad_strength, chain_strengths(m.lattice, 1.0, 1.0) * (1 + e))
    lon0, e00 = ref.conditions.longitudinal(ref.condition)
    assert model_cache.response_key(m.tracker, lon, e0) != model_cache.response_key(ref.tracker, lon0, e00)
    kx, ky = kicks(m, 2e-7)
    for mm in (ref, m):
        mm.set_corrector_kicks(kx, ky)
        mm.pulse()
    p, q = ref.pulse(), m.pulse()
    assert not q.tracked
    out, _, _ = m.tracker.track(lon, e0, kx, ky, m.misalignment)
    assert np.max(np.abs(q.bpm_y - out.y)) < 1e-9 * np.max(np.abs(out.y))  # linear pulse = tracking
    assert np.max(np.abs(q.bpm_y - p.bpm_y)) > 1e-6 * np.max(np.abs(p.bpm_y))  # the optics changed
