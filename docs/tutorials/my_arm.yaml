# "Your own arm" of the docs tutorial: a three-link arm (docs/tutorials/my_arm.urdf, a copy of robots/three_link.urdf)
# with the shoulder driven and elbow and wrist passive, on a short horizon so that every step of the tutorial runs in
# seconds. The law follows the recipe of configs/two_link.yaml (kappa rule, Q-filter, quasi-static u0).
name: my_arm
robot:
  urdf: my_arm.urdf            # relative to this file
  actuated: [shoulder]
  stiffness: [0.5, 3.0, 1.5]   # K [N m/rad]
  damping: [0.1, 0.1, 0.1]     # H [N m s/rad]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1, 1]]               # y = q_shoulder + q_elbow + q_wrist (tip orientation)
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/4]
  tf: 2.0
horizon: 4.0
dt: 0.002
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.3, scale_max: 0.3, num: 601}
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
iterations: 5
u0: quasi_static
evaluation: false
