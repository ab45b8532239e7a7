"""6D needle pose estimation (the paper's Phase B): segmentation -> flood-fill -> stereo ->
skeleton -> RANSAC circle -> EKF -> tip refinement. Entry points: ``core.needle.pipeline``
(``measure_needle``, ``estimate_needle``, ``NeedleEstimator`` for pairs as they arrive,
``EstimateCancelled``, ``pipeline_config``) and the result types in
``core.needle.pose`` (``NeedlePose``, ``NeedleNotFound``).
"""
