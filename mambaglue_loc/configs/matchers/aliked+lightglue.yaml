# LightGlue's RELEASED weights for ALIKED (cvg/LightGlue, Apache-2.0; hloc's aliked+lightglue),
# run by our model code: not trained here. Features: --extractor aliked.
output: matches-aliked-lightglue
model:
  name: learned
  preset: lightglue
  features: aliked
  weights: released:aliked_lightglue
  precision: auto
  model:
    depth_confidence: 0.95
    width_confidence: 0.99
    filter_threshold: 0.1
