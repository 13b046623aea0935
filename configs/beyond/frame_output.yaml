# A frame output (issue 22's acceptance): the shipped two-link arm of configs/two_link.yaml with softer springs
# (stiffness [0.3, 0.3]) and the horizontal position x of its tip frame as the output (output.kind:
# frame_position, y = h(q) from Pinocchio's forward kinematics, nonlinear in q) moved from 0 to 0.12 m in 2 s. The
# path diagnosis (D along the path, zeros, the final pose's stability): `ilcrun info configs/beyond/frame_output.yaml`;
# measured (tune, certify and run of the tuned file): `python benchmarks/beyond_acceptance.py` ->
# benchmarks/results/beyond_acceptance.json. The controller section is only the starting point of `ilcrun tune`.
name: frame_output
robot:
  urdf: two_link.urdf          # robots/two_link.urdf (zero angle = hanging down)
  actuated: [shoulder]
  stiffness: [0.3, 0.3]        # K [N m/rad]
  damping: [0.1, 0.1]          # H [N m s/rad]
  gravity: [0, 0, -9.81]
output:
  kind: frame_position
  frame: tip
  components: [x]              # y = x of the tip [m] (base frame)
reference:
  kind: min_jerk
  y0: [0]
  yf: [0.12]
  tf: 2.0
horizon: 5.0
dt: 0.001
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  feedback:
    enabled: true
    upsilon: [40, 15, 1]
    scale: 1.0
    loop: previous_step
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]
    scale: 1.0
  qfilter: {order: 2, cutoff: 2.0, apply: input}
iterations: 10
u0: quasi_static
evaluation: false
