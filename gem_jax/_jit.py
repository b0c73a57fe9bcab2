"""XLA compiler options for the estimators, and the ``jit`` that applies them.

``COMPILER_OPTIONS`` (documented at its assignment) turns off XLA:CPU's MLIR fusion
emitters (``xla_cpu_use_fusion_emitters``), which on this code (about a thousand
small fusions: unrolled 3×3..18×18 linear algebra and the solver loops) compile more
slowly and run no faster, and keeps XLA's own loops for small dots; ``docs/design.md``
has the measurements. ``XLA_FLAGS`` holds the same options as flags for the
``XLA_FLAGS`` environment variable, for scripts that set the environment. ``filter_jit`` compiles
the public estimators with ``COMPILER_OPTIONS`` where they are the outermost ``jit``
(JAX takes compiler options there only).

jaxlib 0.11.1 removed ``xla_cpu_use_fusion_emitters``: there an unknown compiler
option is an error (``No such compile option``) and an unknown flag in ``XLA_FLAGS``
aborts the process, so ``COMPILER_OPTIONS`` is empty and ``XLA_FLAGS`` is ``""``
from that version on (checked: 0.10.2 and 0.11.0 have the option; 0.11.1, 0.11.2,
0.12.0 and 0.12.1 do not).
"""

import functools
import inspect
import re

import equinox as eqx
import jax
import jaxlib

# JAX's trace stack, to tell the outermost call from one staged into a jit (no public
# API says so). Where a JAX version moves these, every call takes the nested path:
# the same results, compiled with the caller's options.
try:
    from jax._src import core as jax_core
    from jax._src.interpreters import ad, batching

    _PASS_ON = (ad.JVPTrace, ad.LinearizeTrace, batching.BatchTrace)
    _EVAL = jax_core.EvalTrace
except (ImportError, AttributeError):  # pragma: no cover
    jax_core = None


def _has_fusion_emitters_option(version: str) -> bool:
    """Whether jaxlib ``version`` still has ``xla_cpu_use_fusion_emitters``."""
    return _version(version) < (0, 11, 1)


def _version(version: str) -> tuple:
    return tuple(int(x) for x in re.findall(r"\d+", version)[:3])


def _has_kernel_options(version: str) -> bool:
    """Whether jaxlib ``version`` is one where the options of ``_KERNEL_OPTIONS``
    were checked to exist (0.10.2; an unknown one is an error)."""
    return (0, 10, 2) <= _version(version) < (0, 11, 1)


_OPTION = _has_fusion_emitters_option(jaxlib.__version__)
# The small dots of the estimators (3×3 .. 18×18, and under ``vmap`` batches of them)
# as XLA's own loops, single-threaded, instead of YNNPACK library calls
# (``xla_cpu_experimental_ynn_fusion_type``: none) and Eigen's thread pool
# (``xla_cpu_multi_thread_eigen``): on one problem 25 fewer kernels, and on two cores
# 13 % less time per problem at a batch of 4096 (docs/design.md).
_KERNEL_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": "", "xla_cpu_multi_thread_eigen": False}
COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False} if _OPTION else {}
"""XLA:CPU compiler options for programs that contain gem_jax's estimators.

A ``dict`` from option name to value, for the ``compiler_options`` argument of
``jax.jit`` (or ``equinox.filter_jit``). The estimators are several hundred small
fusions (3×3 to 18×18 linear algebra and solver loops), which XLA:CPU's defaults
compile slowly and, for small dots, run slowly under ``jax.vmap``
([design notes](../design.md#the-xlacpu-cost-model)). The options:

- ``"xla_cpu_use_fusion_emitters": False``: no MLIR fusion emitters, which compile
  this code more slowly and run it no faster (jaxlib older than 0.11.1);
- ``"xla_cpu_experimental_ynn_fusion_type": ""`` and
  ``"xla_cpu_multi_thread_eigen": False``: small dots as XLA's own single-threaded
  loops instead of YNNPACK and multi-threaded Eigen library calls, which the
  estimators' (N, 3) products need to be fast under ``jax.vmap`` (jaxlib 0.10.2 up
  to, not including, 0.11.1: the versions where they were checked to exist).

From jaxlib 0.11.1 on it is empty (``{}``): that version removed the first option,
and an unknown compiler option is an error there. Other backends (GPU) ignore these
XLA:CPU options.

The public estimators apply it themselves when called directly. JAX takes compiler
options on the outermost ``jit`` only, so inside a ``jit`` of yours they compile
with your options: pass these on,
``jax.jit(f, compiler_options=gem_jax.COMPILER_OPTIONS)``, or a copy with options of
your own added, ``dict(gem_jax.COMPILER_OPTIONS, **mine)`` (do not modify it in
place: the estimators use the same dict).
"""
XLA_FLAGS = "--xla_cpu_use_fusion_emitters=false" if _OPTION else ""
if _has_kernel_options(jaxlib.__version__):
    COMPILER_OPTIONS.update(_KERNEL_OPTIONS)
    XLA_FLAGS += " --xla_cpu_experimental_ynn_fusion_type= --xla_cpu_multi_thread_eigen=false"


