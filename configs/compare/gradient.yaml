# Gradient ILC (Owens et al.): w_{j+1} = w_j + beta G_j^T Q e_j on the position error, G^T by an adjoint rollout.
# The paper's case of configs/two_link.yaml (robot, reference, horizon, feedback term (4)-(6) with the kappa rule,
# quasi-static u0, disturbance) with another learning rule (ilcrun/rules.py, README 'Learning rules').
name: compare_gradient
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
    rule: gradient
    upsilon: [1, 0, 0]
    scale: 1.0
  learning:
    Q: 1.0
    R: 0.0
    beta: auto    # 1 / lambda_max(G^T Q G) by power iteration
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
