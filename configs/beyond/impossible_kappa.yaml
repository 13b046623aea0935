# A problem no law within kappa can solve (issue 22's acceptance: "where none exists, exit 1 naming the cause"): the
# soft two-link arm of soft_two_link.yaml with kappa = 0.05 N m/rad. Its final pose is open-loop unstable (gravity
# beats the 0.2 N m/rad springs), so a feedback must add stiffness to hold it, more than kappa allows. `ilcrun tune
# configs/beyond/impossible_kappa.yaml` exits 1 naming the binding constraint with the smallest ||K - K_fb|| of a
# stabilising gain; measured by `python benchmarks/beyond_acceptance.py` -> benchmarks/results/beyond_acceptance.json.
name: impossible_kappa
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
  kappa: 0.05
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
