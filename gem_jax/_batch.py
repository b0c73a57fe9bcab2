"""Running a one-problem function over a large batch, fast on CPU, on several devices."""

import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend.core import find_top_trace, jaxpr_as_fun
from jax.sharding import Mesh, PartitionSpec

from ._jit import COMPILER_OPTIONS


def _chunked(fn, size, args):
    """``fn`` over the leading axis of ``args`` (one device's share) as ``lax.map`` over
    chunks of ``size`` problems, the share padded *locally* to whole chunks with copies
    of its last problem (one compiled chunk shape) and cut back: no data crosses
    devices."""
    q = jax.tree_util.tree_leaves(args)[0].shape[0]
    pad = -q % size
    if pad:
        args = jax.tree_util.tree_map(
            lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], pad, 0)]), args)
    # Chunks of one are mapped without a vmap: a vmap of size one would still turn every
    # `lax.cond` into a select of both branches and batch every while loop's predicate
    # (the robust estimator at 50 % outliers: 14.3 against 17.4 ms per problem, compile
    # 35 against 53 s).
    if size == 1:
        out = jax.lax.map(lambda x: fn(*x), args)
    else:
        out = jax.lax.map(lambda x: fn(*x), args, batch_size=size)
    return jax.tree_util.tree_map(lambda x: x[:q], out) if pad else out


def _is_traced(leaves):
    return any(isinstance(x, jax.core.Tracer) for x in leaves)


# The trace of eager execution (this module is imported outside any transformation).
_EAGER = type(find_top_trace(()))


def _in_a_transformation():
    """Whether JAX is tracing (``jit``, ``grad``, ``vmap``, ...) where this is called,
    even with no traced argument (a function that closes over a traced value)."""
    return type(find_top_trace(())) is not _EAGER


# The named scope (``jax.named_scope``) in which a function's loop asks to be mapped one
# problem at a time on a CPU: a loop whose length varies from problem to problem (the
# robust estimator's search) runs, vmapped, as long as the slowest problem of its chunk.
ONE_AT_A_TIME = "gem_jax_one_at_a_time"
CPU_CHUNK = 32  # problems per vmapped chunk on a CPU otherwise (docs/batching.md)


def _has_scope(jaxpr, scope):
    """Whether an equation of ``jaxpr`` or of a jaxpr inside it was traced in ``scope``."""
    for eqn in jaxpr.eqns:
        if scope in str(eqn.source_info.name_stack):
            return True
        for v in eqn.params.values():
            for sub in v if isinstance(v, (tuple, list)) else (v,):
                inner = getattr(sub, "jaxpr", sub)
                if hasattr(inner, "eqns") and _has_scope(inner, scope):
                    return True
    return False


def chunk_size(fn, args, platform):
    """The chunk of problems that [`gem_jax.batched`][] maps `fn` over by default, from
    the program `fn` traces on one problem of the batch `args`: on a CPU one problem at
    a time where it holds a loop in the scope ``ONE_AT_A_TIME`` (the robust
    estimator's search), else ``CPU_CHUNK``; on another `platform` (a GPU) the whole
    share in one vmap (``None``).

    Returns ``(size, traced_fn)``: `traced_fn` evaluates the program traced for the
    choice, so that the batched program does not trace `fn` again (None where that
    program closes over another trace's values, or on another platform)."""
    if platform != "cpu":
        return None, None
    one = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape[1:], x.dtype), args)
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(*one)
    size = 1 if _has_scope(closed.jaxpr, ONE_AT_A_TIME) else CPU_CHUNK
    if _is_traced(closed.consts):
        return size, None
    program, tree = jaxpr_as_fun(closed), jax.tree_util.tree_structure(out_shape)

    def traced_fn(*a):
        return jax.tree_util.tree_unflatten(tree, program(*jax.tree_util.tree_leaves(a)))

    return size, traced_fn


