# The double pendulum of example-robot-data (issue 6): double_pendulum_simple.urdf, two revolute joints about +x
# (double_pendulum.urdf is revolute too; double_pendulum_continuous.urdf has nq = 4 and is rejected), links
# 0.1 m / 0.2 m of 0.2 kg / 0.3 kg. Its links point along +z at q = 0, so gravity is (0, 0, +9.81): then q = 0
# is the hanging rest, as in robots/two_link.urdf. Springs and dampers come from here (Pinocchio ignores the
# URDF's <dynamics damping>); joint1 is driven, joint2 passive; y = q1 + q2 (tip orientation) as in the paper.
#   * kappa rule on negative scales only (Gamma_fb = -0.64, ||K - K_fb|| = 1.92): with two_link's weights
#     [40, 15, 1] the default grid [-0.99, 1] takes Gamma_fb = +0.88, whose closed loop is barely stable (max Re
#     -0.02 1/s), and learning (eps 0.4) diverged in trial 4. With [160, 40, 1] the default grid also lands on a
#     negative scale (-0.65); the restriction keeps it there when the weights are changed.
#   * feedback weights [160, 40, 1]: within kappa the error of trial 0 is 0.015 rad ([40, 15, 1]: 0.018).
#   * eps 0.7: the direct feedthrough of the trial map is (1 - eps)/(1 + Gamma_fb) = 0.83 (eps 0.4 gives 1.67 and
#     the certificate's spectral radius 1.67); a 2 Hz input Q-filter.
# Result: RMS 0.0149 -> 0.0034 rad in 10 trials, closed loop stable, certificate converges (spectral radius
# 0.83, growth 1.3). The same with dt = 1 ms (the light arm has a -215 1/s closed-loop pole; dt*215 = 0.43).
name: double_pendulum
robot:
  urdf: "example-robot-data:double_pendulum_description/urdf/double_pendulum_simple.urdf"
  actuated: [joint1]
  stiffness: [0.5, 0.5]        # K [N m/rad] (the paper's value; the elbow sags 0.59 rad at the final pose)
  damping: [0.05, 0.05]        # H [N m s/rad] (the URDF's <dynamics damping="0.05">, applied here)
  gravity: [0, 0, 9.81]        # links along +z at q = 0: gravity along +z makes q = 0 the hanging rest
output:
  C: [[1, 1]]                  # y = q1 + q2
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/2]
  tf: 3.0
horizon: 6.0
dt: 0.002
controller:
  epsilon: 0.7
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.99, scale_max: 0.0, num: 100}
  feedback:
    enabled: true
    upsilon: [160, 40, 1]
    scale: 1.0                 # ignored by gain_rule kappa
    loop: model
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]
    scale: 1.0
  qfilter: {order: 2, cutoff: 2.0, apply: input}
iterations: 10
u0: quasi_static
evaluation: true
