# OpenCV DoG + RootSIFT, the strongest `max_keypoints` by DoG response.
output: feats-sift
model:
  name: sift
  max_keypoints: 2048
  rootsift: true
  contrast_threshold: 0.01
  edge_threshold: 10
  n_octave_layers: 3
preprocessing:
  grayscale: true
  resize_max: 1600