def _outermost() -> bool:
    """Whether a ``jit`` called now, on arguments that no trace holds, is the outermost
    one, where JAX takes compiler options. A ``vmap``, ``grad`` or ``jvp`` trace passes
    such a call on to the trace below it: the call is outermost where that chain ends
    at the eager one, and not where it meets any other trace (a ``jit``'s, which
    stages the call into its program, or ``shard_map``'s)."""
    if jax_core is None:  # pragma: no cover
        return False
    try:
        trace = jax_core.trace_ctx.trace
        while isinstance(trace, _PASS_ON):
            trace = trace.parent_trace
    except AttributeError:  # pragma: no cover
        return False
    return isinstance(trace, _EVAL)


def filter_jit(fn):
    """``eqx.filter_jit(fn)``, compiled with [`gem_jax.COMPILER_OPTIONS`][] where it is
    the outermost ``jit``.

    There (called on concrete arrays under no ``jit``: ``_outermost``) ``fn``'s
    keyword-only ``throw`` is checked on the host instead of in the program: ``fn``
    runs with ``throw=False`` and a failure code in the result's ``result`` then
    raises ``equinox.EquinoxRuntimeError`` with the code's message, as
    ``eqx.error_if`` would. One compiled program serves both values of ``throw``, and
    it holds no host callback, so JAX's persistent compilation cache keeps it (JAX
    never caches a program with a callback, as ``eqx.error_if`` makes). Inside a
    ``jit`` or on traced arguments ``fn`` is ``eqx.filter_jit(fn)`` with the caller's
    options, and ``throw=True`` raises through ``eqx.error_if``.

    **Arguments:**

    - `fn`: a function returning a result with a ``result`` code (``RESULTS``) where
      it takes a keyword-only ``throw``.

    **Returns:**

    The wrapped function, with the signature of `fn`.
    """
    from ._errors import RESULTS

    top = eqx.filter_jit(fn, compiler_options=COMPILER_OPTIONS)
    nested = eqx.filter_jit(fn)
    param = inspect.signature(fn).parameters.get("throw")
    if param is not None and param.kind is not inspect.Parameter.KEYWORD_ONLY:
        raise TypeError(f"`throw` of {fn.__name__} must be keyword-only.")
    default = None if param is None else param.default

    @functools.wraps(fn)
    def call(*args, **kwargs):
        leaves = jax.tree_util.tree_leaves((args, kwargs))
        if any(isinstance(x, jax.core.Tracer) for x in leaves) or not _outermost():
            return nested(*args, **kwargs)
        throw = param is not None and kwargs.get("throw", default)
        out = top(*args, **(dict(kwargs, throw=False) if param is not None else kwargs))
        if throw and bool(out.result != RESULTS.successful):
            raise eqx.EquinoxRuntimeError(RESULTS[out.result])
        return out

    return call
