# A reference from a file: configs/from_file_reference.csv (t, y: two minimum-jerk moves of the tip orientation,
# 0 -> pi/4 -> pi/2, sampled every 20 ms; written by benchmarks/make_reference_csv.py). The path is relative to this
# file's folder. Without derivative columns ilcrun fits the interpolating cubic spline (smoothing: 0; 'gcv' for
# noisy samples) and takes y_d' and y_d'' from it, after checking that the samples are continuous and cover the
# horizon. The law is the recipe of two_link.yaml; the disturbance of the evaluation is left out.
name: from_file
robot:
  urdf: two_link.urdf
  actuated: [shoulder]
  stiffness: [0.5, 0.5]
  damping: [0.1, 0.1]
output:
  C: [[1, 1]]
reference:
  kind: file
  path: from_file_reference.csv   # CSV (t, y[, dy, ddy]) or NPZ (t, y_d), relative to this file
  smoothing: 0                    # lam of the cubic smoothing spline (0 interpolates)
horizon: 6.0
dt: 0.001
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  feedback:
    upsilon: [40, 15, 1]
    loop: previous_step
  feedforward:
    upsilon: [0, 0, 1]
  qfilter: {order: 2, cutoff: 2.0, apply: input}
iterations: 10
u0: quasi_static
