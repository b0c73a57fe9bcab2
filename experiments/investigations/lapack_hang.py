"""Minimal reproduction of a CPU deadlock in jaxlib's batched LAPACK kernels.

jaxlib 0.10's CPU LAPACK custom calls (eigh, solve, det, ...) split a batch over XLA's
intra-op thread pool and block the calling pool thread until the pieces finish. When
a jitted program runs at least as many independent batched LAPACK calls at once as
the pool has threads (one per core), every thread can end up waiting for work queued
behind it: the process hangs with the CPU idle (``py-spy dump --native`` shows
``tsl::BlockUntilReady``; gdb shows every ``tf_XLAEigen`` thread in
``jax::ParallelBatchMap`` → ``BlockingCounter::Wait``). gem_jax's estimators therefore
call no LAPACK routine (``gem_jax/_linalg.py``).

    python experiments/investigations/lapack_hang.py          # prints "no hang", or exits 1 with a traceback when hung
"""

import faulthandler
import sys
import time

import jax
import jax.numpy as jnp

jax.config.update("jax_enable_x64", True)

TIMEOUT_S = 60
BATCH, CHAINS, N = 256, 4, 9


def chain(a):
    w, v = jnp.linalg.eigh(a)
    x = jnp.linalg.solve(a + jnp.eye(N), v[..., :1])
    return jnp.sum(w) + jnp.sum(x) + jnp.sum(jnp.linalg.det(a[..., :3, :3]))


@jax.jit
def program(xs):
    return [chain(x) for x in xs]


def main():
    keys = jax.random.split(jax.random.key(0), CHAINS)
    xs = [jax.random.normal(k, (BATCH, N, N)) for k in keys]
    xs = [x @ jnp.swapaxes(x, -1, -2) for x in xs]
    faulthandler.dump_traceback_later(TIMEOUT_S, exit=True)  # exit code 1 when hung
    t0 = time.perf_counter()
    for i in range(300):
        jax.block_until_ready(program([x + i for x in xs]))
    faulthandler.cancel_dump_traceback_later()
    print(f"jax {jax.__version__}: no hang in 300 runs ({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    sys.exit(main())
