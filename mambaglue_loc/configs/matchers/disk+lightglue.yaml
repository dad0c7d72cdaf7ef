# LightGlue's RELEASED weights for DISK (cvg/LightGlue, Apache-2.0; hloc's disk+lightglue),
# run by our model code: not trained here. Features: --extractor disk.
output: matches-disk-lightglue
model:
  name: learned
  preset: lightglue
  features: disk
  weights: released:disk_lightglue
  precision: auto
  model:
    depth_confidence: 0.95
    width_confidence: 0.99
    filter_threshold: 0.1
