"""Pipelines composed from the steps of mambaglue_loc (e.g. `python -m pipelines.aachen`)."""
