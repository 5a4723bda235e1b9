"""Ground motion (ATL law) and the moving base of the exact linear model.

On a short machine A (cut at 20 GeV): the ATL statistics of neighbour
differences, reproducibility from a seed and from a saved state, A = 0
leaves the machine bit-identical, quadrupole and BPM motion is exact in the
linear model, and the block-wise base stays within its stated bound.
"""
import json

import numpy as np
import pytest

from clic_vacc.engine.config import ConfigError, available_machines, load_machine_config
from clic_vacc.engine.misalignment import Misalignment
from clic_vacc.engine.ground_motion import GroundMotion, GroundMotionParams
from clic_vacc.engine.machine import Machine
from clic_vacc.engine.moving_base import MovingBase, block_error_bound, block_pulses, structure_error_scale

OPERATION_KEYS = ("ground_motion_atl", "quadrupole_vibration_rms", "incoming_jitter_position",
                  "incoming_jitter_angle", "bunch_population_jitter", "energy_jitter", "bpm_scale_error_rms",
                  "bpm_offset_drift", "corrector_calibration_error_rms", "quadrupole_gradient_error_rms")


@pytest.fixture(scope="module")
def short():
    return Machine(load_machine_config("A", final_energy=20e9), seed=1, bpm_resolution=0.0)


def test_static_machines_have_no_motion_and_no_operational_errors():
    for name in available_machines():
        cfg = load_machine_config(name)
        assert all(getattr(cfg, k) == 0.0 for k in OPERATION_KEYS), name
        assert not GroundMotionParams.from_config(cfg).moving


def test_bad_ground_motion_input_is_rejected(short):
    with pytest.raises(ConfigError, match="ground_motion_atl"):
        load_machine_config("A", ground_motion_atl=-1e-18)
    with pytest.raises(ValueError, match="atl_coefficient"):
        GroundMotionParams(atl_coefficient=float("nan"))
    gm = GroundMotion.for_lattice(GroundMotionParams(1e-12), short.lattice, 0)
    with pytest.raises(ValueError, match="dt"):
        gm.advance(-1.0)
    assert gm.time == 0.0 and not gm.fast.any()


def _normalised_neighbour_differences(pos, s, a, t):
    order = np.argsort(s, kind="stable")
    d = np.diff(pos[..., order], axis=-1)
    length = np.diff(s[order])
    keep = length > 0
    return (d[..., keep] / np.sqrt(a * t * length[keep])).ravel()


def test_atl_law_between_neighbours(short):
    """After T seconds the rms of neighbour differences, divided by sqrt(A T L), is 1:
    quadrupoles, BPMs and the bridged structures, both planes, 5 seeds."""
    lat = short.lattice
    a, steps, dt = 1e-12, 40, 2.5  # 1 um^2/(s m), T = 100 s
    zq, zs, zb = [], [], []
    for seed in range(5):
        gm = GroundMotion.for_lattice(GroundMotionParams(a), lat, seed)
        for _ in range(steps):
            gm.advance(dt)
        qx, qy, bx, by = gm.fast_offsets()
        sx, sy = gm.structure_offsets()
        t = steps * dt
        zq.append(_normalised_neighbour_differences(np.stack([qx, qy]), lat.quad_s, a, t))
        zb.append(_normalised_neighbour_differences(np.stack([bx, by]), lat.bpm_s, a, t))
        zs.append(_normalised_neighbour_differences(np.stack([sx, sy]), lat.struct_s, a, t))
    for z in (np.concatenate(zq), np.concatenate(zb), np.concatenate(zs)):
        # the mean of z^2 of n standard normals has sd sqrt(2/n): 4 of them
        assert abs(np.mean(z ** 2) - 1.0) < 4.0 * np.sqrt(2.0 / z.size), (z.size, np.mean(z ** 2))
    # and from the fixed line start: <y^2> = A T s at the last quadrupole, over seeds and planes
    last = np.array([GroundMotion.for_lattice(GroundMotionParams(a), lat, 100 + k).advance(100.0)[p][-1]
                     for k in range(100) for p in range(2)])
    z2 = np.mean(last ** 2) / (a * 100.0 * lat.quad_s[-1])
    assert abs(z2 - 1.0) < 4.0 * np.sqrt(2.0 / last.size)


