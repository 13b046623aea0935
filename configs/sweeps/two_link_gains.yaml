# Gain grid of the paper's case (configs/two_link.yaml: 10 s horizon, dt = 1 ms, 10 iterations, 0.8 rad kick at
# t = 6 s in the evaluation rollout). The literal Table I law diverges in trial 0 (D(x) < 0 along the motion, see
# docs/tutorials/paper-case.md), so the grid is over the variants that learn: feedback scale Gamma_fb in [-0.9, 0] (gain_rule paper:
# the base's gain_rule kappa would choose the scale itself) against the learning rate epsilon, with feedforward
# learning on the acceleration error only (upsilon [0, 0, 1]; one-value axes pin these whatever the base says).
#   ilcrun sweep configs/sweeps/two_link_gains.yaml          -> results/two_link_gains.h5
base: ../two_link.yaml
axes:
  controller.feedback.scale: {start: -0.9, stop: 0.0, num: 10}
  controller.epsilon: [0.2, 0.5, 0.9]
  controller.gain_rule: [paper]
  controller.feedforward.upsilon: [[0, 0, 1]]
mode: grid
store: summary
tol: 0.002
