# The paper's law (4)-(6) with the shipped gains (identical to configs/two_link.yaml).
# The paper's case of configs/two_link.yaml; run all four with benchmarks/model_error.py.
name: compare_paper_law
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
    upsilon:
    - 0
    - 0
    - 1
    scale: 1.0
  qfilter:
    order: 2
    cutoff: 2.0
    apply: input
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
