# small run of the paper's arm for the schema-2 fixture (tests/data/schema2_run.h5)
name: schema2_run
robot:
  urdf: two_link.urdf
  actuated: [shoulder]
  stiffness: [0.5, 0.5]
  damping: [0.1, 0.1]
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1]]
reference: {kind: min_jerk, y0: [0], yf: [0.5], tf: 0.2}
horizon: 0.3
dt: 0.01
controller:
  epsilon: 0.9
  feedback: {enabled: true, upsilon: [20, 10, 1], scale: -0.5}
  feedforward: {enabled: true, upsilon: [10, 1, 1], scale: 1.0}
  qfilter: {order: 2, cutoff: 5.0, apply: input}
iterations: 2
noise: {std: [1.0e-4, 1.0e-3, 1.0e-2], seed: 3}
evaluation: true
disturbances:
  - {kind: displacement, t: 0.25, joints: [shoulder], delta: [0.1], apply: evaluation}
