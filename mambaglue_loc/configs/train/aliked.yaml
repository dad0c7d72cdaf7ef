# Shared by mambaglue_aliked_ft.yaml and its fair control lightglue_aliked_ft.yaml: both start from
# LightGlue's released ALIKED weights (MambaGlue through start_from_lightglue: its Mamba branch
# and deep heads enter at zero), see the same ALIKED pairs, steps and seed, and are pulled
# towards the released LightGlue's assignment by the same distillation term.
seed: 0
cache_dir: runs/cache
cache_shards: 2
model:
  features: aliked  # d 256, 9 layers, 4 heads, no scale / orientation (models.mambaglue.FEATURES)
init_weights: released:aliked_lightglue
teacher: released:aliked_lightglue
data:
  homography:
    extractor: aliked
    photo_dirs: [/usr/share/backgrounds, /usr/share/wallpapers, /usr/local/share/mambaglue-loc/photos]
    val_percent: 20
    max_side: 1280
    min_photo_keypoints: 400
    image_size: [640, 480]
    min_scale: 0.5
    max_angle: 25
    perspective: 0.12
    night_probability: 0.3
    max_keypoints: 512
    positive_threshold: 3.0
    negative_threshold: 5.0
    min_matches: 16
    train_pairs: 2000
    val_pairs: 96
  scenes:
    extractor: aliked
    scene_seeds: [101, 102, 103, 104, 105, 106, 107, 108]
    val_scene_seeds: [201, 202]
    image_size: [640, 480]
    focal: 525.0
    night_probability: 0.4
    max_keypoints: 512
    positive_threshold: 3.0
    negative_threshold: 5.0
    min_matches: 16
    pairs_per_scene: 50
    train_pairs: 400
    val_pairs: 60
stages:
  # Stage 1 of the paper (matching), at a tenth of the released model's learning rate, with
  # the distillation term: the ground truth of our pairs teaches the Mamba branch, the teacher
  # keeps what the released weights learned on MegaDepth.
  - name: matching
    loss: matching
    loss_options: {distill_weight: 0.5}
    data: homography
    steps: 600
    batch_size: 2
    lr: 1.0e-5
    warmup: 50
  - name: scenes
    loss: matching
    loss_options: {distill_weight: 0.5}
    data: scenes
    steps: 200
    batch_size: 2
    lr: 1.0e-5
    warmup: 0
  # Stage 2: the confidence heads (MambaGlue's deep regressor; the control's linear heads).
  - name: confidence
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    steps: 200
    batch_size: 2
    lr: 1.0e-4
    warmup: 0
validate_every: 50
checkpoint_every: 25
precision: bf16  # autocast where the hardware has bf16 (CUDA, AMX / AVX-512-BF16); else fp32
