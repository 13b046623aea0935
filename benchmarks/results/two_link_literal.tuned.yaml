name: two_link_literal
robot:
  urdf: two_link.urdf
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
  epsilon: 0.2
  gain_rule: paper
  feedback:
    enabled: true
    upsilon:
    - 36.0
    - 12.0
    - 1.0
    scale: -0.39
    loop: previous_step
  feedforward:
    enabled: true
    upsilon:
    - 0.0
    - 0.0
    - 1.0
    scale: 1.0
  qfilter:
    order: 2
    cutoff: 4.0
    apply: input
  kappa: 2.0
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
