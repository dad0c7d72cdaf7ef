# MambaGlue on SIFT: python -m mambaglue_loc.train --conf configs/train/mambaglue_sift.yaml --output runs/mambaglue_sift
base: sift.yaml
model:
  preset: mambaglue
