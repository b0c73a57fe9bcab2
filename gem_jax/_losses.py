"""Robust losses of squared residuals, PoseLib's and Ceres' losses of the same names at
the same scale: each a small object with ``loss`` (``ρ(r²)``) and ``weight``
(``ρ'(r²)``, the weight of iteratively reweighted least squares).

For a scale ``s`` (``s2 = s²``, in the residuals' unit) every loss has ``ρ(r²) ≈ r²``
for ``r ≪ s``, and the gradient of ``½ Σ w ρ(r²)`` is ``Σ w ρ'(r²) r ∂r``. The Hessian's
own weight, ``ρ' + 2 r² ρ''``, is negative in Cauchy's tail and zero in Huber's and the
truncated one's: a start with every residual beyond ``s`` would have no curvature at
all, so the solvers keep ``ρ'`` where ``ρ'' < 0``, as Ceres does.
"""

import abc
from typing import Literal

import equinox as eqx
import jax.numpy as jnp

LossName = Literal["squared", "huber", "cauchy", "tls"]


class AbstractLoss(eqx.Module):
    """A robust loss ``ρ`` of a squared residual ``r2`` at the squared scale ``s2``."""

    @abc.abstractmethod
    def loss(self, r2, s2):
        """``ρ(r²)``, the same shape as ``r2``."""

    @abc.abstractmethod
    def weight(self, r2, s2):
        """``ρ'(r²)``, the same shape as ``r2``."""


class SquaredLoss(AbstractLoss):
    """``ρ(r²) = r²`` (least squares; the scale is not used)."""

    def loss(self, r2, s2):
        return r2

    def weight(self, r2, s2):
        return jnp.ones_like(r2)


class HuberLoss(AbstractLoss):
    """``ρ(r²) = r²`` up to ``s``, ``2 s |r| − s²`` beyond."""

    def loss(self, r2, s2):
        far = r2 > s2
        return jnp.where(far, 2 * jnp.sqrt(s2) * _beyond(r2, s2) - s2, r2)

    def weight(self, r2, s2):
        return jnp.where(r2 > s2, jnp.sqrt(s2) / _beyond(r2, s2), 1.0)


def _beyond(r2, s2):
    """``|r|`` where ``r² > s²``, else ``s`` (a square root safe to differentiate)."""
    return jnp.sqrt(jnp.where(r2 > s2, r2, s2))


class CauchyLoss(AbstractLoss):
    """``ρ(r²) = s² log(1 + r²/s²)``."""

    def loss(self, r2, s2):
        return s2 * jnp.log1p(r2 / s2)

    def weight(self, r2, s2):
        return 1.0 / (1.0 + r2 / s2)


class TruncatedLoss(AbstractLoss):
    """Truncated least squares, ``ρ(r²) = min(r², s²)``."""

    def loss(self, r2, s2):
        return jnp.where(r2 < s2, r2, s2)

    def weight(self, r2, s2):
        return (r2 < s2).astype(r2.dtype)


LOSSES: dict[str, AbstractLoss] = {
    "squared": SquaredLoss(), "huber": HuberLoss(), "cauchy": CauchyLoss(),
    "tls": TruncatedLoss(),
}


def get_loss(name: str) -> AbstractLoss:
    """The loss named ``name`` (a key of ``LOSSES``); ``ValueError`` otherwise."""
    if name not in LOSSES:
        raise ValueError(f"`loss` must be one of {tuple(LOSSES)}, got {name!r}.")
    return LOSSES[name]
