# Gaussian pose-measurement noise: 1 cm in x and y, 0.02 rad in heading.
defaults:
  - default
name: noise
noise_std: [0.01, 0.01, 0.02]
