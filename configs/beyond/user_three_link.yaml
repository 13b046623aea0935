# A new user's planar 3-link arm (issue 22): user_three_link.urdf beside this file (robots/three_link.urdf with
# 0.3 m links, centres of mass at 0.15 m; the paper's masses and inertias), only the shoulder driven (its spring as
# in the paper), elbow and wrist passive with springs 3 and 2 N m/rad, output the tip orientation y = q1 + q2 + q3
# from 0 to 1.0 rad in 2 s; the controller section is configs/three_link.yaml's with the default kappa search.
# The final pose is open-loop unstable, the output non-minimum phase there, and no feedback scale of the paper's
# law stabilises the final equilibrium within kappa: `ilcrun certify configs/beyond/user_three_link.yaml` and
# `ilcrun run` end with a verdict (exit 1), the kappa table and the diagnosis. Measured by
# `ilcrun info configs/beyond/user_three_link.yaml` (the diagnosis
# lines: zeros, open-loop eigenvalues, which feedback kind stabilises; docs/explanation/diagnosis.md).
name: user_three_link
robot:
  urdf: user_three_link.urdf   # beside this file: three_link.urdf with 0.3 m links (its header says why)
  actuated: [shoulder]
  stiffness: [0.5, 3.0, 2.0]   # K [N m/rad]: shoulder as in the paper, the user's elbow and wrist springs
  damping: [0.1, 0.1, 0.1]     # H [N m s/rad], the paper's value
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1, 1]]               # y = q1 + q2 + q3 (tip orientation)
reference:
  kind: min_jerk
  y0: [0]
  yf: [1.0]
  tf: 2.0
horizon: 4.0
dt: 0.002
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  feedback:
    enabled: true
    upsilon: [80, 20, 1]
    scale: 1.0
    loop: model
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]
    scale: 1.0
  qfilter: {order: 2, cutoff: 1.0, apply: input}
iterations: 10
u0: quasi_static
evaluation: false