def test_motion_is_reproducible_from_a_seed_and_a_saved_state(short, tmp_path):
    lat = short.lattice
    p = GroundMotionParams(1e-16, 1e-9)

    def run(gm, n):
        for _ in range(n):
            gm.advance_pulses(1)
        return gm.offsets(short.misalignment)

    one, two = run(GroundMotion.for_lattice(p, lat, 7), 30), run(GroundMotion.for_lattice(p, lat, 7), 30)
    assert all(np.array_equal(u, v) for u, v in zip(one, two))
    other = run(GroundMotion.for_lattice(p, lat, 8), 30)
    assert not np.array_equal(one.quad_dy, other.quad_dy)
    # stop after 10 pulses, save, restore, continue: the same bits as running through
    gm = GroundMotion.for_lattice(p, lat, 7)
    run(gm, 10)
    gm.structure_offsets()
    path = str(tmp_path / "gm.json")
    gm.save(path)
    json.load(open(path, encoding="utf-8"))
    loaded = GroundMotion.load(path, lat)
    assert loaded.fills == gm.fills == 2  # the structure fill count (pulse.py's cache key) continues too
    resumed = run(loaded, 20)
    straight = GroundMotion.for_lattice(p, lat, 7)
    run(straight, 10)
    straight.structure_offsets()
    through = run(straight, 20)
    assert all(np.array_equal(u, v) for u, v in zip(resumed, through))


def test_zero_motion_leaves_the_machine_bit_identical(short):
    lat, mis = short.lattice, short.misalignment
    gm = GroundMotion.for_lattice(GroundMotionParams(0.0, 0.0), lat, 3)
    for _ in range(5):
        gm.advance_pulses(1)
    moved = gm.offsets(mis)
    assert all(np.array_equal(u, v) for u, v in zip(moved, mis))
    rng = np.random.default_rng(5)
    kicks = rng.normal(0, 2e-6, lat.n_quads), rng.normal(0, 2e-6, lat.n_quads)
    short.set_corrector_kicks(*kicks)
    try:
        short.pulse()  # may be tracked: then it is the loss-free reference of the next one
        short.set_corrector_kicks(*kicks)
        p = short.pulse()
        assert not p.tracked
        lon, e0 = short.conditions.longitudinal(short.condition)
        mb = MovingBase(short.tracker, lon, e0, short.conditions.linear(short.condition), mis)
        kx, ky = short.corrector_kicks()
        bx, by = mb.readings(kx, ky, moved)
        assert np.array_equal(bx, p.bpm_x) and np.array_equal(by, p.bpm_y)
    finally:
        short.set_corrector_kicks(np.zeros(lat.n_quads), np.zeros(lat.n_quads))


def _exact(short, lon, e0, kx, ky, mis):
    out, _, _ = short.tracker.track(lon, e0, kx, ky, mis, aperture=1e300, track_sigma=False)
    return out.x, out.y


def test_quadrupole_and_bpm_motion_is_exact_without_a_rebase(short):
    """Quadrupoles (ATL and vibration) and BPMs moved, structures not: base + R (theta + theta_eq)
    minus the BPM motion equals tracking to rounding, though the orbit moves by microns."""
    lat, mis = short.lattice, short.misalignment
    lon, e0 = short.conditions.longitudinal(short.condition)
    mb = MovingBase(short.tracker, lon, e0, short.conditions.linear(short.condition), mis)
    gm = GroundMotion.for_lattice(GroundMotionParams(1e-12, 1e-7), lat, 11)
    gm.advance(100.0)
    moved = gm.offsets(mis)
    moved = Misalignment(*moved._replace(struct_dx=mis.struct_dx, struct_dy=mis.struct_dy))
    kx = np.random.default_rng(1).normal(0, 2e-6, lat.n_quads)
    ky = kx[::-1].copy()
    bx, by = mb.readings(kx, ky, moved)
    ex, ey = _exact(short, lon, e0, kx, ky, moved)
    still_x, still_y = _exact(short, lon, e0, kx, ky, mis)
    assert np.max(np.abs(ey - still_y)) > 1e-6  # the motion matters
    assert np.max(np.abs(bx - ex)) < 1e-15 and np.max(np.abs(by - ey)) < 1e-15


