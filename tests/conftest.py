import atexit
import os
import shutil
import tempfile

# The estimators' compiler options (gem_jax.COMPILER_OPTIONS) for every compilation in
# the tests, including the tests' own jax.jit: about half the XLA compile time. And
# LLVM's optimization level 0 for the tests only: XLA's own (HLO) passes still run, so
# the operations are the same, but the machine code is not optimized, and a product
# added to a sum is then rounded twice where the default level fuses it into one
# multiply-add (``x * y + z`` differs in the last bit in a quarter of the entries): the
# tests' figures can differ from a user's in the last bits, and their tolerances allow
# for that. Measured: the vmapped robust estimator compiles in 15.4 s instead of 32.7 s,
# the pipeline in 6.2 s instead of 14.2 s; the pipeline then runs 4x slower (1690
# against 426 us per problem), which small test batches do not feel; the suite took
# 8 min 10 s instead of 14 min 26 s (same machine, back to back). Users keep the
# default level.
# (The first flag only where this jaxlib has it: gem_jax._jit. Importing gem_jax
# does not start a JAX backend, which reads XLA_FLAGS when it starts.)
from gem_jax._jit import XLA_FLAGS  # noqa: E402

os.environ["XLA_FLAGS"] = " ".join([os.environ.get("XLA_FLAGS", ""), XLA_FLAGS,
                                    "--xla_backend_optimization_level=0"]).strip()

# One persistent compilation cache for the whole run, in a new temporary folder: the
# two workers and the processes that tests start (the docs' blocks, the sweeps killed and
# resumed, the sweeps across processes) compile many of the same programs. Every
# program goes in, the small ones of eager operations too: a reader of the cache pays
# a file read for each instead of a compilation of tens of milliseconds. The process
# that starts pytest makes it before it starts the workers, which inherit it.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    _CACHE = tempfile.mkdtemp(prefix="gem_jax_tests_jit_")
    atexit.register(shutil.rmtree, _CACHE, ignore_errors=True)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _CACHE
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
# As optimistix's tests: broadcasting between arrays of different ranks raises, so that
# a (3, 3) times a (3,) is written out where it is meant.
jax.config.update("jax_numpy_rank_promotion", "raise")

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402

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


# Shared by the estimator test files.
N = 40  # correspondences per problem, unless a test says otherwise


def problems(n, seed=0, **kw):
    """``n`` problems of :func:`gem_jax.sim.make_problem` (batched leaves)."""
    keys = jax.random.split(jax.random.key(seed), n)
    return jax.vmap(lambda k: sim.make_problem(k, **kw))(keys)


# The error measures as compiled programs (eagerly, each of their operations would compile
# on its own, for each batch size).
_rotation_errors = jax.jit(jax.vmap(sim.rotation_error_deg))
_direction_errors = jax.jit(jax.vmap(lambda t, t_true: sim.translation_errors(t, t_true)[2]))


def errors(est, probs):
    """Rotation errors (deg) and translation errors (units of t) per problem."""
    re = _rotation_errors(est.R, probs.R)
    return np.asarray(re), np.linalg.norm(np.asarray(est.t) - np.asarray(probs.t), axis=1)


def codes(est):
    """The names of an estimate's result codes (``"successful"``, ...), of its batch's
    shape: :func:`gem_jax.result_names`."""
    return gj.result_names(est.result)


def direction_error_deg(t, t_true):
    return np.asarray(_direction_errors(jnp.atleast_2d(t), jnp.atleast_2d(t_true)))


# The two pytest-xdist workers take one file at a time, in collection order
# (``--no-loadscope-reorder`` in pyproject.toml), each holding the next file while it
# runs one: longest first balances them. Seconds per file in one run (`--durations=0`,
# summed): test_robust 128, test_docs 126, test_experiments 121, test_estimators 85,
# test_refinement 82, test_properties 34, test_batch 19, test_core 19, test_colmap 16,
# test_sim 15, test_paper 5. Files not listed run last.
_FILE_ORDER = ["test_robust.py", "test_docs.py", "test_experiments.py", "test_estimators.py",
               "test_refinement.py", "test_properties.py", "test_batch.py", "test_core.py",
               "test_colmap.py", "test_sim.py", "test_paper.py", "test_conventions.py",
               "test_layout.py", "test_reference.py"]


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(_FILE_ORDER)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
