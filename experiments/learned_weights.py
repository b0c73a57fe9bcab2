"""Learned match weights through the robust estimator: a context-normalized network
(CNe) over per-match features predicts sampling scores and refinement weights, trained
with optax first as a classifier, then by the pose error of
``gem_jax.estimate_relative_pose_robust``; against hand-set weights and oracles.

Problems: ``gem_jax.sim.make_matched_problem`` (a scored matcher's output: random,
moving-object, repeated-structure and vehicle-body wrong matches, noisier cameras and
image borders). The network sees, per match, both rays (directions and moments in the
rig frames), both camera-frame bearings and their difference, the cameras (one-hot) and
the score; between its per-match layers every channel is normalized across the matches
of its problem (context normalization). Two heads: sampling logits (``sample_weights =
sigmoid``, guided sampling) and refinement weights (``weights = sigmoid``).

Training, per seed: a classification warm-up (binary cross-entropy against the true
inliers, both heads), then the pose loss through the estimator: ``tanh(e / c)`` of
``e = max(rotation error, translation-direction error)`` (radians) of the refined pose.
Its gradient is that of the final refinement with the inlier set held (implicit
function theorem at the refined optimum): it reaches the refinement weights of the
inliers only. The sampling head gets no pose gradient (no score-function estimator):
it keeps the classification loss. A problem whose estimate failed, did not refine, or
whose loss or gradient is not finite is masked out of its step; a step whose parameter
gradient is not finite is skipped; both are counted. The estimator runs through one
compiled function (its value, its gradient with respect to the weights) for training
and for every evaluation.

    python experiments/learned_weights.py --quick          # a minute or two
    python experiments/learned_weights.py                  # the full run (3 seeds)
    python experiments/learned_weights.py --page-dir docs/benchmarks
"""

import argparse
import inspect
import json
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)

from _common import use_all_cpu_cores  # noqa: E402

use_all_cpu_cores()  # before JAX starts its backend

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

import gem_jax as gj  # noqa: E402
from gem_jax import sim  # noqa: E402

import _timing as T  # noqa: E402
from _checkpoint import Checkpoint, add_resume_argument  # noqa: E402
from _report import (  # noqa: E402
    add_out_argument, add_page_argument, atomic_write, parse, write_page,
)

NAME = "learned_weights"
FOCAL = 800.0
COARSE = (5.0, 10.0, 20.0)  # the literature's AUC thresholds (degrees)
HAND_SET = ("uniform", "score_guided", "score_sigmoid")
ORACLES = ("oracle_inliers", "oracle_inliers_inverse_variance")
WRONG_KINDS = tuple(enumerate(sim.MATCH_KINDS))[1:]

# Sizes of the full run and of --quick (a flag given on the command line wins).
FULL = dict(points=200, train_pairs=4096, test_pairs=2048, shifted_pairs=2048,
            tune_pairs=256, cls_steps=1500, pose_steps=1500, seeds=3, batch=16,
            max_samples=16384, bootstrap=2000, timing_pairs=64, repeats=2)
QUICK = dict(points=200, train_pairs=4096, test_pairs=64, shifted_pairs=64, tune_pairs=32,
             cls_steps=150, pose_steps=60, seeds=1, batch=16, max_samples=4096,
             bootstrap=500, timing_pairs=16, repeats=1)


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action=argparse.BooleanOptionalAction, default=False,
                    help="small sizes (a minute or two), for a check of the pipeline")
    size = ap.add_argument_group("sizes (defaults: the full run; --quick: small ones)")
    for name, v in FULL.items():
        size.add_argument("--" + name.replace("_", "-"), type=int, default=None,
                          help=f"(full {v}, quick {QUICK[name]})")
    ap.add_argument("--threshold-px", type=float, default=5.0,
                    help="the estimator's inlier threshold, px of an 800 px camera")
    ap.add_argument("--fine-thresholds-deg", type=float, nargs="+",
                    default=[0.2, 0.5, 1.0, 2.0],
                    help="AUC thresholds below saturation on this simulator (degrees)")
    ap.add_argument("--success-deg", type=float, default=5.0,
                    help="success: a successful result with max(rotation, translation "
                         "direction) error below this (degrees)")
    ap.add_argument("--width", type=int, default=32, help="channels of the network")
    ap.add_argument("--depth", type=int, default=3, help="residual blocks of the network")
    ap.add_argument("--lr", type=float, default=2e-3, help="adam step of the warm-up")
    ap.add_argument("--pose-lr", type=float, default=5e-4,
                    help="adam step of the pose stage at its start (cosine decay to 0)")
    ap.add_argument("--loss-clip-deg", type=float, default=2.0,
                    help="c of the pose loss tanh(e / c), degrees")
    ap.add_argument("--pose-bce", type=float, default=0.1,
                    help="weight of the sampling head's classification loss in the pose stage")
    ap.add_argument("--shift-random-fraction", type=float, default=0.45,
                    help="shifted test set: share of random wrong matches (the other sets: "
                         "make_matched_problem's default)")
    ap.add_argument("--shift-moving-fraction", type=float, default=0.15,
                    help="shifted test set: share on the moving object (the other sets: "
                         "make_matched_problem's default)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the problems")
    add_out_argument(ap, NAME)
    add_resume_argument(ap, "baselines and training seeds")
    add_page_argument(ap)
    args = parse(ap, argv)
    sizes = QUICK if args.quick else FULL
    for name, v in sizes.items():
        if getattr(args, name) is None:
            setattr(args, name, v)
    for name in ("test_pairs", "shifted_pairs", "tune_pairs", "timing_pairs"):
        if getattr(args, name) % args.batch:
            ap.error(f"--{name.replace('_', '-')} must be a multiple of --batch")
    return args


# --- problems and features --------------------------------------------------------

SETS = {"train": 0, "test": 1, "shifted": 2}
_DEFAULTS = inspect.signature(sim.make_matched_problem).parameters


