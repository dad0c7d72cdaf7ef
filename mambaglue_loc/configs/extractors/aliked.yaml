# ALIKED (aliked-n16, kornia's network, LightGlue's released weights): hloc's aliked-n16 conf,
# at most 2,048 keypoints like our SIFT (hloc keeps every maximum above the threshold).
output: feats-aliked-n16
model:
  name: aliked
  model_name: aliked-n16
  max_keypoints: 2048
  detection_threshold: 0.2
  nms_radius: 2
preprocessing:
  grayscale: false
  resize_max: 1024
