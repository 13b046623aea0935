# The shipped two-link arm with softer springs (issue 22): configs/two_link.yaml with stiffness [0.2, 0.2] and the
# tip orientation to pi/4. Every rest-to-rest motion to pi/4 crosses det D(x) = 0 (D = -m2 l1 a2 cos q2 / det M is
# zero where the quasi-static elbow passes -pi/2), the target pose is open-loop unstable, and no constant feedback
# scale of the paper's law stabilises the whole path (each sign of Gamma_fb stabilises only one side of the
# crossing); the paper's gains (6) need D^-1, so trial 0 cannot pass the crossing: its runaway stops it there (relative
# degree lost) or before (it leaves the safety envelope).
# Measured by `ilcrun info configs/beyond/soft_two_link.yaml` (the diagnosis lines and problems: where D crosses
# zero, the final pose's eigenvalues and zeros, which feedback kind holds the path) and by
# `ilcrun certify configs/beyond/soft_two_link.yaml` (exit 1: its verdict names where trial 0 stopped, with the
# diagnosis). The controller section below is configs/two_link.yaml's, the starting point of `ilcrun tune`.
name: soft_two_link
robot:
  urdf: two_link.urdf          # robots/two_link.urdf (zero angle = hanging down)
  actuated: [shoulder]
  stiffness: [0.2, 0.2]        # K [N m/rad]: softer than the paper's 0.5
  damping: [0.1, 0.1]          # H [N m s/rad]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1]]                  # y = q1 + q2 (tip orientation)
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/4]
  tf: 3.0
horizon: 10.0
dt: 0.001
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.99, scale_max: 1.0, num: 199}
  feedback:
    enabled: true
    upsilon: [40, 15, 1]
    scale: 1.0                 # ignored by gain_rule kappa (the chosen scale is recorded in the result file)
    loop: previous_step        # the law sees the measured y'' of the previous 1 ms step (robust to model error)
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]
    scale: 1.0
  qfilter: {order: 2, cutoff: 2.0, apply: input}   # zero-phase Butterworth on u_j + Lff e_j
iterations: 10
u0: quasi_static
evaluation: true
disturbances:
  - kind: displacement         # the paper's "external impulse of 0.8 rad"
    t: 6.0
    joints: [shoulder]
    delta: [0.8]
    apply: evaluation