def generator_default(name):
    """A default of ``make_matched_problem`` (the in-distribution sets use them all)."""
    return _DEFAULTS[name].default


class Problems:
    """The problems of the training, test and shifted sets by index: one compiled
    ``make_matched_problem`` over a batch of ``--batch`` indices, the shares of random
    and moving-object matches traced (the shifted set's differ)."""

    def __init__(self, args):
        self.args = args
        self.fractions = {w: (generator_default("random_fraction"),
                              generator_default("moving_fraction")) for w in SETS}
        self.fractions["shifted"] = (args.shift_random_fraction, args.shift_moving_fraction)

        def gen(which, idx, fractions):
            base = jax.random.fold_in(jax.random.key(args.seed), which)
            return jax.vmap(lambda i: sim.make_matched_problem(
                jax.random.fold_in(base, i), num_points=args.points,
                random_fraction=fractions[0], moving_fraction=fractions[1]))(idx)

        self._gen = jax.jit(gen)

    def __call__(self, which, idx):
        """The problems ``idx`` (a sequence of ``--batch`` ints) of set ``which``."""
        return self._gen(SETS[which], jnp.asarray(idx, jnp.int32),
                         jnp.asarray(self.fractions[which], jnp.float64))

    def batch(self, which, start):
        return self(which, np.arange(start, start + self.args.batch))


def features(p):
    """Per-match features of one problem (n, F): both rays' directions and moments (rig
    frames), both camera-frame bearings and their difference, the cameras (one-hot),
    the score and its logit."""
    k = p.rig.centers.shape[0]
    s = jnp.clip(p.score, 1e-6, 1 - 1e-6)
    logit = jnp.log(s) - jnp.log1p(-s)
    return jnp.concatenate([
        p.lines1, p.lines2, p.bearings1, p.bearings2, 10.0 * (p.bearings2 - p.bearings1),
        jax.nn.one_hot(p.cam1, k, dtype=s.dtype), jax.nn.one_hot(p.cam2, k, dtype=s.dtype),
        s[:, None], logit[:, None] / 4], axis=-1)


def _context_norm(x):
    """CNe's context normalization: each channel to zero mean and unit variance across
    the matches of the problem."""
    mean = jnp.mean(x, axis=0, keepdims=True)
    var = jnp.mean((x - mean) ** 2, axis=0, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + 1e-3)


class ContextNet(eqx.Module):
    """A PointNet-like per-match network with context normalization between layers
    (CNe, Yi et al. 2018): (n, F) features to (n, 2) logits, sampling and refinement."""

    embed: eqx.nn.Linear
    blocks: tuple
    head: eqx.nn.Linear

    def __init__(self, num_features, width, depth, key):
        keys = jax.random.split(key, 2 * depth + 2)
        lin = lambda i, a, b: eqx.nn.Linear(a, b, key=keys[i], dtype=jnp.float64)
        self.embed = lin(0, num_features, width)
        self.blocks = tuple((lin(2 * i + 1, width, width), lin(2 * i + 2, width, width))
                            for i in range(depth))
        self.head = lin(2 * depth + 1, width, 2)

    def __call__(self, x):
        h = jax.vmap(self.embed)(x)
        for a, b in self.blocks:
            u = jax.nn.relu(_context_norm(jax.vmap(a)(h)))
            u = jax.nn.relu(_context_norm(jax.vmap(b)(u)))
            h = h + u
        return jax.vmap(self.head)(h)


# --- the estimator: one compiled function for training and evaluation -------------

def make_estimator(args):
    """``gem_jax.batched`` of one problem's robust estimate, its errors and the gradient
    of the pose loss with respect to the refinement weights."""
    thr = args.threshold_px / FOCAL
    clip = math.radians(args.loss_clip_deg)

    def one(w, s, l1, l2, o1, o2, R, t, key):
        def loss(w):
            e = gj.estimate_relative_pose_robust(
                l1, l2, w, threshold=thr, origins1=o1, origins2=o2, key=key,
                sample_weights=jax.lax.stop_gradient(s), max_samples=args.max_samples,
                throw=False)
            rot = gj.rotation_angle(R.T @ e.R)
            tdir = jnp.deg2rad(sim.translation_errors(e.t, t)[2])
            return jnp.tanh(jnp.maximum(rot, tdir) / clip), (e, rot, tdir)

        (value, (e, rot, tdir)), g = jax.value_and_grad(loss, has_aux=True)(w)
        success = e.result == gj.RESULTS.successful
        finite = jnp.isfinite(value) & jnp.all(jnp.isfinite(g))
        usable = success & finite & e.refined
        return dict(loss=value, grad=jnp.where(usable, g, 0.0), usable=usable,
                    success=success, refined=e.refined, finite=finite,
                    rot_deg=jnp.rad2deg(rot), tdir_deg=jnp.rad2deg(tdir),
                    samples=e.samples, inliers=e.inliers)

    return gj.batched(one)


def run_estimator(est, w, s, probs, keys):
    """``est`` on a batch. The arrays go in as host arrays: arrays committed to a device
    (outputs of a computation on committed arrays) and arrays not yet committed would
    each compile the estimator anew."""
    inputs = jax.device_get((w, s, probs.lines1, probs.lines2, probs.origins1,
                             probs.origins2, probs.R, probs.t))
    return est(*inputs, keys)


def sampler_keys(stream, index, count):
    return jax.random.split(jax.random.fold_in(jax.random.key(stream), index), count)


# --- training -------------------------------------------------------------------

def bce(logits, labels):
    return jnp.mean(optax.sigmoid_binary_cross_entropy(logits, labels))


