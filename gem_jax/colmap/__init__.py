"""``gem_jax.colmap``: rig-aware geometric verification of a COLMAP project, written back
into its database so that COLMAP's mappers use it.

Needs pycolmap (4.2 or later) and tqdm: ``pip install "gem_jax[colmap]"``. ``import
gem_jax`` never imports this module. From the command line:
``python -m gem_jax.colmap database.db`` (it verifies in place: keep a copy).
"""

import re as _re

try:
    import pycolmap as _pycolmap
    import tqdm as _tqdm  # noqa: F401
except ImportError as _e:
    raise ImportError(
        'gem_jax.colmap needs pycolmap and tqdm: pip install "gem_jax[colmap]"'
    ) from _e

_v = _re.match(r"(\d+)\.(\d+)", _pycolmap.__version__)
if _v is None or (int(_v[1]), int(_v[2])) < (4, 2):
    raise ImportError(
        f"gem_jax.colmap needs pycolmap 4.2 or later (rigs and frames), found "
        f'{_pycolmap.__version__}: pip install "gem_jax[colmap]"'
    )

from ._database import FramePairs as FramePairs, Rays as Rays, read_database as read_database
from ._verify import RigPose as RigPose, estimate_frame_pairs as estimate_frame_pairs
from ._write import (
    two_view_geometries as two_view_geometries,
    write_two_view_geometries as write_two_view_geometries,
)
from ._project import (
    VerificationSummary as VerificationSummary,
    checkpoint_path as checkpoint_path,
    verify_database as verify_database,
    write_poses as write_poses,
)
