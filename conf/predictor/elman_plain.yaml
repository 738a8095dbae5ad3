# Ablation: a plain Elman network, the context a copy of the last hidden state (alpha = 0, beta = 1).
defaults:
  - elman
name: elman_plain
alpha_range: [0.0, 0.0]
beta_range: [1.0, 1.0]
context_gain_max: null
