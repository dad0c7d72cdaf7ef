"""Training of MambaGlue and the LightGlue preset: data, ground truth, losses, loop."""
