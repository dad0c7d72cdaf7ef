# A probe, not the shipped weights (docs/training_log.md, "The long chain's recipe, run again"):
#   python -m mambaglue_loc.train --conf configs/train/mambaglue_sift_long.yaml \
#       --output runs/mambaglue_sift_long --threads 2
# One cosine schedule of the long chain's recipe from the step-23,900 weights, sized for one
# session on 2 cores. The chain itself lived in the ignored runs/ and was lost with it.
base: sift.yaml
seed: 3  # new pair draws (seeds 0-2 made the earlier caches)
init_weights: mambaglue_sift  # step 23,900: `git show aeeee1a:mambaglue_loc/weights/mambaglue_sift.pth`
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
