# Shared by mambaglue_sift.yaml and lightglue_sift.yaml: the same data, steps, seed and model
# size, so that the two presets are compared on equal terms.
seed: 0
cache_dir: runs/cache
cache_shards: 2
model:
  features: sift
  descriptor_dim: 128
  n_layers: 5
  num_heads: 4
data:
  homography:
    photo_dirs: [/usr/share/backgrounds, /usr/share/wallpapers]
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
    max_orientation_error: 30.0  # degrees; orientation-inconsistent matches are ignored
    min_matches: 16
    train_pairs: 11500  # the cache; each homography stage names how many of its first pairs it sees
    # A stage may change this conf for itself with `data_options` (say, negative_threshold):
    # it then trains and validates on a cache of its own.
    val_pairs: 96
  scenes:
    scene_seeds: [101, 102, 103, 104, 105, 106, 107, 108]
    val_scene_seeds: [201, 202]
    image_size: [640, 480]
    focal: 525.0
    night_probability: 0.4
    max_keypoints: 512
    positive_threshold: 3.0
    negative_threshold: 5.0
    max_orientation_error: 30.0
    min_matches: 16
    pairs_per_scene: 50
    train_pairs: 400
    val_pairs: 60
stages:
  - name: matching
    loss: matching
    data: homography
    train_pairs: 2000
    steps: 1800
    batch_size: 4
    lr: 3.0e-4
    warmup: 100
  - name: scenes
    loss: matching
    data: scenes
    steps: 450
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: confidence
    loss: confidence
    data: homography
    train_pairs: 2000
    steps: 150
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
  # The first three stages are the previous weights' whole run; these three continue it on
  # 10,000 distinct homography pairs (the 2,000 were being memorised: docs/training_log.md).
  - name: matching_10k
    loss: matching
    data: homography
    train_pairs: 10000
    steps: 2100
    batch_size: 4
    lr: 2.0e-4
    warmup: 50
  - name: scenes_2
    loss: matching
    data: scenes
    steps: 150
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  # The heads of `confidence` call every point final (ranking AUC 0.55): the points whose
  # match still changes (about 2%) weigh 10x here, over 1,200 steps (docs/training_log.md).
  - name: confidence_2
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 10000
    steps: 1200
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
  # From the wrong matches (77% are points with no true partner, docs/training_log.md): the
  # unmatchable terms weigh 2 per image instead of 1/2, on the first 2,000 homography pairs and
  # then the scenes, and the heads are retrained for the new matching layers.
  - name: matching_dustbin
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: homography
    train_pairs: 2000
    steps: 600
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: scenes_3
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: scenes
    steps: 150
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: confidence_3
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 2000
    steps: 600
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
  # The CPU probes (docs/training_log.md): the unmatchable terms keep weight 2 and the
  # homography stages see more distinct pairs each time, 3,080, 5,000, then 6,500 (and 8,500
  # and 11,500 below); at lr 1e-4. They ran at fp32 (an AVX2-only CPU).
  - name: matching_3k
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: homography
    train_pairs: 3080
    steps: 1600
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: scenes_4
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: scenes
    steps: 150
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: confidence_4
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 3080
    steps: 450
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
  - name: matching_5k
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: homography
    train_pairs: 5000
    steps: 2000
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: scenes_5
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: scenes
    steps: 150
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: confidence_5
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 5000
    steps: 300
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
  - name: matching_6k
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: homography
    train_pairs: 6500
    steps: 900
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: scenes_6
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: scenes
    steps: 100
    batch_size: 4
    lr: 1.0e-4
    warmup: 0
  - name: confidence_6
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 6500
    steps: 200
    batch_size: 4
    lr: 1.0e-3
    warmup: 0
  # Stages 19-21: on 8,500 pairs, each stage with a short warm-up, tried against the rise of
  # the validation loss after each fresh AdamW (it did not remove it: docs/training_log.md).
  - name: matching_8k
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: homography
    train_pairs: 8500
    steps: 2400
    batch_size: 4
    lr: 1.0e-4
    warmup: 50
  - name: scenes_7
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: scenes
    steps: 150
    batch_size: 4
    lr: 1.0e-4
    warmup: 20
  - name: confidence_7
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 8500
    steps: 250
    batch_size: 4
    lr: 1.0e-3
    warmup: 20
  # Stages 22-24: the same three on 11,500 pairs (the fifth CPU probe, docs/training_log.md).
  - name: matching_11k
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: homography
    train_pairs: 11500
    steps: 2400
    batch_size: 4
    lr: 1.0e-4
    warmup: 50
  - name: scenes_8
    loss: matching
    loss_options: {unmatchable_weight: 2.0}
    data: scenes
    steps: 150
    batch_size: 4
    lr: 1.0e-4
    warmup: 20
  - name: confidence_8
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 11500
    steps: 250
    batch_size: 4
    lr: 1.0e-3
    warmup: 20
  # Stages 25-26: the unmatchable terms weighted 4 per image, on the first 3,000 pairs (the sixth
  # CPU probe, docs/training_log.md): a move towards the dustbin, as stages 7-9 were. No scene
  # stage after it: at weight 4 it cost homography AUC, at weight 2 precision (the seventh probe).
  - name: matching_w4
    loss: matching
    loss_options: {unmatchable_weight: 4.0}
    data: homography
    train_pairs: 3000
    steps: 600
    batch_size: 4
    lr: 1.0e-4
    warmup: 50
  - name: confidence_9
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 3000
    steps: 250
    batch_size: 4
    lr: 1.0e-3
    warmup: 20
  # Stages 27-30: the same weight 4 on the first 6,000 pairs, 2,400 steps and then 1,500 more at
  # half the learning rate, each followed by a confidence stage (the eighth and ninth CPU probes,
  # docs/training_log.md): about a point more precision for as many correct matches.
  - name: matching_w4_6k
    loss: matching
    loss_options: {unmatchable_weight: 4.0}
    data: homography
    train_pairs: 6000
    steps: 2400
    batch_size: 4
    lr: 1.0e-4
    warmup: 50
  - name: confidence_10
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 6000
    steps: 250
    batch_size: 4
    lr: 1.0e-3
    warmup: 20
  - name: matching_w4_6k_b
    loss: matching
    loss_options: {unmatchable_weight: 4.0}
    data: homography
    train_pairs: 6000
    steps: 1500
    batch_size: 4
    lr: 5.0e-5
    warmup: 50
  - name: confidence_11
    loss: confidence
    loss_options: {change_weight: 10.0}
    data: homography
    train_pairs: 6000
    steps: 250
    batch_size: 4
    lr: 1.0e-3
    warmup: 20
validate_every: 150
checkpoint_every: 50
precision: bf16
