# ROS 2 parameters of the dw_corrector node (beam-based alignment over ROS).
#   dw_corrector --ros-args --params-file config/dw_corrector.yaml [-p name:=value ...]
# (after `make build` also installed as share/clic_vacc/config/dw_corrector.yaml)
# The names and defaults mirror clic_vacc.correction.settings.CorrectionSettings (the
# seed's DW set-up, measured responses); timeout_s, linger_s, mode and feedback_* belong to the
# node. Doubles need a decimal point (ROS 2 refuses an integer for a double).
# "/**/dw_corrector": the node in any namespace (see config/linac_sim.yaml).
/**/dw_corrector:
  ros__parameters:
    method: "DW"                    # correction method: one-to-one, DFS, DFS-quad, WFS, MW, MW+DF, DW
    response: "measured"            # 'measured' (kick each corrector +-dtheta, central difference), 'paper' (the seed's eqs. 1-3:
                                    # full-charge conditions from the aligned design machine with its wakes, built from
                                    # /clic/machine_config; reduced-charge test beams from the wake-free optics) or
                                    # 'wakefree' (every condition from the wake-free design optics)
    planes: "xy"                    # planes to correct: x, y or xy
    window_correctors: 18           # correctors per window (seed: 18 quadrupoles = 9 cells)
    window_bpms: 50                 # BPMs per window downstream of its first corrector (seed: 50)
    bpms_cover_window: true         # extend the window's BPMs at least to the quadrupole after its last corrector
    overlap: 9                      # correctors shared by successive windows (seed: 9)
    weight_abs: 1.0                 # weight of the trajectory term |u0 + R0 theta|^2
    weight_diff: 100.0              # weight of each difference term (seed: ~100)
    weight_wake: 100.0              # MW+DF: weight of the charge term; DF+WF: of the opposite-detuning term
    weight_disp: 100.0              # MW+DF: weight of the energy term; DF+WF: of the same-sign detuning term
    delta: 0.01                     # test-beam relative momentum offset (DFS, MW+DF, DW) [1]
    energy_test: "constant"         # how a p0 +- delta test beam is made: constant (offset delta all along), injection, or quads (both chains / (1 + delta))
    detuning: 0.05                  # quadrupole-chain detuning of DFS-quad, WFS and DF+WF [1]
    difference_weights: "fixed"     # fixed: weight_* as set; bpm: each difference term weighted (offset^2 + res^2) / (2 res^2)
    bpm_offset_rms: 1.0e-05         # BPM offset rms the 'bpm' weights assume (survey tolerance) [m]
    charge_ratio: 0.1               # test-beam charge / nominal charge (seed: 0.1)
    dtheta: 5.0e-06                 # response-measurement kick [rad]
    pulses: 1                       # pulses averaged per reading
    svd_cut: 0.01                   # singular values below svd_cut * s_max are dropped (docs/model.md)
    tikhonov: 0.0                   # ridge term relative to s_max^2 (with svd_cut 0: pure Tikhonov)
    bounded: true                   # corrector limits as bounds of the least-squares problem (lsq_linear), not clipping
    gain: 1.0                       # fraction of the computed kick change applied, (0, 1]
    iterations: 1                   # iterations per window
    passes: 1                       # sweeps over the whole line
    s_start: 0.0                    # first corrector position to correct [m]
    s_stop: .inf                    # correct correctors before this position [m] (inf = to the end)
    schedule: "[]"                  # YAML list of {until_s: <m>, method/weight_*/iterations/gain: ...} overrides along the line; '[]' = none
    timeout_s: 10.0                 # longest wait for the machine (layout, readback, state change, pulses) [s]
    linger_s: 2.0                   # keep the node (and its latched summary) alive this long after the end [s]
    mode: "procedure"               # procedure: one correction, then exit; feedback: interleaved test pulses and window steps until SIGINT
    feedback_every: 10              # feedback: a test pulse every this many pulses
    feedback_averages: 2            # feedback: pattern cycles averaged per window step
    feedback_gain: 0.3              # feedback: fraction of each window's solution applied
    feedback_line_every: 0          # feedback: 0, or pulses per whole-line golden-orbit step beside the window steps
    feedback_line_gain: 0.5         # feedback: gain of the whole-line orbit feedback
    feedback_golden_pulses: 100     # feedback: nominal pulses averaged at start for the golden orbit
    feedback_window_reference: "zero"  # feedback with feedback_line_every: window steps toward zero (DW-golden) or "target", the moved golden orbit (DW-guarded)
    feedback_burst_s: 0.0           # feedback with feedback_line_every: 0 (off), or machine time [s] of window steps, then the pattern off and the line feedback alone holding the orbit they left (DW-guarded:k/T)
# Example schedule (seed, machines B and C: DW in the first half, MW from
# about 1500 m, the trajectory term stressed near the end):
#   schedule: "[{until_s: 1500.0, method: DW}, {until_s: 2800.0, method: MW}, {until_s: .inf, method: MW, weight_abs: 10.0}]"
