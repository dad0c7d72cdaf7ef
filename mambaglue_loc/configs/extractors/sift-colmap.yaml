# COLMAP's SIFT through pycolmap (CPU), RootSIFT descriptors.
output: feats-sift-colmap
model:
  name: sift-colmap
  max_keypoints: 2048
  rootsift: true
preprocessing:
  grayscale: true
  resize_max: 1600
