# Defaults of `python -m pipelines.sfm` (your own photos -> SfM -> localization); options win.
extractor: aliked          # a preset of configs/extractors/: learned features work on real photos
matcher: null              # a preset of configs/matchers/; null: the extractor's (aliked+lightglue)
outputs: outputs/sfm
pairs: auto                # exhaustive up to exhaustive_max images, VLAD retrieval above
exhaustive_max: 30         # 30 images = 435 pairs; retrieval pairs each image with num_matched
num_matched: 20            # retrieval: most similar images paired with each image
num_loc: 10                # --queries: database images retrieved per query (VLAD)
retrieval:
  num_words: 64
  seed: 0
camera_mode: AUTO          # pycolmap.CameraMode: AUTO, SINGLE, PER_FOLDER, PER_IMAGE
seed: 0                    # every RANSAC of the verification and of the mapper
threads: 1                 # mapper threads: 1 = the same model in every run; -1 = all cores
triangulation: colmap      # a preset of triangulation.confs (RANSAC verification, max_error)
mapper: {}                 # more pycolmap.IncrementalPipelineOptions, e.g. {min_model_size: 3}
localization:
  ransac_thresh: 12.0      # pixels, as hloc
  covisibility_clustering: false
  min_num_inliers: 6
  random_seed: 0
report:
  queries: 6               # query cards in report.html
  pairs: 3                 # database pairs drawn in report.html