class Trainer:
    """The compiled steps, shared by every seed: the classification step, the
    network's weights and the pose stage's update."""

    def __init__(self, args, problems, est):
        self.args, self.problems, self.est = args, problems, est
        probe = jax.eval_shape(lambda: jax.vmap(features)(problems.batch("train", 0)))
        self.num_features = probe.shape[-1]
        self.cls_opt = optax.adam(args.lr)
        self.pose_opt = optax.adam(optax.cosine_decay_schedule(args.pose_lr, args.pose_steps))
        self._static = None

        def cls_step(params, opt_state, p):
            f, y = jax.vmap(features)(p), p.inliers.astype(jnp.float64)

            def loss(params):
                z = jax.vmap(self.model(params))(f)
                return bce(z[..., 0], y) + bce(z[..., 1], y)

            value, g = jax.value_and_grad(loss)(params)
            upd, opt_state = self.cls_opt.update(g, opt_state, params)
            return optax.apply_updates(params, upd), opt_state, value

        def weights(params, p):
            f = jax.vmap(features)(p)
            z = jax.vmap(self.model(params))(f)
            return f, jax.nn.sigmoid(z[..., 1]), jax.nn.sigmoid(z[..., 0])

        def pose_update(params, opt_state, f, y, g_w, usable):
            # The pose loss's gradient with respect to the weights (from the estimator)
            # carried to the parameters by the chain rule: a surrogate whose gradient
            # is Σ g_w ∂w/∂θ, plus the sampling head's classification loss.
            m = usable.astype(jnp.float64)

            def surrogate(params):
                z = jax.vmap(self.model(params))(f)
                w = jax.nn.sigmoid(z[..., 1])
                pose = jnp.sum(m[:, None] * jax.lax.stop_gradient(g_w) * w)
                return pose / jnp.maximum(jnp.sum(m), 1.0) + args.pose_bce * bce(z[..., 0], y)

            g = jax.grad(surrogate)(params)
            finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x))
                                        for x in jax.tree_util.tree_leaves(g)]))
            upd, new_state = self.pose_opt.update(
                jax.tree_util.tree_map(lambda x: jnp.where(finite, x, 0.0), g), opt_state,
                params)
            keep = lambda new, old: jax.tree_util.tree_map(
                lambda a, b: jnp.where(finite, a, b), new, old)
            return (keep(optax.apply_updates(params, upd), params),
                    keep(new_state, opt_state), finite)

        self.cls_step = jax.jit(cls_step)
        self.weights = jax.jit(weights)
        self.pose_update = jax.jit(pose_update)

    def init(self, seed):
        net = ContextNet(self.num_features, self.args.width, self.args.depth,
                         jax.random.key(10_000 + seed))
        params, self._static = eqx.partition(net, eqx.is_array)
        return params

    def model(self, params):
        return eqx.combine(params, self._static)

    def classification(self, params, state, rng, steps):
        """``steps`` classification steps from ``(params, state)``, the batches drawn
        from ``rng``; returns the new parameters and state and the losses."""
        a, losses = self.args, []
        for _ in range(steps):
            p = self.problems("train", rng.integers(0, a.train_pairs, a.batch))
            params, state, value = self.cls_step(params, state, p)
            losses.append(float(value))
        return params, state, losses

    def pose(self, params, seed):
        a = self.args
        rng = np.random.default_rng([seed, 2])
        state = self.pose_opt.init(params)
        # Each problem of a step is one of: failed (a result code), non-finite (a
        # successful estimate whose loss or weight gradient is not finite), not refined
        # (zero gradient), usable.
        stats = dict(steps=a.pose_steps, problems=0, usable=0, failed=0, nonfinite=0,
                     not_refined=0, skipped_steps=0, empty_steps=0, nonfinite_steps=0,
                     losses=[])
        for step in range(a.pose_steps):
            p = self.problems("train", rng.integers(0, a.train_pairs, a.batch))
            f, w, s = self.weights(params, p)
            out = run_estimator(self.est, w, s, p, sampler_keys(10_000 + seed, step, a.batch))
            usable, success, finite, refined = (np.asarray(out[k]) for k in (
                "usable", "success", "finite", "refined"))
            stats["problems"] += a.batch
            stats["usable"] += int(usable.sum())
            stats["failed"] += int((~success).sum())
            stats["nonfinite"] += int((success & ~finite).sum())
            stats["not_refined"] += int((success & finite & ~refined).sum())
            step_finite = bool(finite[success].all())
            loss = np.asarray(out["loss"])[usable]
            stats["losses"].append(float(loss.mean()) if len(loss) else None)
            if usable.any():
                params, state, ok = self.pose_update(
                    params, state, f, p.inliers.astype(jnp.float64), out["grad"],
                    out["usable"])
                if not bool(ok):
                    stats["skipped_steps"] += 1
                    step_finite = False
            else:
                stats["empty_steps"] += 1
            stats["nonfinite_steps"] += int(not step_finite)
        return params, stats


def fit_sigmoid(problems, args):
    """The maximum-likelihood ``sigmoid(a logit(score) + b)`` of a match being right, on
    the training set's first ``--tune-pairs`` problems (Newton's method, two
    parameters)."""
    ps = [problems.batch("train", i) for i in range(0, args.tune_pairs, args.batch)]
    s = np.clip(np.concatenate([np.asarray(p.score).ravel() for p in ps]), 1e-6, 1 - 1e-6)
    x = np.log(s) - np.log1p(-s)
    y = np.concatenate([np.asarray(p.inliers).ravel() for p in ps]).astype(float)
    X = np.stack([x, np.ones_like(x)], 1)
    theta = np.zeros(2)
    for _ in range(50):
        q = 1 / (1 + np.exp(-X @ theta))
        H = X.T @ (X * (q * (1 - q))[:, None]) + 1e-9 * np.eye(2)
        step = np.linalg.solve(H, X.T @ (y - q))
        theta = theta + step
        if np.abs(step).max() < 1e-10:
            break
    return float(theta[0]), float(theta[1])


def sigmoid_of_score(score, a, b):
    s = jnp.clip(score, 1e-6, 1 - 1e-6)
    return jax.nn.sigmoid(a * (jnp.log(s) - jnp.log1p(-s)) + b)


# --- evaluation -------------------------------------------------------------------

