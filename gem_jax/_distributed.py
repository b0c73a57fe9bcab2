"""Batches over several processes and hosts with ``jax.distributed``.

Each process computes its own share of a batch on its local devices (with
[`gem_jax.batched`][]), and the shares meet on process 0 through the key-value store
of ``jax.distributed``'s coordination service, *not* through an XLA collective: a
collective waits for every process inside a compiled program, and XLA gives up on it
after a timeout (CPU: 40 s for devices of one process; gloo across processes: 30 s),
while robust estimation is uneven work (a pair with no true match runs for seconds, a
clean pair for a millisecond). A process that finishes early waits in the key-value
store, which waits as long as ``timeout_s`` says.
"""

import io
import itertools

import jax
import numpy as np

_calls = itertools.count()


def process_indices(n: int) -> np.ndarray:
    """The indices of the problems of a batch that this process computes.

    Round-robin over processes: process ``p`` of ``P`` (``jax.process_index()`` of
    ``jax.process_count()``) gets problems ``p, p + P, p + 2P, …`` below `n`, so that a
    batch sorted by difficulty stays balanced. Each process needs only these
    problems' inputs; [`gem_jax.gather_to_process_zero`][] puts the results back in
    problem order. With one process, every problem.

    **Arguments:**

    - `n`: the size of the whole batch (a non-negative int).

    **Returns:**

    A 1-D NumPy integer array of this process's problem indices, increasing
    (``np.arange(n)`` for one process).

    **Raises:**

    ``ValueError`` if `n` is not a non-negative int.
    """
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"`n` must be a non-negative int, got {n!r}.")
    return np.arange(jax.process_index(), int(n), jax.process_count())


def _client():
    """The coordination service's client of ``jax.distributed.initialize`` (the one
    that orbax uses for the same purpose). Raises ``ValueError`` where there is none:
    several processes that did not call ``jax.distributed.initialize``."""
    from jax._src import distributed

    client = distributed.global_state.client
    if client is None:
        raise ValueError("several processes but no jax.distributed client: call "
                         "jax.distributed.initialize first.")
    return client


def _to_bytes(leaves):
    buf = io.BytesIO()
    np.savez(buf, *[np.asarray(x) for x in leaves])
    return buf.getvalue()


def _from_bytes(data):
    with np.load(io.BytesIO(data)) as z:
        return [z[f"arr_{i}"] for i in range(len(z.files))]


def gather_to_process_zero(tree, n: int, *, timeout_s: float = 86400.0):
    """Assemble on process 0 a batch that the processes computed in shares.

    Each process passes its results for its own problems (those of
    [`gem_jax.process_indices`][] for `n`); process 0 collects the other processes'
    shares through the key-value store of ``jax.distributed``'s coordination service
    (not an XLA collective, which would time out on uneven work) and interleaves them
    back into problem order. Every process calls this, in the same order as its other
    calls of it and of [`gem_jax.broadcast_from_process_zero`][]. The store keeps no
    copy of a gathered share.

    **Arguments:**

    - `tree`: a pytree of arrays (JAX or NumPy), each with a leading axis of this
      process's ``len(process_indices(n))`` problems, in that order.
    - `n`: the size of the whole batch (a non-negative int), the same on every process.
    - `timeout_s`: how long, in seconds, process 0 waits for each other process's
      share (float, default 86400: one day).

    **Returns:**

    On process 0, the whole batch: the structure of `tree` with NumPy arrays of ``n``
    rows, in problem order; ``None`` on the other processes. With one process, `tree`
    with its leaves as NumPy arrays.

    **Raises:**

    ``ValueError`` if `n` is not a non-negative int, if a leaf of `tree` lacks this
    process's rows, or with several processes but no ``jax.distributed`` client
    (``jax.distributed.initialize`` not called). On process 0 a share that does not
    arrive within `timeout_s` raises the coordination service's error.
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    leaves = [np.asarray(x) for x in leaves]
    idx = process_indices(n)
    if any(x.shape[:1] != (len(idx),) for x in leaves):
        raise ValueError(f"every leaf of `tree` needs this process's {len(idx)} rows.")
    count = jax.process_count()
    if count == 1:
        return jax.tree_util.tree_unflatten(treedef, leaves)
    client = _client()
    key = f"gem_jax/gather/{next(_calls)}"
    me = jax.process_index()
    if me != 0:
        client.key_value_set_bytes(f"{key}/{me}", _to_bytes(leaves))
        return None
    shares = {0: leaves}
    for p in range(1, count):
        data = client.blocking_key_value_get_bytes(f"{key}/{p}", int(timeout_s * 1000))
        shares[p] = _from_bytes(data)
    out = []
    for i, x in enumerate(leaves):
        full = np.empty((n, *x.shape[1:]), x.dtype)
        for p in range(count):
            full[p::count] = shares[p][i]
        out.append(full)
    for p in range(1, count):  # the store keeps no copy of a gathered share
        client.key_value_delete(f"{key}/{p}")
    return jax.tree_util.tree_unflatten(treedef, out)


def broadcast_from_process_zero(value: bytes | None, *, timeout_s: float = 86400.0) -> bytes:
    """Send bytes from process 0 to every process.

    Through the key-value store of ``jax.distributed``'s coordination service, like
    [`gem_jax.gather_to_process_zero`][]: process 0 writes and returns at once, the
    others wait for the value. Every process calls this, in the same order as its
    other calls of it and of [`gem_jax.gather_to_process_zero`][]. The store keeps no
    copy once every process has read it.

    **Arguments:**

    - `value`: on process 0, the ``bytes`` to send; on the others anything (e.g.
      ``None``), unused.
    - `timeout_s`: how long, in seconds, a process other than 0 waits for the value
      (float, default 86400: one day).

    **Returns:**

    Process 0's `value` (``bytes``) on every process; with one process, `value` as
    it was passed.

    **Raises:**

    ``ValueError`` with several processes but no ``jax.distributed`` client
    (``jax.distributed.initialize`` not called). A process that does not get the value
    within `timeout_s` raises the coordination service's error.
    """
    count = jax.process_count()
    if count == 1:
        return value
    client = _client()
    key = f"gem_jax/broadcast/{next(_calls)}"
    ms = int(timeout_s * 1000)
    me = jax.process_index()
    if me == 0:
        client.key_value_set_bytes(f"{key}/value", value)
    else:
        value = client.blocking_key_value_get_bytes(f"{key}/value", ms)
    if hasattr(client, "key_value_increment"):
        # Each reader counts itself in; the last one deletes (process 0 never waits).
        if me != 0 and client.key_value_increment(f"{key}/reads", 1) == count - 1:
            client.key_value_delete(f"{key}/value")
            client.key_value_delete(f"{key}/reads")
    else:  # a client without counters: process 0 deletes once every process has read
        client.wait_at_barrier(f"{key}/read", ms)
        if me == 0:
            client.key_value_delete(f"{key}/value")
    return value