def batched(fn: Callable, *, batch_size: int | None = None, devices=None) -> Callable:
    """Map a function of one problem over a batch: ``jax.vmap(fn)`` in chunks, over devices.

    The returned function takes the arguments of `fn`, each with a leading batch axis
    of the same length ``n``, and gives the values of ``jax.vmap(fn)``. Each device's
    share runs as ``jax.lax.map`` over chunks of `batch_size` problems, each chunk
    vmapped: a solver loop then runs only as long as the slowest problem of its
    *chunk* (a vmapped ``while_loop`` runs to the slowest of the whole batch), and the
    chunk's per-correspondence intermediates stay in cache. A share that is not a
    whole number of chunks is padded with copies of its last problem, whose results
    are dropped (one compiled chunk shape for any ``n``). With ``batch_size=1`` no
    vmap is applied: each ``lax.cond`` runs one branch and each loop stops when its own
    problem does.

    **Choosing `batch_size`.** By default (``None``) `batched` chooses from the program
    `fn` traces on one problem (once per shape and dtype): on a CPU, one problem at a
    time where it holds a search loop whose length varies from problem to problem
    ([`gem_jax.estimate_relative_pose_robust`][], written inside a ``lambda`` or not),
    else chunks of 32 (the other estimators); on a GPU, where mapping one problem at a
    time leaves the device idle, each device's whole share as one vmap. On a CPU the
    batched program is built from that traced program, so that `fn` is traced once
    (unless it closes over another transformation's values). Pass an int to override
    it. See [Batching and devices](../batching.md).

    **Devices.** No device ever waits inside a compiled program for another device's
    share (XLA:CPU aborts the process when a collective waits past its timeout, and
    robust estimation is uneven work): the shares are computed by a ``jax.shard_map``
    without a collective and moved only once every device has finished.

    - Called directly (not under ``jax.jit`` or another transformation), the problems
      are dealt round-robin (device ``d`` of ``D`` gets problems ``d, d + D, …``, so
      that a batch sorted by difficulty still balances), each share is padded
      locally, and the results are gathered back in input order. The program is
      compiled with [`gem_jax.COMPILER_OPTIONS`][] and cached by the returned
      function: keep it (a new ``batched(fn)`` compiles anew).
    - Traced (inside ``jax.jit(batched(fn))``, ``jax.grad``, …, the arguments traced
      or not), the batch is split in contiguous blocks over the largest number of
      devices that divides ``n`` (a prime ``n`` runs on one device): pad the batch to
      a multiple of the device count to use them all. The outer ``jit`` compiles with
      its own options: pass ``compiler_options=gem_jax.COMPILER_OPTIONS`` to it.

    ``refine(..., solver=<optimistix solver>)`` runs here too, on several devices (its
    linear solves use the LAPACK-free ``NormalEquations``). For batches over several
    processes and hosts, each process runs its share ([`gem_jax.process_indices`][])
    and [`gem_jax.gather_to_process_zero`][] assembles the batch.

    **Arguments:**

    - `fn`: a function of one problem's arrays (positional arguments, pytrees of
      arrays), returning a pytree of arrays. Close over anything that is not batched
      (static options, shared arrays).
    - `batch_size`: the number of problems per vmapped chunk, a positive int, or
      ``None`` (default) to choose it from `fn`'s program (above).
    - `devices`: a sequence of the devices to split the batch over (default ``None``:
      ``jax.local_devices()``, this process's). On a CPU, JAX has one device unless
      asked for more before it starts (``jax.config.update("jax_num_cpu_devices", N)``
      or ``XLA_FLAGS=--xla_force_host_platform_device_count=N``).

    **Returns:**

    A function of the same positional arguments as `fn`, each leaf with a leading
    batch axis of length ``n``, returning the pytree of `fn` with a leading axis ``n``
    on every leaf, in input order.

    **Raises:**

    ``ValueError`` if `batch_size` is neither a positive int nor None; the returned
    function raises ``ValueError`` if it gets no array argument, if its arguments'
    leaves do not share a leading (batch) axis, or if `devices` is empty.
    """
    if not (batch_size is None or (isinstance(batch_size, int) and batch_size >= 1)):
        raise ValueError(f"`batch_size` must be a positive int or None, got {batch_size!r}.")
    # Per shape and dtype of one problem's arguments: the default chunk, and the
    # program traced to choose it.
    chosen = {}

    def sharded(f, args, devs, size):
        mesh = Mesh(np.array(devs), ("batch",))
        spec = PartitionSpec("batch")
        return jax.shard_map(functools.partial(lambda *a, s: _chunked(f, s, a), s=size),
                             mesh=mesh, in_specs=spec, out_specs=spec, check_vma=False)(*args)

    # The device is the caller's `jax.default_device` (part of jit's cache key).
    @functools.partial(jax.jit, static_argnums=(0, 1), compiler_options=COMPILER_OPTIONS)
    def one_device(f, size, args):
        return _chunked(f, size, args)

    @functools.partial(jax.jit, static_argnums=(0, 1, 2, 3), compiler_options=COMPILER_OPTIONS)
    def dealt(f, n, devs, size, args):
        # Round-robin: row k * q + i of the padded batch is problem i * D + k.
        d = len(devs)
        q = -(-n // d)

        def deal(x):
            x = jnp.concatenate([x, jnp.repeat(x[-1:], d * q - n, 0)]) if d * q > n else x
            return x.reshape(q, d, *x.shape[1:]).swapaxes(0, 1).reshape(x.shape)

        return sharded(f, jax.tree_util.tree_map(deal, args), devs, size)

    @functools.partial(jax.jit, static_argnums=(0, 1))
    def undeal(n, d, out):
        def one(x):
            q = x.shape[0] // d
            return x.reshape(d, q, *x.shape[1:]).swapaxes(0, 1).reshape(x.shape)[:n]

        return jax.tree_util.tree_map(one, out)

    def run(*args):
        leaves = jax.tree_util.tree_leaves(args)
        if not leaves:
            raise ValueError("`batched` needs at least one array argument.")
        n = leaves[0].shape[0] if jnp.ndim(leaves[0]) else None
        if n is None or any(jnp.ndim(x) == 0 or x.shape[0] != n for x in leaves):
            raise ValueError(
                "every argument of a `batched` function needs the same leading "
                "(batch) axis."
            )
        devs = tuple(jax.local_devices() if devices is None else devices)
        if not devs:
            raise ValueError("`devices` must name at least one device.")
        size, f = batch_size, fn
        if size is None:
            sig = (devs[0].platform, jax.tree_util.tree_structure(args),
                   tuple((x.shape[1:], x.dtype) for x in leaves))
            if sig not in chosen:
                chosen[sig] = chunk_size(fn, args, devs[0].platform)
            size, traced_fn = chosen[sig]
            size = size or -(-n // len(devs))  # None: the whole share
            f = traced_fn or fn
        d = min(len(devs), -(-n // size))  # no device with nothing but padding
        traced = _in_a_transformation()  # traced arguments or not
        if traced:
            d = max(k for k in range(1, d + 1) if n % k == 0)
        if d == 1:
            if traced:
                return _chunked(f, min(size, n), args)
            with jax.default_device(devs[0]):
                return one_device(f, min(size, n), args)
        size = min(size, -(-n // d))
        if traced:
            return sharded(f, args, devs[:d], size)
        # Every input is ready before any device starts (a device must not reach the
        # dealing's transfers while another is still producing its input), and the
        # results are gathered only once every device has finished its share.
        jax.block_until_ready(args)
        out = jax.block_until_ready(dealt(f, n, devs[:d], size, args))
        return undeal(n, d, out)

    return run

