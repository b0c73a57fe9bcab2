"""``gem_jax.batched`` on uneven work: no device waits inside a compiled program for
another device's share (XLA:CPU aborts the process when a collective waits longer than
its timeout), and the results equal ``jax.vmap``'s."""

import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import gem_jax as gj

# Run in a fresh interpreter: two host devices, and XLA:CPU's collective timeouts
# lowered from 40 s to 1 s: a device that waits for the other's share in a collective
# logs that it "may be stuck" after 1 s and aborts the process (SIGABRT) a second later.
# The slow problems sleep 1.5 s on the host (a callback), whatever the machine's speed
# (a compiled loop's time is not known in advance): the test fails on the warning or on
# the abort.
_SCRIPT = textwrap.dedent("""
    import os, time
    os.environ["XLA_FLAGS"] = (
        "--xla_force_host_platform_device_count=2 --xla_cpu_collective_timeout_seconds=1 "
        "--xla_cpu_collective_call_terminate_timeout_seconds=1 "
        "--xla_cpu_collective_call_warn_stuck_timeout_seconds=1 "
        "--xla_backend_optimization_level=0")
    import jax, jax.numpy as jnp, numpy as np
    import gem_jax as gj

    def _sleep(v, slow):
        time.sleep(1.5 * bool(np.any(slow)))  # once per call: a chunk's slow problems
        return v

    def uneven(x):
        s = jax.pure_callback(_sleep, jax.ShapeDtypeStruct((), x.dtype), jnp.sin(x[1]),
                              x[0] > 0, vmap_method="expand_dims")
        return {"s": s, "x": 2 * x}

    def problems(n):
        slow = jnp.arange(n) >= n - 2  # the last two problems: the second device's
        return jnp.stack([slow, jnp.arange(n) * 0.1], 1).astype(jnp.float32)

    # The reference: the same values without the callback (and its sleep).
    one = jax.jit(jax.vmap(lambda x: {"s": jnp.sin(x[1]), "x": 2 * x}))
    # 126: not whole chunks of 32 per device (the padding cut off after the devices'
    # shares was a collective); 127: odd, not even shares under jit. Directly, the
    # problems are dealt round-robin; the slow ones then go to both devices.
    for x, fs in ((problems(126), (jax.jit(gj.batched(uneven)), gj.batched(uneven))),
                  (problems(127), (jax.jit(gj.batched(uneven)),))):
        ref = one(x)
        for f in fs:
            out = jax.block_until_ready(f(x))
            assert all(np.array_equal(out[k], ref[k]) for k in ref), x.shape[0]

    # On two devices too the function is traced once: a jit inside it (as every
    # estimator is) is not traced again inside the devices' shard_map.
    traces = []

    @jax.jit
    def inner(x):
        traces.append(1)
        return jnp.sin(x) * 2

    x = jnp.arange(12.0).reshape(6, 2)
    f = gj.batched(lambda x: {"y": inner(x) + 1})
    for run in (f, f, jax.jit(f)):
        assert np.allclose(run(x)["y"], jnp.sin(x) * 2 + 1)
    assert len(traces) == 1, f"the function was traced {len(traces)} times"
    print("finished")
""")


def test_batched_uneven_work_never_aborts():
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    proc = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                          env=env, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "finished" in proc.stdout
    assert "may be stuck" not in proc.stderr, proc.stderr[-3000:]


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
    # Under jit with untraced arguments, `fn` closing over a traced value.
    scaled = jax.jit(lambda s: gj.batched(lambda x: {"sum": s * x.sum()})(a))
    assert np.array_equal(scaled(2.0)["sum"], 2 * a.sum(1))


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
    assert chunk_size(robust, (p.lines1, p.lines2, keys), "cpu")[0] == 1
    assert chunk_size(pipeline, (p.lines1, p.lines2), "cpu")[0] == CPU_CHUNK
    assert chunk_size(robust, (p.lines1, p.lines2, keys), "gpu") == (None, None)
    with pytest.raises(ValueError, match="batch_size"):
        gj.batched(pipeline, batch_size=0)
    # The batched program is the one traced for the choice: `fn` is traced once, called
    # directly or under jit, again or not.
    a = jnp.arange(12.0).reshape(4, 3)
    for wrap in (lambda f: f, jax.jit):
        calls = []

        def counted(a):
            calls.append(1)
            return {"s": jnp.sum(a ** 2), "a": a}

        f = wrap(gj.batched(counted))
        for _ in range(2):
            out = f(a)
            assert np.array_equal(out["s"], jnp.sum(a ** 2, 1)) and np.array_equal(out["a"], a)
        assert len(calls) == 1
