"""2D stitching of ToF amplitude images: pose binning, SIFT + robust homographies, panoramas,
homography decomposition checked against the tracker.

Entry points: :func:`pipelines.stitching.run.run_stitching` (Session + StitchConfig -> StitchResult),
:func:`pipelines.stitching.run.stitch_stage` (run + write + report items, for `scanmap reconstruct`),
:func:`pipelines.stitching.run.write_outputs` and :func:`pipelines.stitching.run.report_items`.
"""
