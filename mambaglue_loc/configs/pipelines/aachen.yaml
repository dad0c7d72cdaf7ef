# Defaults of `python -m pipelines.aachen` (hloc's Aachen flow); command-line options win.
extractor: sift            # a preset of configs/extractors/
matcher: nn-ratio          # a preset of configs/matchers/
outputs: outputs/aachen-synthetic
num_covis: 20              # database pairs per image, from the poses of the reference model
pairs_rotation_threshold: 30.0  # degrees; db pairs only between similar viewing directions
num_loc: 20                # database images retrieved per query (VLAD)
retrieval:
  num_words: 64
  seed: 0
triangulation: poses       # a preset of triangulation.confs: poses (epipolar check) or colmap
localization:
  ransac_thresh: 12.0      # pixels, as hloc on Aachen
  covisibility_clustering: false
  min_num_inliers: 6        # fewer RANSAC inliers -> not localized (pose of the top db image)
  random_seed: 0
synthetic:                 # the scene generated when no --dataset is given
  seed: 0
ray: null                  # Ray cluster for features, matching, localization: local, auto, host:6379
workers: null              # side by side: threads here (null: one per core), or Ray actors with ray
visualize: 3               # with --visualize: PNGs of this many day and night queries
