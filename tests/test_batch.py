"""``gem_jax.batched`` on uneven work: no device waits inside a compiled program for
another device's share (XLA:CPU aborts the process when a collective waits longer than
its timeout), and the results equal ``jax.vmap``'s."""

import os
import subprocess
import sys
import textwrap

import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj

# Run in a fresh interpreter: two host devices, and XLA:CPU's collective timeouts
# lowered from 40 s to 1 s, so that a device waiting for the other's share aborts the
# process (SIGABRT) within a second instead of after 40.
_SCRIPT = textwrap.dedent("""
    import os
    os.environ["XLA_FLAGS"] = (
        "--xla_force_host_platform_device_count=2 --xla_cpu_collective_timeout_seconds=1 "
        "--xla_cpu_collective_call_terminate_timeout_seconds=1 "
        "--xla_cpu_collective_call_warn_stuck_timeout_seconds=1")
    import jax, jax.numpy as jnp, numpy as np
    import gem_jax as gj

    def uneven(x):
        # x[0] turns of a scalar loop: the slow problems take seconds.
        def body(c):
            return c[0] + 1, jnp.sin(c[1]) + 1e-3
        s = jax.lax.while_loop(lambda c: c[0] < x[0], body, (jnp.int32(0), x[1]))[1]
        return {"s": s, "x": 2 * x}

    def problems(n):
        slow = jnp.arange(n) >= n - 2  # the last two problems: the second device's
        x = jnp.stack([jnp.where(slow, 10_000_000, 10), jnp.arange(n) * 0.1], 1)
        return x.astype(jnp.float32)

    # The reference by jax.vmap, the slow problems of both sizes in one call (a
    # vmapped loop runs every lane to the slowest lane's count).
    one = jax.jit(jax.vmap(uneven))
    x126, x127 = problems(126), problems(127)
    slow = one(jnp.concatenate([x126[-2:], x127[-1:]]))
    # 126: not whole chunks of 32 per device (the padding cut off after the devices'
    # shares was a collective); 127: odd, not even shares under jit. Directly, the
    # problems are dealt round-robin; the slow ones then go to both devices.
    for x, fs, tail in ((x126, (jax.jit(gj.batched(uneven)), gj.batched(uneven)), [0, 1]),
                        (x127, (jax.jit(gj.batched(uneven)),), [1, 2])):
        n = x.shape[0]
        fast = one(x[:-2])
        ref = {k: jnp.concatenate([fast[k], slow[k][jnp.array(tail)]]) for k in fast}
        for f in fs:
            out = jax.block_until_ready(f(x))
            assert all(np.array_equal(out[k], ref[k]) for k in ref), n
    print("finished")
""")


def test_batched_uneven_work_never_aborts():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "finished" in proc.stdout


def test_batched_equals_vmap_and_validates():
    f = lambda a, b: {"sum": a.sum() + b, "prod": a * b}  # noqa: E731
    a = jnp.arange(21.0).reshape(7, 3)
    b = jnp.arange(7.0)
    ref = {"sum": a.sum(1) + b, "prod": a * b[:, None]}
    for size in (1, 2, 32):
        out = gj.batched(f, batch_size=size)(a, b)
        assert all(np.array_equal(out[k], ref[k]) for k in ref)
    with pytest.raises(ValueError, match="batch_size"):
        gj.batched(f, batch_size=0)
    with pytest.raises(ValueError, match="leading"):
        gj.batched(f)(a, b[:3])


def test_default_chunk_is_chosen_from_the_traced_program():
    """By default the robust estimator, inside a user's lambda, is mapped one problem at
    a time on a CPU (its search loop runs in the scope that asks for it), the pipeline
    in chunks of 32, and on a GPU each device's share is one vmap."""
    import jax

    from gem_jax._batch import CPU_CHUNK, chunk_size

    p = jax.vmap(lambda k: gj.sim.make_problem(k, num_points=30))(
        jax.random.split(jax.random.key(0), 2))
    keys = jax.random.split(jax.random.key(1), 2)
    robust = lambda a, b, k: gj.estimate_relative_pose_robust(a, b, threshold=1e-3, key=k)
    pipeline = lambda a, b: gj.estimate_relative_pose(a, b)
    assert chunk_size(robust, (p.lines1, p.lines2, keys), "cpu") == 1
    assert chunk_size(pipeline, (p.lines1, p.lines2), "cpu") == CPU_CHUNK
    assert chunk_size(robust, (p.lines1, p.lines2, keys), "gpu") is None
    with pytest.raises(ValueError, match="batch_size"):
        gj.batched(pipeline, batch_size=0)
