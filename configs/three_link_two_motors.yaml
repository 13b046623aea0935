# Three-link planar compliant arm with two motors (issue 6): robots/three_link.urdf, shoulder and elbow driven,
# wrist passive and elastic (m = 2, n = 3). Output y = [q1, q1 + q2 + q3]: the shoulder angle and the tip
# orientation. Its decoupling matrix D(x) = C M^-1 S = [[(M^-1)_11, (M^-1)_12], [sum_i (M^-1)_i1, sum_i (M^-1)_i2]]
# is invertible along the motion (the run checks every sample; D(x0): ilcrun info configs/three_link_two_motors.yaml).
# Gains per input ([Ups_0, Ups_1, Ups_2], each a list of m diagonal entries; m x m matrices are accepted too).
#   * Gamma_fb = 1 (the paper's rule): the closed loop at the final equilibrium is unstable and trial 0 diverges
#     (ilcrun run configs/three_link_two_motors.yaml --set controller.gain_rule=paper); the kappa rule picks a
#     negative Gamma_fb with ||K - K_fb|| <= kappa.
#   * feedforward error: the acceleration (Ups_2 = I) plus a full 2 x 2 position weight Ups_0 = [[115, -90], [0, 7]].
#     With acceleration only (as in two_link) the learning cannot contract at DC: there the update is
#     w_{j+1} = Q[u_j] and the closed loop's DC gain du/dw has an eigenvalue slightly above 1 along the motion (the
#     feedback slightly reinforces the feedforward in one input direction), so the certificate's spectral radius
#     stays above 1 for every eps, filter and feedback weight tried, although the RMS still falls for many trials.
#     Ups_0 was solved from T(0) = du/dw - eps D^-1 Ups_0 dy/dw = 0.9 I at the equilibrium halfway along the path
#     and rounded (diagonal position weights of either sign do not help).
#   * eps 0.3 and a 1.5 Hz input Q-filter (2 Hz: spectral radius above 1, --set controller.qfilter.cutoff=2;
#     eps 0.4: slower).
# Every figure of this case (the chosen Gamma_fb and ||K - K_fb||, the poles, the spectral radius and transient
# growth, the RMS per trial), measured rather than typed here:
#   ilcrun certify configs/three_link_two_motors.yaml
#   ilcrun run configs/three_link_two_motors.yaml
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
  yf: [pi/4, pi/2]             # shoulder to 45 deg, tip to 90 deg (the elbow's angle: q_eq of certify)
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
