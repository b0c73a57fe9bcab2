"""The similarity that conditions a two-frame problem: the lines' least-squares meeting
point moved to the origin and their RMS distance from it scaled to 1."""

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from . import _columns as V
from ._linalg import solve3
from ._so3 import skew


def lines_center(lines: Float[Array, "n 6"], w: Float[Array, " n"] | None = None):
    """Least-squares meeting point ``p`` of lines (minimizes ``Σ w ‖d × p + m‖²``, the
    squared distances for unit ``d``) and the (weighted) RMS distance of the lines
    from it; ``w`` defaults to ones.

    The RMS distance is 0 exactly when all lines pass through one point (central)."""
    w = jnp.ones(lines.shape[:1], lines.dtype) if w is None else w
    # The moments Σ w d dᵀ and Σ w d mᵀ as one product over the lines (one kernel),
    # Σ w d × m from the antisymmetric part of the second.
    G = (lines[:, :3] * w[:, None]).T @ lines
    S, DM = G[:, :3], G[:, 3:]
    b = jnp.stack([DM[1, 2] - DM[2, 1], DM[2, 0] - DM[0, 2], DM[0, 1] - DM[1, 0]])
    sw = jnp.sum(w)
    p = solve3(jnp.eye(3, dtype=lines.dtype) * sw - S, b)
    d, m = V.cols(lines[:, :3]), V.cols(lines[:, 3:])
    r = V.add(V.cross(d, V.const(p)), m)
    return p, jnp.sqrt(jnp.sum(w * V.dot(r, r)) / sw)


def is_central(lines1, lines2):
    """True when the lines of either frame all meet in one point (scale unobservable)."""
    (p1, _), (r1, r2) = jax.vmap(lines_center)(jnp.stack([lines1, lines2]))
    tol = 1e3 * jnp.finfo(lines1.dtype).eps * (1 + jnp.linalg.norm(p1))
    return (r1 <= tol) | (r2 <= tol)


class Conditioning(eqx.Module):
    """The similarity ``X' = k (X − c)``, the same in both frames.

    The same map in both frames keeps the structure of rigs: the identity pose stays
    ``(E, R) = (0, I)``, the spurious solution of locally central data, whose E-part
    the Li-Hartley-Kim elimination then discards."""

    c: Float[Array, "3"]
    k: Float[Array, ""]

    def lines(self, lines):
        d, m = lines[:, :3], lines[:, 3:]
        c = jnp.broadcast_to(self.c, d.shape)
        return jnp.concatenate([d, self.k * (m - jnp.cross(c, d))], -1)

    def pose_to_conditioned(self, R, t):
        return R, self.k * (R @ self.c + t - self.c)

    def pose_from_conditioned(self, R, t):
        return R, t / self.k - R @ self.c + self.c

    def points(self, X):
        """Points (N, 3) in conditioned coordinates."""
        return self.k * (X - self.c[None, :])

    def line_transform(self):
        """``T`` with ``l' = T l`` (6, 6)."""
        Z = jnp.zeros((3, 3), self.c.dtype)
        I = jnp.eye(3, dtype=self.c.dtype)
        return jnp.block([[I, Z], [-self.k * skew(self.c), self.k * I]])


def condition(lines1, lines2, w=None) -> Conditioning:
    """Move the origin to the lines' least-squares meeting point and scale so that the
    RMS distance of the lines from it is 1 (``k = 1`` for central data): the same
    numbers whatever the origin and the unit of length of the input. Rows of weight
    0 (padding) are left out."""
    both = jnp.concatenate([lines1, lines2], 0)
    mask = None if w is None else jnp.concatenate([w > 0, w > 0]).astype(lines1.dtype)
    c, r = lines_center(both, mask)
    ok = r > 1e3 * jnp.finfo(lines1.dtype).eps * (1 + jnp.linalg.norm(c))
    k = jnp.where(ok, 1.0 / jnp.where(ok, r, 1.0), 1.0)
    return Conditioning(c, k)
