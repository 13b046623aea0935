base: schema2_base.yaml
axes:
  controller.kappa: [0.01, 5.0]
  controller.feedback.scale: [-0.5, -0.2]