def method_weights(name, p, ab=None):
    """``(weights, sample_weights)`` of a hand-set method or an oracle on a batch of
    problems ``p`` (``ab``: the sigmoid's parameters)."""
    ones = jnp.ones_like(p.score)
    inl = p.inliers.astype(p.score.dtype)
    if name == "uniform":
        return ones, ones
    if name == "score_guided":
        return ones, p.score
    if name == "score_sigmoid":
        w = sigmoid_of_score(p.score, ab[0], ab[1])
        return w, w
    if name == "oracle_inliers":
        return inl, inl
    if name == "oracle_inliers_inverse_variance":
        smin = jnp.min(p.sigma, axis=1, keepdims=True)
        return inl * (smin / p.sigma) ** 2, inl
    raise ValueError(f"unknown method {name!r}")


_method_weights = jax.jit(method_weights, static_argnums=0)  # as the network's: compiled

STREAMS = {"test": 1, "shifted": 2}  # the sampler keys of each test set


def method_batch(name, p, i, which, est, args, trainer=None, params=None, ab=None):
    """A method on the batch ``p`` (problems ``i …`` of set ``which``): its weights,
    sample weights and the estimator's output."""
    if params is not None:
        _, w, s = trainer.weights(params, p)
    else:
        w, s = _method_weights(name, p, None if ab is None else jnp.asarray(ab))
    return (w, s), run_estimator(est, w, s, p, sampler_keys(STREAMS[which], i, args.batch))


def evaluate(name, problems, est, args, trainer=None, params=None, ab=None):
    """Per-problem errors and inlier counts by kind of a method on the test and shifted
    sets, the diagnostics of its weights, and its time per problem."""
    run = lambda p, i, which: method_batch(name, p, i, which, est, args, trainer, params, ab)
    kind_codes = np.arange(len(sim.MATCH_KINDS))
    out = {}
    for which, count in (("test", args.test_pairs), ("shifted", args.shifted_pairs)):
        rows = dict(rot_deg=[], tdir_deg=[], success=[], samples=[], inliers_by_kind=[],
                    kind_counts=[], weight_by_kind=[])
        scores, labels, w_right, inv_var = [], [], [], []
        for i in range(0, count, args.batch):
            p = problems.batch(which, i)
            (w, s), o = run(p, i, which)
            onehot = np.asarray(p.kind)[..., None] == kind_codes
            inl, wn = np.asarray(o["inliers"]), np.asarray(w)
            for k in ("rot_deg", "tdir_deg", "success", "samples"):
                rows[k] += np.asarray(o[k]).tolist()
            rows["inliers_by_kind"] += np.sum(onehot & inl[..., None], 1).tolist()
            rows["kind_counts"] += np.sum(onehot, 1).tolist()
            rows["weight_by_kind"] += np.sum(onehot * (inl * wn)[..., None], 1).tolist()
            right = np.asarray(p.inliers)
            scores.append(np.asarray(s).ravel())
            labels.append(right.ravel())
            w_right.append(wn[right])
            inv_var.append(1.0 / np.asarray(p.sigma)[right] ** 2)
        rows["diagnostics"] = dict(
            sampling_auroc=float(sim.auroc(jnp.asarray(np.concatenate(scores)),
                                           jnp.asarray(np.concatenate(labels)))),
            weight_rank_corr_inverse_variance=_spearman(np.concatenate(w_right),
                                                        np.concatenate(inv_var)))
        out[which] = rows
    # Time: the weights and the estimator on the first --timing-pairs test problems
    # (made beforehand).
    ps = [problems.batch("test", i) for i in range(0, args.timing_pairs, args.batch)]
    timed = T.best_of(lambda: [run(p, j * args.batch, "test")[1]["rot_deg"]
                               for j, p in enumerate(ps)], args.repeats)
    out["ms_per_problem"] = timed.best / args.timing_pairs * 1e3
    return out


def _spearman(a, b):
    """Spearman's rank correlation of ``a`` and ``b`` (None where ``a`` is constant)."""
    if np.ptp(a) == 0:
        return None
    ra = np.argsort(np.argsort(a)).astype(float)
    rb = np.argsort(np.argsort(b)).astype(float)
    return float(np.corrcoef(ra, rb)[0, 1])


def errors(rows):
    """max(rotation, translation-direction) error in degrees, inf where the estimate
    failed."""
    e = np.maximum(np.asarray(rows["rot_deg"]), np.asarray(rows["tdir_deg"]))
    return np.where(np.asarray(rows["success"]) & np.isfinite(e), e, np.inf)


def auc_terms(err, thr):
    """Each problem's share of the exact AUC at ``thr``: the integral of the CDF of the
    errors up to ``thr`` over ``thr`` is the mean of ``max(0, 1 − e / thr)``."""
    return np.clip(1.0 - err / thr, 0.0, None)


def summarize(rows, thresholds, success_deg):
    err = errors(rows)
    rot = np.where(np.asarray(rows["success"]), rows["rot_deg"], np.inf)
    tdir = np.where(np.asarray(rows["success"]), rows["tdir_deg"], np.inf)
    inl, counts = np.asarray(rows["inliers_by_kind"]), np.asarray(rows["kind_counts"])
    wk = np.asarray(rows["weight_by_kind"])
    w_right = wk[:, 0].sum() / max(inl[:, 0].sum(), 1)
    kinds = {}
    for k, kname in enumerate(sim.MATCH_KINDS):
        n_in = inl[:, k].sum()
        kinds[kname] = dict(
            inlier_rate=float(n_in / max(counts[:, k].sum(), 1)),
            share_of_inliers=float(n_in / max(inl.sum(), 1)),
            relative_weight=float(wk[:, k].sum() / max(n_in, 1) / w_right) if w_right else None)
    moving = sim.MATCH_KINDS.index("moving")
    return dict(
        auc={_key(t): float(100 * auc_terms(err, t).mean()) for t in thresholds},
        # The moving object's motion returned: more of its matches than right ones
        # among the inliers.
        moving_pose=float(np.mean(inl[:, moving] > inl[:, 0])),
        success=float(np.mean(err < success_deg)),
        failures=int(np.sum(~np.asarray(rows["success"]))),
        median_err_deg=float(np.median(err)), median_rot_deg=float(np.median(rot)),
        median_tdir_deg=float(np.median(tdir)),
        mean_samples=float(np.mean(rows["samples"])), problems=int(len(err)),
        kinds=kinds, **rows.get("diagnostics", {}))


