# MambaGlue for ALIKED at the paper's size, from LightGlue's released weights (issue 49):
# python -m mambaglue_loc.train --conf configs/train/mambaglue_aliked_ft.yaml --output runs/mambaglue_aliked_ft
base: aliked.yaml
model:
  preset: mambaglue
