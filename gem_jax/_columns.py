"""3-vectors stored as tuples of three arrays (one per coordinate, shape (N,)).

Per-correspondence arithmetic written this way stays elementwise under ``jax.vmap``.
With XLA:CPU's YNNPACK and Eigen dots, ``(N, 3) @ (3, 3)`` products became thousands of
tiny library calls under ``vmap``; with [`gem_jax.COMPILER_OPTIONS`][] (XLA's own loops
for dots) arrays are the faster form on the Sampson normal equations, so that hot path
(``_costs.sampson``) uses arrays (``docs/design.md``, "Dots where they replace
kernels")."""

import jax.numpy as jnp


def cols(x):
    """``(N, 3)`` array -> tuple of its three columns."""
    return tuple(jnp.unstack(x, axis=1))


def entries(R):
    """The entries of a (3, 3) matrix, ``E[i][j] = R[i, j]``: one operation to trace
    and lower where nine indexings were eighteen."""
    e = jnp.unstack(R.reshape(9))
    return e[0:3], e[3:6], e[6:9]


def mv(R, v):
    """``R v`` for a (3, 3) matrix and a tuple-vector."""
    E = entries(R)
    return tuple(E[i][0] * v[0] + E[i][1] * v[1] + E[i][2] * v[2] for i in range(3))


def cross(a, b):
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def add(*vs):
    return tuple(sum(v[i] for v in vs) for i in range(3))


def scale(s, v):
    return tuple(s * x for x in v)


def const(v):
    """A (3,) array as a tuple-vector that broadcasts against (N,) coordinates."""
    return tuple(jnp.unstack(v))
