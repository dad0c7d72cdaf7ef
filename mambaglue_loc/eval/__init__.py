"""Evaluations of the matchers outside the localization pipeline (`eval.homography`)."""
