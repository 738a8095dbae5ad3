# Hybrid PRBS of section 4: random-amplitude PRBS per wheel + a small fast PRBS.
_target_: mobile_nn.signals.HybridPRBS
n_patterns: 125          # samples per sequence (paper: 125)
n_sequences: 20          # paper: 1 (too little data for a usable Jacobian; docs/paper.md)
level_range: [-0.4, 1.4] # m/s; covers the lemniscate's wheel speeds (about -0.38..1.34)
hold: [4, 12]            # samples a level is held
small_amplitude: 0.05    # m/s, the superimposed fast PRBS
small_hold: 1
q0: [0.75, -0.1, 1.5707963267948966]
# poses must stay in the lemniscate's region plus a margin (rejection sampling); null = unbounded
box: [[-0.25, -1.25, -4.85], [1.75, 1.25, 2.05]]
batch: 20000
max_trials: 2000000
