import os

# The estimators' compiler options (gem_jax.COMPILER_OPTIONS) for every compilation in
# the tests, including the tests' own jax.jit: about half the XLA compile time. And
# LLVM's optimization level 0 for the tests only: XLA's own (HLO) passes still run and
# the arithmetic is the same, but the machine code is not optimized. Measured: the
# vmapped robust estimator compiles in 15.4 s instead of 32.7 s, the pipeline in 6.2 s
# instead of 14.2 s; the pipeline then runs 4x slower (1690 against 426 us per
# problem), which small test batches do not feel; the suite took 8 min 10 s instead
# of 14 min 26 s (same machine, same session). Users keep the default level.
# (The first flag only where this jaxlib has it: gem_jax._compile. Importing gem_jax
# does not start a JAX backend, which reads XLA_FLAGS when it starts.)
from gem_jax._compile import XLA_FLAGS  # noqa: E402

os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), XLA_FLAGS,
                                    "--xla_backend_optimization_level=0"]).strip()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import gem_jax as gj  # noqa: E402

TAUS = [0.0, 1e-12, 1e-6, 1e-2, 0.7, 3.0, 50.0, 1e3]
ANGLES = [0.0, 1e-9, 1e-4, 0.5, 2.0, np.pi - 1e-6, np.pi]


def make_poses(seed=0, n_random=8):
    """Rotations and translations covering the edge cases: ‖t‖ from 0 to 1e3 and
    rotation angles from 0 to π, plus random ones. Returns (R (n,3,3), t (n,3))."""
    rng = np.random.default_rng(seed)
    Rs, ts = [], []
    for tau in TAUS:
        for ang in ANGLES:
            ax = rng.normal(size=3)
            ax /= np.linalg.norm(ax)
            d = rng.normal(size=3)
            d /= np.linalg.norm(d)
            Rs.append(np.asarray(gj.so3_exp(jnp.asarray(ang * ax))))
            ts.append(tau * d)
    for _ in range(n_random):
        Rs.append(np.asarray(gj.so3_exp(jnp.asarray(rng.normal(size=3)))))
        ts.append(rng.normal(size=3) * rng.uniform(0, 5))
    return jnp.asarray(np.stack(Rs)), jnp.asarray(np.stack(ts))


@pytest.fixture(scope="session")
def poses():
    return make_poses()


def tol(dtype):
    return 1e-11 if jnp.dtype(dtype) == jnp.float64 else 2e-5
