"""The one timing protocol of the benchmark pages, as code (:func:`best_of`,
:func:`per_call`) and as words (:func:`protocol`, which each page prints in its intro).

The protocol: every timed call is made once untimed first (the warm-up; for a JAX
function not yet compiled, its compile and first call, which a page reports apart as
its compile or first-call time), then ``k`` more times, and its time is the least wall
time of those ``k`` (``time.perf_counter``; JAX outputs waited for with
``jax.block_until_ready``). gem_jax's batched calls are timed whole (the compiled call
over all problems) and divided by the number of problems. Calls of one problem each
(the peers', PoseLib's and pycolmap's, and gem_jax's one-problem calls) are timed
round-robin: ``k`` rounds in which every call is made once (forwards, then backwards),
each call's best of ``k`` kept, so that a slow spell of the machine hits all of them; a
figure over several problems is the mean (or the median: the page says which) of the
problems' best times. Every method gets the same calls (the same problems, the same
warm-up and the same ``k``), and nothing else should run on the machine meanwhile (one
measuring process). The warm-up call's output is the result a page reports, so the
timed calls add ``k`` calls to what the page computes anyway.
"""

import time
from typing import Any, NamedTuple


class Timed(NamedTuple):
    """One call's timing: ``best`` (seconds), the least of the ``k`` timed calls;
    ``first`` (seconds), the warm-up call's wall time (compile and first call for a JAX
    function not yet compiled); ``out``, the warm-up call's output."""
    best: float
    first: float
    out: Any


class Host:
    """The output of a host library's call (PoseLib, pycolmap), held as one opaque leaf
    so that ``jax.block_until_ready`` costs nothing on it (a CPU library returns when it
    is done); ``value`` is the output itself."""
    __slots__ = ("value",)

    def __init__(self, value):
        self.value = value

    def block_until_ready(self):
        return self


def _call(fn, ready):
    t0 = time.perf_counter()
    out = ready(fn())
    return out, time.perf_counter() - t0


def per_call(fns, repeat):
    """Time each zero-argument function of ``fns`` (one per problem or per method) by
    the protocol: a warm-up round (every call once, untimed), then ``repeat`` rounds in
    which every call is made once, forwards and backwards in turn. Returns one
    :class:`Timed` per function, in order; the page reduces their ``best`` (a mean or a
    median over problems: it says which)."""
    import jax  # here: a page that only prints protocol() needs no JAX

    fns, ready = list(fns), jax.block_until_ready
    if repeat < 1:
        raise ValueError(f"repeat must be at least 1, not {repeat}")
    outs, firsts = [], []
    for fn in fns:
        out, dt = _call(fn, ready)
        outs.append(out)
        firsts.append(dt)
    best = [float("inf")] * len(fns)
    order = list(range(len(fns)))
    for r in range(repeat):
        for i in (order if r % 2 == 0 else order[::-1]):
            best[i] = min(best[i], _call(fns[i], ready)[1])
    return [Timed(b, f, o) for b, f, o in zip(best, firsts, outs)]


def best_of(fn, repeat):
    """One zero-argument function by the protocol: a warm-up call, then the least wall
    time of ``repeat`` calls (:class:`Timed`)."""
    return per_call([fn], repeat)[0]


def protocol(repeat, statistic="mean"):
    """The protocol in a sentence, for a page's intro: ``repeat`` the ``k`` of the page
    (an int, or ``{what: k}`` where a page's tables use several), ``statistic`` what a
    figure over several problems is (``"mean"`` or ``"median"``)."""
    if isinstance(repeat, dict):
        k = "k more times (k = " + "; ".join(f"{v} for {what}" for what, v in
                                             repeat.items()) + ")"
        least = "those k"
    else:
        k, least = f"{repeat} more times", f"those {repeat}"
    return (
        f"Timing (`experiments/_timing.py`, one protocol for every page): each timed call "
        f"is made once to warm up (for gem_jax its compile and first call, reported apart), "
        f"then {k}, and its time is the least of {least} (wall time, JAX "
        f"outputs awaited with `jax.block_until_ready`). gem_jax's batched calls are "
        f"timed whole and divided by the number of problems; calls of one problem each "
        f"(the peers', and gem_jax's one-problem calls) are timed round-robin, every call "
        f"once per round, and a figure over several problems is the {statistic} of the "
        f"problems' best times. Every method gets the same calls; nothing else runs on "
        f"the machine meanwhile (one measuring process).")
