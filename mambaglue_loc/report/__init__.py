"""report.html: one self-contained page that shows what a pipeline run produced.

It reads only the files the steps wrote (model, features, matches, pairs, localization log,
timings) and inlines everything: the figures as base64 JPEGs, the 3D view as a few lines of
hand-written canvas code (template.html) with its data as JSON, so the page opens offline and
weighs little (a few hundred kB). Sections: a summary naming what failed (the queries, linked to
their cards; the database images not registered); the tables the pipeline hands in (recall, or
the reconstruction summary); a rotatable view of the points and cameras, framed on the cameras
(`scene`), localized queries in orange and failures in red; per query (the failures of all
conditions first, worst first, then a few per condition) the query, the database image that
sees most of its correspondences, the inliers drawn and its verdict (`page`); the matches of a
few database pairs; the timings of each step.
"""

from .page import write_report
from .scene import scene_data

__all__ = ["scene_data", "write_report"]
