# MambaGlue with the weights trained here for SIFT (mambaglue_loc/weights/mambaglue_sift.pth).
output: matches-mambaglue
model:
  name: learned
  preset: mambaglue
  features: sift
  precision: auto
  model:
    depth_confidence: 0.95
    width_confidence: 0.99
    filter_threshold: 0.1
