# Model-free gradient ILC (Huo, Freeman and Liu 2019): G^T Q e_j estimated from two extra rollouts per iteration
# (the mean of w_j, and it plus alpha times the time-reversed error), counted in /summary (rollouts, extra_rollouts).
# The paper's case of configs/two_link.yaml (robot, reference, horizon, feedback term (4)-(6) with the kappa rule,
# quasi-static u0, disturbance) with another learning rule (ilcrun/rules.py, README 'Learning rules').
name: compare_model_free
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
    rule: model_free
    upsilon: [1, 0, 0]
    scale: 1.0
  learning:
    Q: 1.0
    R: 0.0
    beta: 1.5     # about 1 / lambda_max(G^T Q G) of the nominal model (the gradient rule's beta: auto)
    alpha: 0.05   # N m: largest entry of the probe perturbation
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
