"""gem_jax: relative pose of non-central and multi-camera systems in JAX, built on the
generalized essential matrix and its closed-form SVD (Miraldo & Araujo).

Conventions: Plücker lines ``l = (d, m)`` with unit ``d`` and ``m = c × d``; a pose
``(R, t)`` maps frame 1 to frame 2, ``X2 = R X1 + t``; then ``l2ᵀ 𝓔(R, t) l1 = 0``.
"""

from ._batch import batched as batched
from ._jit import COMPILER_OPTIONS as COMPILER_OPTIONS
from ._distributed import (
    broadcast_from_process_zero as broadcast_from_process_zero,
    gather_to_process_zero as gather_to_process_zero,
    process_indices as process_indices,
)
from ._conventions import (
    cam_from_rig as cam_from_rig,
    invert_pose as invert_pose,
    pinhole_bearings as pinhole_bearings,
    quaternion_from_rotation as quaternion_from_rotation,
    rig_camera as rig_camera,
    rotation_from_quaternion as rotation_from_quaternion,
)
from ._errors import RESULTS as RESULTS, result_names as result_names
from ._gem import (
    essential_matrix as essential_matrix,
    from_svd_params as from_svd_params,
    gem_eigh as gem_eigh,
    gem_matrix as gem_matrix,
    gem_residuals as gem_residuals,
    gem_svd as gem_svd,
    pose_from_gem as pose_from_gem,
    pose_from_svd_params as pose_from_svd_params,
    sigma_plus as sigma_plus,
    svd_params as svd_params,
    translation_frame as translation_frame,
)
from ._manifold import (
    GEMPoint as GEMPoint,
    GEMProjection as GEMProjection,
    local as local,
    pose_retract as pose_retract,
    project_to_gem as project_to_gem,
    retract as retract,
)
from ._plucker import (
    lines_from_points as lines_from_points,
    lines_from_rig as lines_from_rig,
    rays_from_rig as rays_from_rig,
    transform_lines as transform_lines,
)
from ._so3 import (
    frame_from_direction as frame_from_direction,
    nearest_rotation as nearest_rotation,
    rotation_angle as rotation_angle,
    skew as skew,
    so3_exp as so3_exp,
    so3_log as so3_log,
    vee as vee,
)

__version__ = "0.4.0"
"""The version of gem_jax: a string ``"major.minor.patch"``, the version in
``pyproject.toml``. Cite it with the paper (``CITATION.cff``)."""
from ._linear import linear_17pt as linear_17pt
from ._costs import (
    algebraic_residuals as algebraic_residuals,
    geometric_residuals as geometric_residuals,
    pivots as pivots,
)
from ._lineax import optimistix_gauss_newton as optimistix_gauss_newton
from ._refine import refine as refine
from ._constrained import constrained_17pt as constrained_17pt
from ._pipeline import estimate_relative_pose as estimate_relative_pose
from ._robust import (
    RobustPoseEstimate as RobustPoseEstimate,
    estimate_relative_pose_robust as estimate_relative_pose_robust,
)
from ._estimate import PoseEstimate as PoseEstimate
from . import sim as sim
