# The double pendulum of example-robot-data (issue 6): double_pendulum_simple.urdf, two revolute joints about +x
# (double_pendulum.urdf is revolute too; double_pendulum_continuous.urdf has nq = 4 and is rejected). Its links
# point along +z at q = 0, so gravity is (0, 0, +9.81): then q = 0 is the hanging rest, as in robots/two_link.urdf
# (joints, frames and link masses: ilcrun info --urdf example-robot-data:double_pendulum_description/urdf/
# double_pendulum_simple.urdf). Springs and dampers come from here (Pinocchio ignores the URDF's
# <dynamics damping>); joint1 is driven, joint2 passive; y = q1 + q2 (tip orientation) as in the paper.
#   * kappa rule on negative scales only: with two_link's weights [40, 15, 1] the default grid [-0.99, 1] takes a
#     positive Gamma_fb whose closed loop is barely stable, and learning diverged (ilcrun run
#     configs/double_pendulum.yaml --set "controller.feedback.upsilon=[40, 15, 1]"
#     --set controller.kappa_search.scale_max=1); the restriction keeps the scale negative when the weights change.
#   * feedback weights [160, 40, 1]: a smaller error in trial 0 within kappa than with [40, 15, 1].
#   * eps 0.7: the direct feedthrough of the trial map is (1 - eps)/(1 + Gamma_fb) < 1; with eps 0.4 it, and the
#     certificate's spectral radius, exceed 1 (ilcrun certify configs/double_pendulum.yaml --set controller.epsilon=0.4);
#     a 2 Hz input Q-filter.
#   * dt = 2 ms: the light arm's fastest closed-loop pole (the stability table) times dt stays inside RK4's
#     stability region; dt = 1 ms gives the same result (--set dt=0.001).
# Every figure of this case (the chosen Gamma_fb and ||K - K_fb||, the poles, the spectral radius and transient
# growth, the RMS per trial), measured rather than typed here:
#   ilcrun certify configs/double_pendulum.yaml
#   ilcrun run configs/double_pendulum.yaml
name: double_pendulum
robot:
  urdf: "example-robot-data:double_pendulum_description/urdf/double_pendulum_simple.urdf"
  actuated: [joint1]
  stiffness: [0.5, 0.5]        # K [N m/rad] (the paper's value; the elbow's sag at the final pose: q_eq of certify)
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
