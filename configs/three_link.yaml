# Three-link planar compliant arm (issue 6): robots/three_link.urdf (the paper's link values, three times),
# only the shoulder driven, elbow and wrist passive and elastic, output the tip orientation y = q1 + q2 + q3.
# Same law family and recipe as configs/two_link.yaml (kappa rule, acceleration-only learning, Q-filter,
# quasi-static u0); the values were chosen with `ilcrun certify`, the stability table and short searches:
#   * stiffness [0.5, 3, 1.5]: with K = 0.5 on every joint the elbow and wrist fold under the two distal links'
#     weight, and D(x) = [1 1 1] M^-1 S changes sign on the way to the tip at pi/2 (relative degree lost). The
#     stiffer passive joints keep D negative along the motion (ilcrun info configs/three_link.yaml: D(x0)).
#   * yf = pi/4 (not pi/2): at the pi/2 equilibrium the open loop is unstable and every stabilising feedback within
#     kappa amplifies the feedforward at DC, so acceleration-only learning anti-learns there (tried: eps, Q-filter
#     cut-offs, position weights of either sign -- all grow or stall; ilcrun certify configs/three_link.yaml
#     --set "reference.yf=[pi/2]"). At pi/4 the open loop is stable.
#   * feedback weights [80, 20, 1] with the kappa rule on a fine grid (the stable scales within kappa are small):
#     a smaller error than two_link's [40, 15, 1].
#   * eps 0.4 and a 1 Hz filter: with 2 Hz the RMS grows from the first trials and the run diverges (ilcrun run
#     configs/three_link.yaml --set controller.qfilter.cutoff=2); 0.7 Hz stalls.
# Every figure of this case (the chosen Gamma_fb and ||K - K_fb||, the poles, the spectral radius and transient
# growth, the RMS per trial; where the RMS levels off: --set iterations=40), measured rather than typed here:
#   ilcrun certify configs/three_link.yaml
#   ilcrun run configs/three_link.yaml
name: three_link
robot:
  urdf: three_link.urdf        # robots/three_link.urdf (zero angle = hanging down)
  actuated: [shoulder]
  stiffness: [0.5, 3.0, 1.5]   # K [N m/rad]: shoulder as in the paper, stiffer passive elbow and wrist
  damping: [0.1, 0.1, 0.1]     # H [N m s/rad], the paper's value
  gravity: [0, 0, -9.81]
output:
  C: [[1, 1, 1]]               # y = q1 + q2 + q3 (tip orientation)
reference:
  kind: min_jerk
  y0: [0]
  yf: [pi/4]
  tf: 3.0
horizon: 6.0
dt: 0.002
controller:
  epsilon: 0.4
  gain_rule: kappa
  kappa: 2.0
  kappa_search: {scale_min: -0.3, scale_max: 0.3, num: 601}   # the stable scales are small here: fine grid
  feedback:
    enabled: true
    upsilon: [80, 20, 1]
    scale: 1.0                 # ignored by gain_rule kappa (the chosen scale is recorded in the result file)
    loop: model
  feedforward:
    enabled: true
    upsilon: [0, 0, 1]         # acceleration error only (D < 0 while the static gain is positive, as for two_link)
    scale: 1.0
  qfilter: {order: 2, cutoff: 1.0, apply: input}
iterations: 10
u0: quasi_static
evaluation: true