def _key(t):
    return f"{t:g}"


def bootstrap(d, reps, seed=0):
    """Paired bootstrap of per-problem differences ``d``: their mean and its 95 %
    percentile interval, the problems resampled ``reps`` times."""
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, len(d), (reps, len(d)))].mean(1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(d.mean()), [float(lo), float(hi)]


# --- the run ----------------------------------------------------------------------

def main(argv=None):
    args = parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    t_start = time.time()
    problems = Problems(args)
    est = make_estimator(args)
    trainer = Trainer(args, problems, est)
    ckpt = Checkpoint(args)
    thresholds = sorted(set(args.fine_thresholds_deg) | set(COARSE))
    print(f"devices: {jax.devices()}; {args.points} matches per problem, threshold "
          f"{args.threshold_px:g} px, max_samples {args.max_samples}", flush=True)

    # Unit 0: the hand-set baselines and the oracles.
    found, base = ckpt.load(0)
    if not found:
        t0 = time.time()
        ab = fit_sigmoid(problems, args)
        base = dict(sigmoid=ab, methods={})
        for name in HAND_SET + ORACLES:
            base["methods"][name] = evaluate(name, problems, est, args, ab=ab)
            print(f"  {name}: evaluated", flush=True)
        base["time_s"] = time.time() - t0
        ckpt.save(0, base)
    print(f"sigmoid of the score: a = {base['sigmoid'][0]:.3f}, b = {base['sigmoid'][1]:.3f}; "
          f"baselines and oracles {base['time_s']:.0f} s", flush=True)

    seeds = []
    for seed in range(args.seeds):
        found, res = ckpt.load(1 + seed)
        if not found:
            t0 = time.time()
            params = trainer.init(seed)
            rng = np.random.default_rng([seed, 1])
            params, state, cls_losses = trainer.classification(
                params, trainer.cls_opt.init(params), rng, args.cls_steps)
            t_cls = time.time() - t0
            cls_only, _, _ = trainer.classification(params, state, rng, args.pose_steps)
            t1 = time.time()
            t_cls_only = t1 - t0 - t_cls
            learned, stats = trainer.pose(params, seed)
            t_pose = time.time() - t1
            t2 = time.time()
            res = dict(seed=seed, warmup_s=t_cls, classification_only_s=t_cls_only,
                       pose_s=t_pose,
                       warmup_loss=[cls_losses[0], cls_losses[-1]], stats=stats,
                       learned=evaluate("learned", problems, est, args, trainer, learned),
                       classification=evaluate("classification", problems, est, args,
                                               trainer, cls_only))
            res["eval_s"] = time.time() - t2
            res["time_s"] = time.time() - t0
            ckpt.save(1 + seed, res)
        st = res["stats"]
        print(f"seed {seed}: warm-up {res['warmup_s']:.0f} s (loss {res['warmup_loss'][0]:.3f} "
              f"to {res['warmup_loss'][1]:.3f}), pose stage {res['pose_s']:.0f} s, "
              f"{st['usable']} of {st['problems']} problems usable, "
              f"{st['nonfinite_steps']} non-finite steps, evaluation {res['eval_s']:.0f} s",
              flush=True)
        seeds.append(res)
    results = report(args, base, seeds, thresholds, time.time() - t_start)
    write_outputs(args, results)
    return results


def report(args, base, seeds, thresholds, wall_s):
    methods, errs = {}, {}
    for name, m in base["methods"].items():
        methods[name] = summarize(m["test"], thresholds, args.success_deg)
        methods[name]["shifted"] = summarize(m["shifted"], thresholds, args.success_deg)
        methods[name]["ms_per_problem"] = m["ms_per_problem"]
        errs[name] = {w: errors(m[w]) for w in ("test", "shifted")}
    for name in ("learned", "classification"):
        per = [summarize(s[name]["test"], thresholds, args.success_deg) for s in seeds]
        per_sh = [summarize(s[name]["shifted"], thresholds, args.success_deg) for s in seeds]
        methods[name] = _mean_over_seeds(per)
        methods[name]["shifted"] = _mean_over_seeds(per_sh)
        methods[name]["ms_per_problem"] = float(np.mean([s[name]["ms_per_problem"]
                                                         for s in seeds]))
        methods[name]["seeds"] = len(seeds)
        errs[name] = {w: [errors(s[name][w]) for s in seeds] for w in ("test", "shifted")}

    fine = sorted(args.fine_thresholds_deg)
    best_hand = {t: max(methods[h]["auc"][_key(t)] for h in HAND_SET) for t in thresholds}
    # From the baselines alone: the fine threshold where the best hand-set AUC is
    # nearest 50 (the middle of its errors' CDF, room on both sides), below 80.
    below = [t for t in fine if best_hand[t] < 80] or [min(fine)]
    primary = min(below, key=lambda t: abs(best_hand[t] - 50))
    hand = max(HAND_SET, key=lambda h: methods[h]["auc"][_key(primary)])

    def compare(a, b, which, thr):
        ea, eb = errs[a][which], errs[b][which]
        ea = ea if isinstance(ea, list) else [ea]
        eb = eb if isinstance(eb, list) else [eb]
        # Seeds: each problem's AUC term averaged over the seeds, then the paired
        # bootstrap over problems; and each seed on its own.
        ta = np.mean([auc_terms(e, thr) for e in ea], 0)
        tb = np.mean([auc_terms(e, thr) for e in eb], 0)
        diff, ci = bootstrap(100 * (ta - tb), args.bootstrap)
        per_seed = [float(100 * (auc_terms(x, thr).mean() - tb.mean())) for x in ea]
        return dict(a=a, b=b, set=which, threshold_deg=thr, diff=diff, ci95=ci,
                    per_seed=per_seed)

    comparisons = []
    for which in ("test", "shifted"):
        for b in HAND_SET + ("classification",) + ORACLES:
            for thr in thresholds:
                comparisons.append(compare("learned", b, which, thr))
    find = lambda a, b, w, t: next(c for c in comparisons if (c["a"], c["b"], c["set"],
                                                               c["threshold_deg"]) == (a, b, w, t))
    c_hand = find("learned", hand, "test", primary)
    c_cls = find("learned", "classification", "test", primary)
    c_shift = find("learned", hand, "shifted", primary)
    steps = sum(s["stats"]["steps"] for s in seeds)
    bad = sum(s["stats"]["nonfinite_steps"] for s in seeds)
    finite_share = 1 - bad / max(steps, 1)
    targets = [
        dict(name=f"learned at least 5 AUC points above the best hand-set baseline ({hand}), "
                  "its 95 % interval excluding 0",
             measured=c_hand["diff"], ci95=c_hand["ci95"],
             passed=bool(c_hand["diff"] >= 5 and c_hand["ci95"][0] > 0)),
        dict(name="the pose-loss stage at least 2 AUC points above classification only",
             measured=c_cls["diff"], ci95=c_cls["ci95"], passed=bool(c_cls["diff"] >= 2)),
        dict(name=f"shifted set: learned no worse than {hand} (the 95 % interval of the "
                  "difference reaches 0 or above)",
             measured=c_shift["diff"], ci95=c_shift["ci95"], passed=bool(c_shift["ci95"][1] >= 0)),
        dict(name="gradients finite on at least 99.9 % of the pose-stage steps",
             measured=finite_share, passed=bool(finite_share >= 0.999)),
    ]
    training = [dict(seed=s["seed"], warmup_s=s["warmup_s"],
                     classification_only_s=s["classification_only_s"], pose_s=s["pose_s"],
                     eval_s=s["eval_s"], time_s=s["time_s"], warmup_loss=s["warmup_loss"],
                     **{k: v for k, v in s["stats"].items() if k != "losses"},
                     pose_loss_first_last=_ends(s["stats"]["losses"])) for s in seeds]
    return dict(primary_threshold_deg=primary, best_hand_set=hand,
                thresholds_deg=thresholds, fine_thresholds_deg=fine,
                sigmoid=dict(a=base["sigmoid"][0], b=base["sigmoid"][1]),
                methods=methods, comparisons=comparisons, targets=targets,
                training=training, baselines_s=base["time_s"], wall_s=wall_s,
                config={k: v for k, v in vars(args).items() if k != "argv"})


def _ends(losses, k=20):
    """The mean pose loss of the first and of the last ``k`` steps that had one."""
    x = np.asarray([np.nan if v is None else v for v in losses], float)
    x = x[np.isfinite(x)]
    if not len(x):
        return [None, None]
    return [float(x[:k].mean()), float(x[-k:].mean())]


def _mean_over_seeds(per):
    """The mean over seeds of every figure, and the AUC of each seed apart."""
    def mean(xs):
        if isinstance(xs[0], dict):
            return {k: mean([x[k] for x in xs]) for k in xs[0]}
        if xs[0] is None:
            return None
        return float(np.mean(xs))

    out = mean(per)
    out["auc_seeds"] = {k: [p["auc"][k] for p in per] for k in per[0]["auc"]}
    return out


# --- outputs ----------------------------------------------------------------------

LABELS = {
    "uniform": "uniform LO-RANSAC",
    "score_guided": "score-guided sampling",
    "score_sigmoid": "sigmoid of the score (sampling and weights)",
    "classification": "network, classification only",
    "learned": "network, classification then pose loss",
    "oracle_inliers": "oracle: true inliers",
    "oracle_inliers_inverse_variance": "oracle: true inliers, 1/σ² weights",
}
ORDER = HAND_SET + ("classification", "learned") + ORACLES


def tables(r):
    th = r["thresholds_deg"]
    out = []
    for which, title in (("test", "In distribution"), ("shifted", "Shifted test set")):
        head = ("| method | " + " | ".join(f"AUC@{_key(t)}°" for t in th)
                + " | success | median error (°) | median rotation (°) | median t direction (°) "
                "| mean samples | ms per problem |")
        lines = [head, "|" + "---|" * (len(th) + 7)]
        for name in ORDER:
            m = r["methods"][name]
            s = m if which == "test" else m["shifted"]
            lines.append(f"| {LABELS[name]} | " + " | ".join(f"{s['auc'][_key(t)]:.1f}" for t in th)
                         + f" | {s['success']:.3f} | {s['median_err_deg']:.3f} | "
                         f"{s['median_rot_deg']:.3f} | {s['median_tdir_deg']:.3f} | "
                         f"{s['mean_samples']:.0f} | {m['ms_per_problem']:.1f} |")
        out.append((title, "\n".join(lines)))
    p = r["primary_threshold_deg"]
    lines = ["| set | learned against | difference (AUC points) | 95 % interval | per seed |",
             "|---|---|---|---|---|"]
    for c in r["comparisons"]:
        if c["threshold_deg"] == p:
            lines.append(f"| {c['set']} | {LABELS[c['b']]} | {c['diff']:+.2f} | "
                         f"[{c['ci95'][0]:+.2f}, {c['ci95'][1]:+.2f}] | "
                         + ", ".join(f"{x:+.2f}" for x in c["per_seed"]) + " |")
    out.append((f"Paired differences at {_key(p)}°", "\n".join(lines)))
    lines = ["| method | set | " + " | ".join(f"{k}: inlier rate / relative weight"
                                              for _, k in WRONG_KINDS)
             + " | right: inlier rate | moving object's pose returned |",
             "|" + "---|" * (len(WRONG_KINDS) + 4)]
    for name in ORDER:
        for which in ("test", "shifted"):
            m = r["methods"][name]
            m = m if which == "test" else m["shifted"]
            kd = m["kinds"]
            cell = lambda k: (f"{kd[k]['inlier_rate']:.3f} / "
                              + ("–" if kd[k]["relative_weight"] is None
                                 or kd[k]["inlier_rate"] == 0
                                 else f"{kd[k]['relative_weight']:.2f}"))
            lines.append(f"| {LABELS[name]} | {which} | "
                         + " | ".join(cell(k) for _, k in WRONG_KINDS)
                         + f" | {kd['right']['inlier_rate']:.3f} | {m['moving_pose']:.3f} |")
    out.append(("Wrong matches by kind", "Inlier rate: the share of a kind's matches among "
                "the returned inliers; relative weight: their mean refinement weight over "
                "that of the right inliers.\n\n" + "\n".join(lines)))
    lines = ["| method | sampling AUROC "
             "| rank correlation of the weights with 1/σ² (right matches) |",
             "|---|---|---|"]
    for name in ("score_sigmoid", "classification", "learned"):
        m = r["methods"][name]
        lines.append(f"| {LABELS[name]} | {m['sampling_auroc']:.3f} | "
                     f"{m['weight_rank_corr_inverse_variance']:.3f} |")
    out.append(("What the weights know", "\n".join(lines)))
    lines = ["| seed | warm-up (s) | classification only, more steps (s) | pose stage (s) "
             "| evaluation (s) | pose steps | problems "
             "usable | failed | non-finite loss or gradient | not refined | non-finite steps "
             "| steps without a usable problem | pose loss, first / last 20 steps |",
             "|" + "---|" * 13]
    for t in r["training"]:
        a, b = t["pose_loss_first_last"]
        lines.append(f"| {t['seed']} | {t['warmup_s']:.0f} | {t['classification_only_s']:.0f} | "
                     f"{t['pose_s']:.0f} | {t['eval_s']:.0f} | "
                     f"{t['steps']} | {t['usable']} / {t['problems']} | {t['failed']} | "
                     f"{t['nonfinite']} | {t['not_refined']} | "
                     f"{t['nonfinite_steps']} | {t['empty_steps']} | "
                     + (f"{a:.4f} / {b:.4f}" if a is not None else "–") + " |")
    out.append(("Training", "\n".join(lines)))
    lines = ["| target | measured | 95 % interval | pass |", "|---|---|---|---|"]
    for t in r["targets"]:
        ci = t.get("ci95")
        meas = (f"{t['measured']:.4f}" if "finite" in t["name"] else f"{t['measured']:+.2f}")
        lines.append(f"| {t['name']} | {meas} | "
                     + (f"[{ci[0]:+.2f}, {ci[1]:+.2f}]" if ci else "–")
                     + f" | {'pass' if t['passed'] else 'fail'} |")
    out.insert(0, ("Targets", f"At `primary_threshold_deg` = {_key(p)}°, chosen from the "
                   f"baselines alone: the fine threshold where the best hand-set baseline's "
                   f"AUC is nearest 50 (and below 80).\n\n"
                   + "\n".join(lines) + "\n\n" + verdict(r)))
    return out


def verdict(r):
    """What learning bought, in words computed from the figures, with the mechanism the
    figures show; where learning does not beat the hand-set baseline, it says so."""
    p = _key(r["primary_threshold_deg"])
    m = r["methods"]
    hand = r["best_hand_set"]
    first, second, shift = r["targets"][:3]
    auc = lambda name: m[name]["auc"][p]
    interval = lambda t: f"95 % interval {t['ci95'][0]:+.2f} to {t['ci95'][1]:+.2f}"
    ceiling = auc("oracle_inliers_inverse_variance") - auc(hand)
    lines = [
        f"Headroom at {p}°: the oracle with the true inliers and 1/σ² weights is "
        f"{ceiling:+.1f} AUC points from {LABELS[hand]}, the true inliers with equal "
        f"weights {auc('oracle_inliers') - auc(hand):+.1f}: what knowing the wrong matches "
        f"buys, and what knowing the noise adds on top."]
    if first["passed"]:
        lines.append(f"Learning beats the best hand-set baseline by {first['measured']:.2f} "
                     f"points ({interval(first)}), the target's 5.")
    else:
        lines.append(f"**Learning does not beat the hand-set baseline by the target's 5 "
                     f"points**: {first['measured']:+.2f} ({interval(first)}).")
        if ceiling < 5:
            lines.append("Even the oracle gains less than 5 points: the error of the refined "
                         "pose is set by the noise of the right matches that the threshold "
                         "admits.")
    rl, rc, rs = (m[k]["weight_rank_corr_inverse_variance"]
                  for k in ("learned", "classification", "score_sigmoid"))
    al, ac, asg = (m[k]["sampling_auroc"] for k in ("learned", "classification", "score_sigmoid"))
    lines.append(
        f"Mechanism, from the figures: the refinement weights rank the right matches' noise "
        f"(rank correlation with 1/σ²) at {rl:.3f} after the pose loss, {rc:.3f} after "
        f"classification only and {rs:.3f} for the sigmoid of the score; the sampling heads "
        f"separate right from wrong matches at AUROC {al:.3f} and {ac:.3f} against the "
        f"score's {asg:.3f}. The pose-loss stage is {second['measured']:+.2f} points from "
        f"classification only ({interval(second)}).")
    kd_l, kd_h = m["learned"]["kinds"], m[hand]["kinds"]
    wrong = lambda kd: 100 * sum(kd[k]["share_of_inliers"] for _, k in WRONG_KINDS)
    lines.append(
        f"Wrong matches are {wrong(kd_l):.1f} % of the learned method's inliers against "
        f"{wrong(kd_h):.1f} % of {LABELS[hand]}'s: the gradient holds the inlier set, so the "
        f"pose loss reweights inliers and never removes a structured wrong match that the "
        f"threshold admits.")
    ml, mh = m["learned"]["shifted"], m[hand]["shifted"]
    lines.append(
        f"On the shifted set learning is {shift['measured']:+.2f} points from "
        f"{LABELS[hand]} ({interval(shift)}"
        + ("" if shift["passed"] else "; **worse**") +
        f"): it returns the moving object's motion on {100 * ml['moving_pose']:.1f} % of the "
        f"problems against {100 * mh['moving_pose']:.1f} %, with success {ml['success']:.3f} "
        f"against {mh['success']:.3f}.")
    return " ".join(lines)


def write_outputs(args, r):
    secs = tables(r)
    text = "\n\n".join(f"## {h}\n\n{b}" for h, b in secs)
    os.makedirs(args.out, exist_ok=True)
    atomic_write(os.path.join(args.out, "summary.md"), text + "\n")
    atomic_write(os.path.join(args.out, "run.json"), json.dumps(r, indent=1) + "\n")
    print("\n" + text)
    c = r["config"]
    d = generator_default
    intro = (
        f"What learned match weights buy through `gem_jax.estimate_relative_pose_robust`. "
        f"Problems: `gem_jax.sim.make_matched_problem` with its defaults ({c['points']} "
        f"matches of a {d('num_cameras')}-camera rig, {d('fov_deg'):g}° cameras; "
        f"{100 * d('random_fraction'):g} % random wrong matches, "
        f"{100 * d('moving_fraction'):g} % on a moving object, "
        f"{100 * d('repeated_fraction'):g} % on repeated structure and "
        f"{100 * d('body_fraction'):g} % on the vehicle's body; Gaussian noise of "
        f"{d('noise_px'):g} px, {d('noisy_factor'):g}× on {d('noisy_cameras')} camera(s) and "
        f"up to {1 + d('border_noise'):g}× toward the image border; a matcher's score whose "
        f"structured wrong matches score like right ones). "
        f"{c['train_pairs']} training problems, {c['test_pairs']} test problems and "
        f"{c['shifted_pairs']} of a shifted set ({100 * c['shift_random_fraction']:g} % random, "
        f"{100 * c['shift_moving_fraction']:g} % on the moving object: fewer right matches, "
        f"a larger moving object). Every method: threshold {c['threshold_px']:g} px (/800 rad), "
        f"`max_samples` {c['max_samples']}, the same sampler keys.\n\n"
        f"The network (equinox): per-match features (both rays' directions and moments, both "
        f"camera-frame bearings and their difference, the cameras one-hot, the score and its "
        f"logit), {c['depth']} residual blocks of {c['width']} channels, each layer followed by "
        f"context normalization across the problem's matches (CNe) and a ReLU; two heads, "
        f"sampling logits (`sample_weights = sigmoid`) and refinement weights "
        f"(`weights = sigmoid`). Training (optax, adam), per seed: {c['cls_steps']} warm-up "
        f"steps of binary cross-entropy against the true inliers (both heads, "
        f"{c['batch']} problems a step), then {c['pose_steps']} steps (adam, its step "
        f"{c['pose_lr']:g} decaying as a cosine to 0) of the pose loss "
        f"`tanh(e / {c['loss_clip_deg']:g}°)`, `e` = max(rotation error, translation-direction "
        f"error) in radians, through the estimator ({c['batch']} problems a step, "
        f"`gem_jax.batched`). The gradient is the final refinement's, with the inlier set "
        f"held (implicit function theorem at the refined optimum): it reaches the refinement "
        f"weights of the inliers. The sampling head gets **no pose gradient** (no "
        f"score-function estimator as in NG-RANSAC): in the pose stage it keeps the "
        f"classification loss (weight {c['pose_bce']:g}). Masked: a problem whose estimate "
        f"failed, did not refine (`refined` False: zero gradient) or has a non-finite loss or "
        f"gradient; skipped: a step whose parameter gradient is not finite. Classification "
        f"only: the same warm-up, then as many more classification steps as the pose stage "
        f"has. Training seeds: {c['seeds']} (initialization and batches); the learned "
        f"methods' figures are their means over seeds.\n\n"
        f"Baselines: uniform LO-RANSAC (unit weights); score-guided sampling "
        f"(`sample_weights` = score, unit weights); the sigmoid of the score, "
        f"`sigmoid(a logit(score) + b)` with `a`, `b` the maximum-likelihood fit of a match "
        f"being right on {c['tune_pairs']} training problems (a = {r['sigmoid']['a']:.3f}, "
        f"b = {r['sigmoid']['b']:.3f}), as sample weights and as weights; oracles: the true "
        f"inliers as weights and sample weights, and the same with weights 1/σ² (the "
        f"generator's noise).\n\n"
        f"Metrics: the error of a problem is max(rotation error, translation-direction "
        f"error), infinite where the estimate failed; AUC@x is the exact integral of its "
        f"CDF up to x over x (the mean of max(0, 1 − e/x)), in percent, at fine thresholds "
        f"where it does not saturate on this simulator and at 5/10/20° (which only count "
        f"successes here); success: error below {c['success_deg']:g}°. Paired bootstrap "
        f"({c['bootstrap']} resamples of the problems) of each AUC difference, the learned "
        f"method's per-problem terms averaged over its seeds. By kind: the share of each "
        f"kind's matches among the returned inliers, and their mean refinement weight over "
        f"that of the right inliers. Times: per problem, the weights and the estimator call "
        f"(its value and weight gradient, the one compiled function of the run) on the first "
        f"{c['timing_pairs']} test problems. " + T.protocol(c["repeats"], "mean"))
    write_page(NAME, "Learned weights through the robust estimator", intro, secs, r,
               page_dir=args.page_dir, argv=[__file__, *args.argv])


if __name__ == "__main__":
    main()