def test_blockwise_base_stays_within_its_bound(short):
    """Quiet-site ATL on every element, the base re-tracked every K pulses (K from the
    bound for 10 % of a 100 nm BPM resolution): every pulse's readings agree with exact
    tracking within z h sqrt(A K / 50 Hz); without the rebases they would not."""
    lat, mis = short.lattice, short.misalignment
    lon, e0 = short.conditions.longitudinal(short.condition)
    h = structure_error_scale(short.tracker, lon, e0, mis, n_samples=16, seed=0)
    a, resolution = 1e-18, 1e-7
    k = block_pulses(a, h, resolution, fraction=0.1)
    bound = block_error_bound(a, h, k)
    assert 2 <= k < 2000 and bound <= 0.1 * resolution
    mb = MovingBase(short.tracker, lon, e0, short.conditions.linear(short.condition), mis)
    frozen = MovingBase(short.tracker, lon, e0, short.conditions.linear(short.condition), mis)
    gm = GroundMotion.for_lattice(GroundMotionParams(a), lat, 21)
    kx = np.random.default_rng(2).normal(0, 2e-6, lat.n_quads)
    ky = -kx
    worst = worst_frozen = 0.0
    n_pulses = 3 * k
    for n in range(1, n_pulses + 1):
        gm.advance_pulses(1)
        now = gm.offsets(mis)
        if mb.due(n, k):
            mb.rebase(now, n)
        if n % max(1, k // 10) and n != n_pulses:
            continue  # exact tracking on a sample of pulses, each block's last among them
        ex, ey = _exact(short, lon, e0, kx, ky, now)
        bx, by = mb.readings(kx, ky, now)
        fx, fy = frozen.readings(kx, ky, now)
        worst = max(worst, np.max(np.abs(bx - ex)), np.max(np.abs(by - ey)))
        worst_frozen = max(worst_frozen, np.max(np.abs(fx - ex)), np.max(np.abs(fy - ey)))
    assert mb.rebases == n_pulses // k
    assert worst <= bound, (worst, bound)
    assert worst > 0.0 and worst_frozen > worst


def test_operational_profile_sets_every_operation_parameter_with_provenance(tmp_path):
    from clic_vacc.engine.profiles import load_profile, profile_provenance

    quiet, noisy = load_profile("operational"), load_profile("operational", "noisy")
    assert set(quiet) == set(OPERATION_KEYS) and all(v > 0 for v in quiet.values())
    assert {k for k in quiet if quiet[k] != noisy[k]} == {"ground_motion_atl"}
    assert noisy["ground_motion_atl"] > quiet["ground_motion_atl"]
    assert all(e["status"] == "chosen" and e["why"] for e in profile_provenance("operational").values())
    cfg = load_machine_config("A", **quiet)
    assert GroundMotionParams.from_config(cfg).moving and cfg.iris_radius == load_machine_config("A").iris_radius
    bad = tmp_path / "bad.yaml"
    bad.write_text("profile: bad\nparameters:\n  energy_jitter: {value: 1.0e-3, unit: m, status: chosen}\n")
    with pytest.raises(ConfigError, match="energy_jitter: unit"):
        load_profile(str(bad))
    with pytest.raises(ConfigError, match="no variant"):
        load_profile("operational", "stormy")


def test_structure_motion_on_the_hat_basis_is_exact(short):
    """A structure displacement that is piecewise linear between the nodes (every
    quadrupole) is reproduced by the structure response to rounding, readings and
    final bunch, though it moves the orbit by far more than that."""
    from clic_vacc.engine.moving_base import StructureResponse

    lat, mis = short.lattice, short.misalignment
    lon, e0 = short.conditions.longitudinal(short.condition)
    sr = StructureResponse(short.tracker, lon, e0, mis, every=1)
    rng = np.random.default_rng(4)
    node_dx, node_dy = rng.normal(0, 3e-6, sr.node_s.size), rng.normal(0, 3e-6, sr.node_s.size)
    moved = Misalignment(*mis._replace(struct_dx=mis.struct_dx + np.interp(lat.struct_s, sr.node_s, node_dx),
                                       struct_dy=mis.struct_dy + np.interp(lat.struct_s, sr.node_s, node_dy)))
    lm = short.conditions.linear(short.condition)
    mb = MovingBase(short.tracker, lon, e0, lm, mis, structures=sr)
    mb.refresh_structures(moved)
    kx = np.random.default_rng(3).normal(0, 2e-6, lat.n_quads)
    ky = -kx
    bx, by = mb.readings(kx, ky, moved)
    out, fin, _ = short.tracker.track(lon, e0, kx, ky, moved, aperture=1e300, track_sigma=False)
    still_x, still_y = _exact(short, lon, e0, kx, ky, mis)
    assert np.max(np.abs(out.y - still_y)) > 1e-7
    assert np.max(np.abs(bx - out.x)) < 1e-16 and np.max(np.abs(by - out.y)) < 1e-16
    ux, uy = mb.final_coordinates(kx, ky, moved)
    assert np.max(np.abs(uy[:, 0] - fin.y)) < 1e-16 and np.max(np.abs(ux[:, 1] - fin.xp)) < 1e-16


def test_refreshed_structure_correction_stays_within_its_bound(short):
    """ATL at 10x the noisy site (so the test is short), the hat-basis structure correction
    refreshed every M pulses and the base rebased every K (refresh_schedule, 10 % of 100 nm
    at 5 sigma): the readings stay within the stated bound of exact tracking, with K far
    beyond the plain block's."""
    from clic_vacc.engine.moving_base import StructureResponse, refresh_schedule

    lat, mis = short.lattice, short.misalignment
    lon, e0 = short.conditions.longitudinal(short.condition)
    sr = StructureResponse(short.tracker, lon, e0, mis, every=1)
    h0 = structure_error_scale(short.tracker, lon, e0, mis, n_samples=16, seed=0)
    hr = structure_error_scale(short.tracker, lon, e0, mis, n_samples=16, seed=0, structures=sr)
    a, resolution = 1e-15, 1e-7
    m, k = refresh_schedule(a, h0, hr, resolution)
    assert k <= 2000, k  # (a test of bounded length)
    assert hr < h0 / 3 and k > 10 * block_pulses(a, h0, resolution)
    bound = block_error_bound(a, h0, m) / 1.0 + block_error_bound(a, hr, k)
    assert bound <= 0.1 * resolution * 1.000001
    mb = MovingBase(short.tracker, lon, e0, short.conditions.linear(short.condition), mis, structures=sr)
    gm = GroundMotion.for_lattice(GroundMotionParams(a), lat, 31)
    kx = np.random.default_rng(2).normal(0, 2e-6, lat.n_quads)
    ky = -kx
    worst = 0.0
    n_pulses = 2 * k
    for n in range(1, n_pulses + 1):
        gm.advance_pulses(1)
        now = gm.offsets(mis)
        if mb.due(n, k):
            mb.rebase(now, n)
        elif mb.refresh_due(n, m):
            mb.refresh_structures(now, n)
        if n % max(1, k // 8) and n != n_pulses:
            continue
        ex, ey = _exact(short, lon, e0, kx, ky, now)
        bx, by = mb.readings(kx, ky, now)
        worst = max(worst, np.max(np.abs(bx - ex)), np.max(np.abs(by - ey)))
    assert mb.rebases == n_pulses // k and mb.refreshes > 0
    assert 0.0 < worst <= bound, (worst, bound)


def test_study_resume_keys_leave_zero_operation_parameters_out():
    """A static machine's resolved parameters (part of every study task's resume key) are
    those of before the operation parameters existed; a set one is in them."""
    from clic_vacc.engine.config import OPERATION_PARAMETERS
    from clic_vacc.studies.study import machine_parameters

    assert set(OPERATION_PARAMETERS) == set(OPERATION_KEYS)
    static = machine_parameters("A", {})
    assert not set(OPERATION_KEYS) & set(static) and static["iris_radius"] == 2.6e-3
    moving = machine_parameters("A", {"ground_motion_atl": 1e-18})
    assert moving["ground_motion_atl"] == 1e-18 and set(moving) - set(static) == {"ground_motion_atl"}


def test_fast_motion_does_not_depend_on_when_the_structures_are_filled(short):
    """The structures' bridges have their own random stream: one machine seed gives the same
    quadrupole and BPM motion whether its structures are filled every pulse or never."""
    lat = short.lattice
    every, never = (GroundMotion.for_lattice(GroundMotionParams(1e-18, 1.5e-9), lat, 5) for _ in range(2))
    for _ in range(20):
        every.advance_pulses(1)
        never.advance_pulses(1)
        every.structure_offsets()
    assert all(np.array_equal(a, b) for a, b in zip(every.fast_offsets(), never.fast_offsets()))
    assert np.any(every.structures != 0.0) and not np.any(never.structures != 0.0)


def test_moving_machine_pulses_stay_within_the_stated_bound_with_offset_jitter():
    """Quiet-site ATL and incoming position and angle jitter (0.1 sigma) on the short A: every pulse
    of the machine (its moving base on the bounded schedule, the offset bunches linear in their
    offset, a tracked one that lost nothing the next pulses' loss-free reference) agrees with the
    same pulse tracked exactly (same seeds, same BPM noise) within the base's stated error bound
    (10 % of the 100 nm resolution at 5 sigma), and fewer than 10 % of the pulses are tracked."""
    cfg = load_machine_config("A", final_energy=20e9, ground_motion_atl=1e-18, incoming_jitter_position=0.1,
                              incoming_jitter_angle=0.1)
    lin = Machine(cfg, seed=1, noise_seed=3, bpm_resolution=1e-7)
    exact = Machine(cfg, seed=1, noise_seed=3, bpm_resolution=1e-7)
    n, tracked, worst, orbits = 300, 0, 0.0, []
    for _ in range(n):
        a, b = lin.pulse(), exact.pulse(force_tracking=True)
        assert b.tracked
        tracked += a.tracked
        worst = max(worst, float(np.max(np.abs(a.bpm_x - b.bpm_x))), float(np.max(np.abs(a.bpm_y - b.bpm_y))))
        orbits.append(b.truth.centroid_y)
    bound = lin.conditions._entry(lin.condition).moving.error_bound
    assert 0.0 < bound <= 0.1e-7
    assert tracked < 0.1 * n, tracked
    assert worst <= bound, (worst, bound)
    assert np.max(np.std(orbits, axis=0)) > 1e-7  # the jitter is there: the orbit moves by more than 100 nm


def _bridge_fill_reference(gm, tau, z_pair):
    """The structure fill as numpy expressions (the implementation before the kernel): the same
    law and the same order of sums, from the same standard normals."""
    nf = gm._fast_s.size
    s, left, right = gm.struct_s, gm._left, gm._right
    sa = np.where(left >= 0, gm._fast_s[np.maximum(left, 0)], 0.0)
    sb = np.where(right < nf, gm._fast_s[np.minimum(right, nf - 1)], np.inf)
    inner = np.isfinite(sb)
    w = np.where(inner, (s - sa) / np.where(inner, sb - sa, 1.0), 0.0)
    w = np.where(inner & (sb > sa), w, 0.0)
    merged, order = gm._merged, gm._merged_order
    out = gm.structures.copy()
    for p in range(2):
        ds = np.diff(merged[order], prepend=0.0)
        wm = np.empty(merged.size)
        wm[order] = np.cumsum(z_pair[p] * np.sqrt(gm.params.atl_coefficient * tau * ds))
        wf, ws = wm[:nf], wm[nf:]
        wa = np.where(left >= 0, wf[np.maximum(left, 0)], 0.0)
        wb = np.where(inner, wf[np.minimum(right, nf - 1)], 0.0)
        d = gm.fast[p] - gm._fast_at_fill[p]
        ya = np.where(left >= 0, d[np.maximum(left, 0)], 0.0)
        yb = np.where(inner, d[np.minimum(right, nf - 1)], 0.0)
        out[p] += (1.0 - w) * ya + w * yb + (ws - wa - w * (wb - wa))
    return out


def test_structure_fill_kernel_matches_the_numpy_law_bit_for_bit(short):
    lat = short.lattice
    gm = GroundMotion.for_lattice(GroundMotionParams(1e-16, 0.0), lat, 7)
    for step in (1, 3, 2):
        gm.advance_pulses(step)
        tau = gm.time - gm._struct_time
        state = gm._bridge_rng.bit_generator.state
        z = [gm._bridge_rng.standard_normal(gm._merged.size) for _ in range(2)]
        gm._bridge_rng.bit_generator.state = state  # the fill draws the same normals
        want = _bridge_fill_reference(gm, tau, z)
        sx, sy = gm.structure_offsets()
        assert np.array_equal(sx, want[0]) and np.array_equal(sy, want[1])
        assert np.any(sx != 0.0)


def test_structure_correction_size_bound_covers_the_correction(short):
    """The loss-free test uses a bound from the node values instead of the products: it must
    never be below the largest reading correction the products give."""
    cfg = load_machine_config("A", final_energy=20e9, ground_motion_atl=1e-16)
    m = Machine(cfg, seed=2)  # the BPM resolution sets the refresh schedule (zero: a rebase every pulse)
    rng = np.random.default_rng(3)
    ratios = []
    for _ in range(5):
        for _ in range(int(rng.integers(2, 9))):
            m.pulse()
        mb = m.conditions._entry(m.condition).moving
        if mb._struct_corr is None:  # rebased at this pulse: nothing to correct
            continue
        corr = mb._struct_corr.arrays()
        exact = max(np.max(np.abs(corr[0])), np.max(np.abs(corr[1])))
        assert mb.correction_size() >= exact > 0.0
        ratios.append(mb.correction_size() / exact)
        corr_bound = mb._struct_corr
        corr_bound.size_bound = corr_bound.EXACT_ABOVE * 2  # above the threshold: the exact value
        assert corr_bound.size() == exact
    assert ratios, "no refreshed structure correction was seen"
