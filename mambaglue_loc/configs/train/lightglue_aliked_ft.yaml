# The fair control of mambaglue_aliked_ft.yaml: the released ALIKED LightGlue fine-tuned on the same
# pairs, steps, seed and teacher, so that a gain can be put down to the Mamba branch.
base: aliked.yaml
model:
  preset: lightglue
