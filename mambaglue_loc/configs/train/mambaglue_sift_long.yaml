# Stages 31-32 of the shipped weights (docs/model_card.md): one cosine schedule of the long
# chain's recipe (docs/training_log.md), sized for one session on 2 cores, from the step-23,900
# weights that mambaglue_sift.yaml's thirty stages end with:
#   python -m mambaglue_loc.train --conf configs/train/mambaglue_sift_long.yaml \
#       --output runs/mambaglue_sift_long --threads 2
base: sift.yaml
seed: 3  # new pair draws (seeds 0-2 made the earlier caches)
# What mambaglue_sift.yaml's run ends with: the same weights as
# `git show aeeee1a:mambaglue_loc/weights/mambaglue_sift.pth`
init_weights: runs/mambaglue_sift/weights.pth
cache_workers: 2
model:
  preset: mambaglue
data:
  homography:
    photo_dirs: [/usr/share/backgrounds, /usr/share/wallpapers, /usr/local/share/mambaglue-loc/photos]
    train_pairs: 8000
stages:
  - name: matching_long
    loss: matching
    loss_options: {unmatchable_weight: 4.0}
    data: homography
    steps: 3400
    batch_size: 4
    lr: 1.0e-4
    warmup: 50
  - name: confidence_long
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    steps: 200
    batch_size: 4
    lr: 1.0e-3
    warmup: 20
validate_every: 500
checkpoint_every: 50
