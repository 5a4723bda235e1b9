"""The derivative model of population and energy jitter (engine/jitter_model.py)
against exact tracking of the same pulses: static and moving machines, with
kick changes as a feedback makes them, on the short linac."""
from __future__ import annotations

import numpy as np
import pytest

from clic_vacc.control.settings import SettingError
from clic_vacc.engine.config import load_machine_config
from clic_vacc.engine.machine import Machine
from clic_vacc.engine.profiles import load_profile
from clic_vacc.engine.pulse import noise_free_pulse

SHORT = dict(final_energy=20e9)
MOVING = ("ground_motion_atl", "quadrupole_vibration_rms", "bpm_offset_drift")


@pytest.fixture(scope="module")
def corrected_kicks():
    """A DW-corrected short machine's kicks (seed 1): the study's starting state."""
    from clic_vacc.control.in_process import InProcessMachine
    from clic_vacc.correction.loop import run_correction
    from clic_vacc.correction.settings import CorrectionSettings

    st = Machine(load_machine_config("A", **SHORT), seed=1)
    dw = run_correction(InProcessMachine(st), CorrectionSettings(method="DW"))
    return np.asarray(dw.kicks_x), np.asarray(dw.kicks_y)


def _machine(kicks, moving: bool, mode: str = "derivative", **extra):
    prof = load_profile("operational")
    if not moving:
        prof = {k: v for k, v in prof.items() if k not in MOVING}
    m = Machine(load_machine_config("A", **dict(prof, **SHORT, **extra)), seed=1, longitudinal_jitter=mode)
    m.set_corrector_kicks(*kicks)
    return m


def _exact(m, p):
    """The same pulse tracked exactly: its own condition, the offsets of now, its incoming beam."""
    kx, ky = m.errors.applied_kicks(m._kx, m._ky)
    (_, _, _, truth, _), _ = noise_free_pulse(m.tracker, m.conditions, m.current_misalignment(), p.condition,
                                              kx, ky, None, m.n_bpms, False, True, m.errors.last_beam)
    return truth


@pytest.mark.parametrize("moving", [False, True])
def test_derivative_pulses_agree_with_tracking(corrected_kicks, moving):
    """Every 40th of 800 pulses checked against its exact track: the centroids within the
    model's stated budget (jitter_model.FRACTION of the BPM resolution, an error that adds
    0.5 % to the BPM noise in quadrature), the emittance within 0.5 %; and the pulses are taken
    from the model (not tracked), which is the point of it."""
    from clic_vacc.engine import jitter_model as jm

    m = _machine(corrected_kicks, moving)
    rng = np.random.default_rng(3)
    worst_c, worst_e, from_model = 0.0, 0.0, 0
    for i in range(1, 801):
        if i % 100 == 50:  # a feedback step: small kick changes everywhere
            m.set_corrector_kicks(m._kx + rng.normal(0, 2e-9, m.n_correctors),
                                  m._ky + rng.normal(0, 2e-9, m.n_correctors))
        p = m.pulse()
        if i % 40 == 0:
            truth = _exact(m, p)
            worst_c = max(worst_c, float(np.max(np.abs(truth.centroid_y - p.truth.centroid_y))),
                          float(np.max(np.abs(truth.centroid_x - p.truth.centroid_x))))
            worst_e = max(worst_e, abs(truth.emittance_y / p.truth.emittance_y - 1.0))
            from_model += not p.tracked
    assert from_model >= 15  # the rest: tracked while changed kicks are not yet steady (jitter_model.due)
    assert worst_c < jm.FRACTION * m.bpm_resolution
    assert worst_e < 5e-3
    st = m.noise_free.jitters.stats()
    assert st["refreshes"] >= 2


def test_the_jitter_is_really_modelled(corrected_kicks):
    """Population and energy jitter alone (no incoming offset): the model's pulses differ from
    one another by what the jitter does, and from their exact tracks by less than 1 % of that
    (both at the worst BPM)
    (so the agreement above is not that of pulses without jitter)."""
    m = _machine(corrected_kicks, False, incoming_jitter_position=0.0, incoming_jitter_angle=0.0)
    ys, err = [], 0.0
    for i in range(200):
        p = m.pulse()
        ys.append(p.truth.centroid_y.copy())
        if i % 20 == 19:
            err = max(err, float(np.max(np.abs(_exact(m, p).centroid_y - p.truth.centroid_y))))
    assert not p.tracked
    spread = float(np.max(np.std(ys, axis=0)))  # the jitter's orbit spread, at the worst BPM
    assert err < 0.01 * spread


def test_staleness_shortens_the_interval(corrected_kicks):
    """Large kick changes make the stored derivatives stale: the measured staleness exceeds
    the budget and the refresh interval falls; without changes it grows."""
    from clic_vacc.engine import jitter_model as jm

    m = _machine(corrected_kicks, False)
    rng = np.random.default_rng(5)
    for i in range(1, 1201):
        if i % 50 == 0:
            m.set_corrector_kicks(m._kx + rng.normal(0, 1e-7, m.n_correctors), m._ky)
        m.pulse()
    st = m.noise_free.jitters.stats()
    assert st["worst_staleness"] > jm.FRACTION * m.bpm_resolution
    assert min(st["every"]) < jm.FIRST_EVERY
    quiet = _machine(corrected_kicks, False)
    for _ in range(1200):
        quiet.pulse()
    assert max(quiet.noise_free.jitters.stats()["every"]) > jm.FIRST_EVERY


def test_tracked_mode_is_the_default_and_bad_mode_refused():
    m = Machine(load_machine_config("A", **SHORT), seed=1)
    assert m.noise_free.longitudinal_jitter == "tracked" and m.noise_free.jitters is None
    with pytest.raises(SettingError, match="longitudinal_jitter"):
        Machine(load_machine_config("A", **SHORT), seed=1, longitudinal_jitter="first-order")
