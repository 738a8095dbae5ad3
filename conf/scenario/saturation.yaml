# Wheel-speed saturation at 1.0 m/s (the lemniscate's feedforward needs up to 1.34 m/s).
defaults:
  - default
name: saturation
v_max: 1.0
