# The paper's case (Sec. IV) made to meet its four claims at once (issue 3):
#   RMS <= 0.002 rad at the 10th iteration, final equilibrium stable under the implemented feedback,
#   ||K - K_fb||_2 <= kappa = 2, and back within 0.01 rad of y_f after the 0.8 rad kick at t = 6 s.
# Same robot, trajectory, horizon, disturbance, eps-rule (6) and iteration count as the paper.
# Departures from the literal gains (configs/two_link_literal.yaml), each needed, see the README:
#   * feedback scale Gamma_fb < 0 chosen by gain_rule: kappa (largest |Gamma_fb| with a stable equilibrium and
#     ||K - K_fb|| <= kappa); Gamma_fb = 1 is positive feedback here because D(x) < 0;
#   * feedback weights [40, 15, 1] instead of Table I's [20, 10, 1] (faster slowest closed-loop pole within kappa);
#   * feedforward learning on the acceleration error only ([0, 0, 1]); Table I's [10, 1, 1] anti-learns at low
#     frequency because D(x) < 0 while the static gain is positive;
#   * epsilon = 0.4 and a zero-phase 2 Hz Q-filter: the lifted trial map then has spectral radius < 1 and little
#     transient growth (ilcrun certify); eps = 0.9 without a filter grows in the later iterations;
#   * initial guess u0 = the quasi-static input of the model (the paper leaves u_0 arbitrary, footnote 2);
#   * the algebraic loop of the feedback term is broken with the measured y'' of the previous step instead of the
#     model's prediction: same result on the nominal plant, and no model-error bias (README, model error).
# Found by benchmarks/paper_case_search.py (results in benchmarks/results/).
# Every figure of this case (the chosen Gamma_fb and ||K - K_fb||, the poles, the spectral radius and transient
# growth, the RMS per trial and the recovery after the kick), measured rather than typed here:
#   ilcrun certify configs/two_link.yaml
#   ilcrun run configs/two_link.yaml
name: two_link
robot:
  urdf: two_link.urdf          # robots/two_link.urdf (zero angle = hanging down)
  actuated: [shoulder]
  stiffness: [0.5, 0.5]        # K [N m/rad]
  damping: [0.1, 0.1]          # H [N m s/rad]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1]]                  # y = q1 + q2 (tip orientation)
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/2]
  tf: 3.0
horizon: 10.0
dt: 0.001
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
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
