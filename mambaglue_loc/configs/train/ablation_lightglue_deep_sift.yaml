# The paper's ablation "LightGlue with the deep confidence regressor": the shipped LightGlue
# preset's matching weights (lightglue_sift), frozen, with MambaGlue's deep heads
# (d -> d/2 -> d/4 -> 1) trained by the confidence stage alone (the recipe of the shipped
# confidence stages: change_weight 10, lr 1e-3), 60 + 40 steps of 4 of 400 homography pairs of
# the training photos (sized for 2 shared CPU cores, 11-28 s a step there; after the first 60
# the heads still ranked changing points above final ones, ranking AUC 0.32 on validation):
#   python -m mambaglue_loc.train --conf configs/train/ablation_lightglue_deep_sift.yaml \
#       --output runs/lightglue_deep_sift --threads 1
# then copy runs/lightglue_deep_sift/weights.pth to mambaglue_loc/weights/lightglue_deep_sift.pth.
# Not a lightglue_* twin recipe (no MambaGlue run shares it), hence its name.
base: sift.yaml
init_weights: lightglue_sift
init_skip: [confidence.]  # the linear heads do not fit the deep ones: those start untrained
model:
  preset: lightglue
  confidence_head: deep
data:
  homography:
    train_pairs: 400
    val_pairs: 32
stages:
  - name: confidence_deep
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 400
    steps: 60
    batch_size: 4
    lr: 1.0e-3
    warmup: 10
  - name: confidence_deep_2
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 400
    steps: 40
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
validate_every: 60
checkpoint_every: 50
precision: fp32
