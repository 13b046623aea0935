name: schema2_base
robot: {urdf: two_link.urdf, actuated: [shoulder], stiffness: [0.5, 0.5], damping: [0.1, 0.1], gravity: [0, 0, -9.81]}
output: {C: [[1, 1]]}
reference: {kind: min_jerk, y0: [0], yf: [0.5], tf: 0.2}
horizon: 0.3
dt: 0.01
controller:
  epsilon: 0.9
  kappa: 2.0
  feedback: {enabled: true, upsilon: [20, 10, 1], scale: -0.5}
  feedforward: {enabled: true, upsilon: [10, 1, 1], scale: 1.0}
iterations: 2
evaluation: true
