# Binding input limits (issue 22's acceptance): the shipped two-link arm of configs/two_link.yaml moved to pi/2 in
# 1.5 s instead of 3 s, with the shoulder's input limited to 2.32 N m, just above the static input that holds the
# final pose (the moving arm needs more: the limit binds while it rises). robot.effort_limits saturates the
# plant's input in every trial and is the safety envelope's input bound; the `constrained` rule keeps the learned
# feedforward inside it. The static inputs along the path: `ilcrun info configs/beyond/input_limits.yaml`; the certificate:
# `ilcrun certify configs/beyond/input_limits.yaml`; measured
# (tune, certify and run of the tuned file): `python benchmarks/beyond_acceptance.py` ->
# benchmarks/results/beyond_acceptance.json. The controller section is configs/two_link.yaml's, only the starting
# point of `ilcrun tune`.
name: input_limits
robot:
  urdf: two_link.urdf          # robots/two_link.urdf (zero angle = hanging down)
  actuated: [shoulder]
  stiffness: [0.5, 0.5]        # K [N m/rad]
  damping: [0.1, 0.1]          # H [N m s/rad]
  gravity: [0, 0, -9.81]
  effort_limits: [2.32]        # |u| <= 2.32 N m
output:
  C: [[1, 1]]                  # y = q1 + q2 (tip orientation)
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/2]
  tf: 1.5
horizon: 5.0
dt: 0.001
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.99, scale_max: 1.0, num: 199}
  feedback:
    enabled: true
    upsilon: [40, 15, 1]
    scale: 1.0
    loop: previous_step
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]
    scale: 1.0
  qfilter: {order: 2, cutoff: 2.0, apply: input}
iterations: 10
u0: quasi_static
evaluation: false
