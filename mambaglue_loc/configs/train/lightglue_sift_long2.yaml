# Stages 33-34 of the shipped LightGlue preset: mambaglue_sift_long2.yaml's data, steps and
# seed, from the step-27,500 weights of lightglue_sift_long.yaml's run:
#   python -m mambaglue_loc.train --conf configs/train/lightglue_sift_long2.yaml \
#       --output runs/lightglue_sift_long2 --threads 2
base: mambaglue_sift_long2.yaml
# What lightglue_sift_long.yaml's run ends with: the weights shipped at 7e5a4ac
init_weights: runs/lightglue_sift_long/weights.pth
model:
  preset: lightglue
