"""``gem_jax.sim``: synthetic generalized-camera problems and error metrics."""

from ._sim import (
    MATCH_KINDS as MATCH_KINDS,
    MatchedProblem as MatchedProblem,
    Problem as Problem,
    Rig as Rig,
    auroc as auroc,
    make_matched_problem as make_matched_problem,
    make_problem as make_problem,
    make_rig as make_rig,
    random_rotation as random_rotation,
    rotation_error_deg as rotation_error_deg,
    rotation_from_rpy as rotation_from_rpy,
    translation_errors as translation_errors,
)
