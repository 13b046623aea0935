# The paper's case (Sec. IV) with the paper's gains taken literally (Gamma_fb = 1): diverges in trial 0.
# Two-link arm, only the shoulder actuated, y = q1 + q2 (tip orientation),
# minimum jerk 0 -> pi/2 in 3 s, horizon 10 s, eps = 0.9, Table I gains,
# kappa = 2, 10 iterations, 0.8 rad disturbance at t = 6 s in an evaluation rollout.
# Where and why it stops: ilcrun run configs/two_link_literal.yaml
name: two_link_literal
robot:
  urdf: two_link.urdf          # robots/two_link.urdf (zero angle = hanging down)
  actuated: [shoulder]
  stiffness: [0.5, 0.5]        # K [N m/rad]
  damping: [0.1, 0.1]          # H [N m s/rad]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1]]                  # y = q1 + q2
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/2]
  tf: 3.0
horizon: 10.0
dt: 0.001
controller:
  epsilon: 0.9
  gain_rule: paper
  kappa: 2.0
  feedback:
    enabled: true
    upsilon: [20, 10, 1]       # Table I, feedback [Ups_0, Ups_1, Ups_2]
    scale: 1.0                 # Gamma_fb = 1: the paper's rule (6)
    loop: model
  feedforward:
    enabled: true
    upsilon: [10, 1, 1]        # Table I, feedforward
    scale: 1.0
iterations: 10
u0: [0.0]
evaluation: true
disturbances:
  - kind: displacement         # the paper's "external impulse of 0.8 rad"
    t: 6.0
    joints: [shoulder]
    delta: [0.8]
    apply: evaluation
