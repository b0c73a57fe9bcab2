"""The robust estimator in parts: the loop and its stopping rule (``loop``), the sampler
(``sampler``), hypotheses from the minimal solvers (``hypotheses``), scoring and local
optimization (``scoring``), the degeneracy tests (``degeneracy``), and the estimator that
assembles them (``estimator``)."""

from .estimator import (
    RobustPoseEstimate as RobustPoseEstimate,
    estimate_relative_pose_robust as estimate_relative_pose_robust,
)
