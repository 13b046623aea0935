name: three_link
robot:
  urdf: three_link.urdf
  actuated: [shoulder]
  stiffness: [0.5, 3.0, 1.5]
  damping: [0.1, 0.1, 0.1]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1, 1]]
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/2]
  tf: 3.0
horizon: 6.0
dt: 0.002
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.3, scale_max: 0.3, num: 601}
  feedback:
    enabled: true
    upsilon: [120, 20, 1]
    scale: 1.0
    loop: model
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]
    scale: 1.0
  qfilter: {order: 2, cutoff: 2.0, apply: input}
iterations: 10
u0: quasi_static
evaluation: true
