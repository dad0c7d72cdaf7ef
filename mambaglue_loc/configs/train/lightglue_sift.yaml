# The LightGlue preset on SIFT, same data, steps and seed as mambaglue_sift.yaml.
base: sift.yaml
model:
  preset: lightglue
