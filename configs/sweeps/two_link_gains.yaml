# Gain grid of the paper's case (configs/two_link.yaml: 10 s horizon, dt = 1 ms, 10 iterations).
# The literal Table I law diverges in trial 0 (D(x) < 0 along the motion, see the README), so this sweep
# uses the variant that learns: feedback scale Gamma_fb in [-0.9, 0] and feedforward on the acceleration
# error only (upsilon [0, 0, 1], an axis of one value), against the learning rate epsilon.
#   ilcrun sweep configs/sweeps/two_link_gains.yaml          -> results/two_link_gains.h5
base: ../two_link.yaml
axes:
  controller.feedback.scale: {start: -0.9, stop: 0.0, num: 10}
  controller.epsilon: [0.3, 0.5, 0.7, 0.9]
  controller.feedforward.upsilon: [[0, 0, 1]]
mode: grid
store: summary
tol: 0.002
