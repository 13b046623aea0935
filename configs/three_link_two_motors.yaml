# Three-link planar compliant arm with two motors (issue 6): robots/three_link.urdf, shoulder and elbow driven,
# wrist passive and elastic (m = 2, n = 3). Output y = [q1, q1 + q2 + q3]: the shoulder angle and the tip
# orientation. Its decoupling matrix D(x) = C M^-1 S = [[(M^-1)_11, (M^-1)_12], [sum_i (M^-1)_i1, sum_i (M^-1)_i2]]
# is invertible along the motion: det D in [-950, -767] on the quasi-static path; along the 10 trials the smallest
# singular value stays >= 10 and the condition number <= 9.5 (the run checks every sample). [[1, 0, 0], [0, 1, 1]]
# is invertible too (condition number up to 19 on the same path).
# Gains per input ([Ups_0, Ups_1, Ups_2], each a list of m diagonal entries; m x m matrices are accepted too).
#   * Gamma_fb = 1 (the paper's rule): the closed loop at the final equilibrium is unstable (+15.7 1/s) and trial 0
#     diverges at 0.54 s; the kappa rule picks Gamma_fb = -0.146 (||K - K_fb|| = 1.98 <= 2).
#   * feedforward error: the acceleration (Ups_2 = I) plus a full 2 x 2 position weight Ups_0 = [[115, -90], [0, 7]].
#     With acceleration only (as in two_link) the learning cannot contract at DC: there the update is
#     w_{j+1} = Q[u_j] and the closed loop's DC gain du/dw has an eigenvalue 1.017-1.026 along the motion (the
#     feedback slightly reinforces the feedforward in one input direction), so the certificate found spectral
#     radius 1.03-1.05 for every eps, filter and feedback weight tried, although the RMS still fell for 30 trials.
#     Ups_0 was solved from T(0) = du/dw - eps D^-1 Ups_0 dy/dw = 0.9 I at the equilibrium halfway along the path
#     and rounded (diagonal position weights of either sign do not help: the worst DC eigenvalue stays >= 1.02).
#   * eps 0.3 and a 1.5 Hz input Q-filter (2 Hz: spectral radius 1.006; eps 0.4: slower).
# Result: RMS 0.018 -> 0.0049 rad in 10 trials (0.0015 after 30), closed loop stable, certificate converges
# (spectral radius 0.90, growth 2.0). Acceleration-only learning reaches 0.0041 in 10 trials but is not certified.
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
    upsilon: [[[115, -90], [0, 7]], [[0, 0], [0, 0]], [[1, 0], [0, 1]]]   # m x m matrices [Ups_0, Ups_1, Ups_2]
    scale: 1.0
  qfilter: {order: 2, cutoff: 1.5, apply: input}
iterations: 10
u0: quasi_static
evaluation: true
