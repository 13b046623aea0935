# Three-link planar compliant arm with two motors (issue 6): robots/three_link.urdf, shoulder and elbow driven,
# wrist passive and elastic (m = 2, n = 3). Output y = [q1, q1 + q2 + q3]: the shoulder angle and the tip
# orientation. Its decoupling matrix D(x) = C M^-1 S = [[(M^-1)_11, (M^-1)_12], [sum_i (M^-1)_i1, sum_i (M^-1)_i2]]
# is invertible along the motion: det D in [-950, -767] on the quasi-static path; along the 10 trials the smallest
# singular value stays >= 10 and the condition number <= 9.5 (the run checks every sample). [[1, 0, 0], [0, 1, 1]]
# is invertible too (condition number up to 19 on the same path).
# Gains per input ([Ups_0, Ups_1, Ups_2], each a list of m diagonal entries; m x m matrices are accepted too).
#   * Gamma_fb = 1 (the paper's rule): the closed loop at the final equilibrium is unstable (+15.7 1/s) and trial 0
#     diverges at 0.54 s; the kappa rule picks Gamma_fb = -0.146 (||K - K_fb|| = 1.98 <= 2).
#   * eps 0.3 and a 1.5 Hz input Q-filter: best of eps 0.2-0.7 x 1-2 Hz (eps >= 0.4 with 1.5-2 Hz grows after a
#     few trials; 1 Hz stalls near 0.005 rad); `apply: increment` grows from trial 8.
# Result: RMS 0.018 -> 0.0041 rad in 10 trials (0.0025 after 30, still falling), closed loop stable. The
# certificate says `diverges` (spectral radius 1.03-1.05 for every gain tried): its dominant eigenvector lives in
# the last 0.5 s of the horizon (an end-of-trial mode of the filtered update), which the 30-trial run does not
# show growing yet. Treat it as marginal, not as certified.
name: three_link_two_motors
robot:
  urdf: three_link.urdf
  actuated: [shoulder, elbow]  # input order: u = [u_shoulder, u_elbow]
  stiffness: [0.5, 3.0, 1.5]   # K [N m/rad], as configs/three_link.yaml
  damping: [0.1, 0.1, 0.1]     # H [N m s/rad]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 0, 0], [1, 1, 1]]    # y = [shoulder angle, tip orientation]
reference:
  kind: min_jerk
  y0: [0, 0]
  yf: [pi/4, pi/2]             # shoulder to 45 deg, tip to 90 deg (the elbow bends to 1.09 rad)
  tf: 3.0
horizon: 6.0
dt: 0.002
controller:
  epsilon: 0.3
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.99, scale_max: 1.0, num: 199}
  feedback:
    enabled: true
    upsilon: [[40, 40], [15, 15], [1, 1]]   # per input: Ups_0 = diag(40, 40), Ups_1 = diag(15, 15), Ups_2 = I
    scale: 1.0                 # ignored by gain_rule kappa
    loop: model
  feedforward:
    enabled: true
    upsilon: [[0, 0], [0, 0], [1, 1]]       # acceleration error only
    scale: 1.0
  qfilter: {order: 2, cutoff: 1.5, apply: input}
iterations: 10
u0: quasi_static
evaluation: true
