"""Batches over several processes and hosts with ``jax.distributed``.

Each process computes its own share of a batch on its local devices (with
:func:`gem_jax.batched`), and the shares meet on process 0 through the key-value store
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
    """The problems of a batch of ``n`` that this process computes: every
    ``jax.process_count()``-th one from ``jax.process_index()`` (round-robin, so that a
    batch sorted by difficulty stays balanced). ``np.arange(n)`` for one process.

    Raises ``ValueError`` unless ``n`` is a non-negative int."""
    if not (isinstance(n, (int, np.integer)) and n >= 0):
        raise ValueError(f"`n` must be a non-negative int, got {n!r}.")
    return np.arange(jax.process_index(), int(n), jax.process_count())


def _client():
    # The coordination service's client of ``jax.distributed.initialize`` (the one that
    # orbax uses for the same purpose); None before ``initialize``.
    from jax._src import distributed

    return distributed.global_state.client


def _to_bytes(leaves):
    buf = io.BytesIO()
    np.savez(buf, *[np.asarray(x) for x in leaves])
    return buf.getvalue()


def _from_bytes(data):
    with np.load(io.BytesIO(data)) as z:
        return [z[f"arr_{i}"] for i in range(len(z.files))]


def gather_to_process_zero(tree, n: int, *, timeout_s: float = 86400.0):
    """Assemble a batch that the processes computed in shares.

    ``tree``: this process's results for the problems :func:`process_indices` ``(n)``
    (a pytree of arrays whose leading axis is that share). Every process calls this in
    the same order. Returns, on process 0, the whole batch as NumPy arrays in problem
    order (``n`` rows, the structure of ``tree``), and ``None`` on the others. With one
    process: ``tree`` as NumPy arrays.

    No XLA collective is involved: the shares travel through ``jax.distributed``'s
    key-value store, where process 0 waits up to ``timeout_s`` seconds for each."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    leaves = [np.asarray(x) for x in leaves]
    idx = process_indices(n)
    if any(x.shape[:1] != (len(idx),) for x in leaves):
        raise ValueError(f"every leaf of `tree` needs this process's {len(idx)} rows.")
    count = jax.process_count()
    if count == 1:
        return jax.tree_util.tree_unflatten(treedef, leaves)
    client = _client()
    if client is None:
        raise ValueError("several processes but no jax.distributed client: call "
                         "jax.distributed.initialize first.")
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
    """``value`` as process 0 gave it, on every process (every process calls this in the
    same order; the others pass anything, e.g. None). Through ``jax.distributed``'s
    key-value store; with one process, ``value`` itself."""
    if jax.process_count() == 1:
        return value
    client = _client()
    key = f"gem_jax/broadcast/{next(_calls)}"
    if jax.process_index() == 0:
        client.key_value_set_bytes(key, value)
        return value
    return client.blocking_key_value_get_bytes(key, int(timeout_s * 1000))
