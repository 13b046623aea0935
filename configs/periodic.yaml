# A periodic task (the classic ILC setting) on the paper's arm: the tip orientation swings from hanging (0) to pi/3
# and back with minimum-jerk moves, a 0.5 s rest at each end, period 4 s, repeated 3 times. The horizon is derived:
# repetitions x period = 12 s (a horizon given in the file must equal it). The law is the recipe of two_link.yaml
# (kappa rule, previous-step loop, acceleration-only learning, 2 Hz Q-filter, quasi-static u0). The reference ends
# at rest at y0 = 0, so the "final equilibrium" of the stability report is the hanging rest.
name: periodic
robot:
  urdf: two_link.urdf
  actuated: [shoulder]
  stiffness: [0.5, 0.5]
  damping: [0.1, 0.1]
output:
  C: [[1, 1]]
reference:
  kind: periodic
  shape: point_to_point        # or sines: y0 + sum_k amplitude_k sin(2 pi k t / period + phase_k)
  y0: [0]
  yf: [pi/3]
  hold: 0.5                    # rest at yf and at y0 in every period [s]
  period: 4.0                  # [s]; dt must divide it
  repetitions: 3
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
