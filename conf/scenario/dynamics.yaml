# The paper's mass and inertia behind a first-order velocity loop (0.1 s time constants).
defaults:
  - default
name: dynamics
dynamics:
  kind: first_order
