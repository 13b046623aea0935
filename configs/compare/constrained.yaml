# Bound-constrained norm-optimal ILC: the norm-optimal update with |w(t)| <= 2.33 N m at every sample (projected
# gradients), the plant's input saturated at the same limit (1 % above the largest quasi-static input along the
# reference, below the paper's law's peak |u|: the max |u| column of ilcrun run configs/two_link.yaml).
# The paper's case of configs/two_link.yaml (robot, reference, horizon, feedback term (4)-(6) with the kappa rule,
# quasi-static u0, disturbance) with another learning rule (ilcrun/rules.py, README 'Learning rules').
name: compare_constrained
robot:
  urdf: two_link.urdf          # a shipped arm (ilcrun/robots/two_link.urdf)
  actuated:
  - shoulder
  stiffness:
  - 0.5
  - 0.5
  damping:
  - 0.1
  - 0.1
  gravity:
  - 0
  - 0
  - -9.81
  effort_limits:
  - 2.33
output:
  C:
  - - 1
    - 1
reference:
  kind: min_jerk
  y0:
  - 0
  yf:
  - pi/2
  tf: 3.0
horizon: 10.0
dt: 0.001
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  kappa_search:
    scale_min: -0.99
    scale_max: 1.0
    num: 199
  feedback:
    enabled: true
    upsilon:
    - 40
    - 15
    - 1
    scale: 1.0
    loop: previous_step
  feedforward:
    enabled: true
    rule: constrained
    upsilon: [1, 0, 0]
    scale: 1.0
  learning:
    Q: 1.0
    S: 0.01
    R: 0.0
    cg_iterations: 100
    cg_tol: 1.0e-12
iterations: 10
u0: quasi_static
evaluation: true
disturbances:
- kind: displacement
  t: 6.0
  joints:
  - shoulder
  delta:
  - 0.8
  apply: evaluation
