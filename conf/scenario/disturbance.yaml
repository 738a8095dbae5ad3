# A step of +0.1 m/s on the right wheel after 3 s.
defaults:
  - default
name: disturbance
disturbance:
  kind: step
  value: [0.1, 0.0]
  time: 3.0
