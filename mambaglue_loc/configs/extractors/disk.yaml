# DISK (kornia's network, the released depth weights): hloc's disk conf, at most 2,048
# keypoints like our SIFT (hloc: 5,000).
output: feats-disk
model:
  name: disk
  max_keypoints: 2048
  nms_window_size: 5
  detection_threshold: 0.0
preprocessing:
  grayscale: false
  resize_max: 1600
