# The LightGlue preset of the same model code, trained here on the same budget for SIFT.
output: matches-lightglue
model:
  name: learned
  preset: lightglue
  features: sift
  precision: auto
  model:
    depth_confidence: 0.95
    width_confidence: 0.99
    filter_threshold: 0.1
