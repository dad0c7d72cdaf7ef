# Stages 31-32 of the shipped LightGlue preset: mambaglue_sift_long.yaml's data, steps and
# seed, from the step-23,900 weights of lightglue_sift.yaml's run:
#   python -m mambaglue_loc.train --conf configs/train/lightglue_sift_long.yaml \
#       --output runs/lightglue_sift_long --threads 2
base: mambaglue_sift_long.yaml
# What lightglue_sift.yaml's run ends with: the same weights as
# `git show aeeee1a:mambaglue_loc/weights/lightglue_sift.pth`
init_weights: runs/lightglue_sift/weights.pth
model:
  preset: lightglue
