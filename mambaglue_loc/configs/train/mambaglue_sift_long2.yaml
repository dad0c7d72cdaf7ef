# Stages 33-34 of the shipped weights (docs/model_card.md): stages 31-32's recipe again, on
# 8,000 new pairs, from the step-27,500 weights that mambaglue_sift_long.yaml's run ends with:
#   python -m mambaglue_loc.train --conf configs/train/mambaglue_sift_long2.yaml \
#       --output runs/mambaglue_sift_long2 --threads 2
base: mambaglue_sift_long.yaml
seed: 4  # new pair draws (seeds 0-3 made the earlier caches)
# What mambaglue_sift_long.yaml's run ends with: the weights shipped at 7e5a4ac
init_weights: runs/mambaglue_sift_long/weights.pth
