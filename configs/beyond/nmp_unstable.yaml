# A non-minimum-phase output with an open-loop unstable final pose (issue 22's acceptance): the user's planar
# 3-link arm of user_three_link.yaml (joint 1 actuated, passive springs 3 and 2 N m/rad) with the tip orientation
# y = q1 + q2 + q3 to 0.8 rad in 2 s instead of 1.0 rad. Its zeros, the final pose's open-loop eigenvalue and the
# feedback kinds that hold the path: `ilcrun info configs/beyond/nmp_unstable.yaml`. The controller section is
# user_three_link.yaml's, only the starting point of `ilcrun tune`. Measured (tune, certify and run of the tuned
# file): `python benchmarks/beyond_acceptance.py` -> benchmarks/results/beyond_acceptance.json.
name: nmp_unstable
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
  yf: [0.8]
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
