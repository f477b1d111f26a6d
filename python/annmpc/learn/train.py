"""Training of the paper's MLP (inputs -> H tanh units -> 7 logits, softmax + cross-entropy).

What MATLAB's ``patternnet(H, 'trainscg')`` does, and what we do:
  * ``mapminmax`` to [-1, 1] -- fitted on the training split only (MATLAB fits on all the data);
  * random 70/15/15 split (``dividerand``) from a numpy Generator seeded with ``[seed, 0]``; the
    split does not depend on H, so a grid search compares sizes on the same rows;
  * initialisation like ``initnw``: Nguyen-Widrow for the tanh layer (magnitude 0.7 H^(1/R),
    random unit-norm row directions, biases spread linearly along the first weight's sign, then
    scaled to tanh's active range [-2, 2]); the softmax layer has an infinite active range, for
    which initnw falls back to uniform random weights and biases in [-1, 1]. Drawn from a numpy
    Generator seeded with ``[seed, 1, H]``;
  * performance = MATLAB's ``crossentropy``: the mean of -t log(y) over all N x 7 target
    elements, i.e. our per-sample cross-entropy divided by 7 (the paper's "validation error
    0.11108" is on this scale). SCG minimises exactly this, so trainscg's lambda and min_grad
    defaults keep their meaning (with soft targets, ``train(soft=...)``, the minimised loss, its
    history and early stopping add soft_alpha x KL). Metrics report the per-sample cross-entropy (nats);
  * SCG (:class:`annmpc.scg.SCG`, full batch, sigma 5e-5, lambda 5e-7, min_grad 1e-6), at most
    1000 epochs, stop after 6 consecutive validation failures (an epoch whose validation
    performance is worse than the best so far; an equal one neither counts nor resets), keep the
    weights of the best validation epoch;
  * one addition to MATLAB, on by default (``precondition="whiten"``): the optimiser sees the
    mapminmax inputs PCA-whitened (zero mean, identity covariance on the training split; LeCun,
    Bottou, Orr, Mueller, "Efficient BackProp", 1998, sec. 4.3: shift, decorrelate, equalise the
    covariances), and the whitening is folded into W1 and b1 afterwards, so model.json holds the
    paper's network on min-max inputs, the same function class, nothing new to run on the DSP.
    Why: the expert's decision turns on small differences of large, strongly correlated inputs
    (vref - vc, a capacitor current): the input covariance eigenvalues span 4.4 decades on the
    paper's data, and gradient methods crawl along those directions. Nguyen-Widrow then
    initialises the layer on the whitened inputs. ``precondition="none"`` is MATLAB's behaviour;
  * float64 throughout (MATLAB computes in double); torch's thread count is set (default 1) and
    recorded, since the partition of the reductions, hence the last bits, depend on it; for a
    given seed and thread count the result is reproducible on one machine (numpy's tanh and exp,
    see :class:`_Net`, choose their SIMD loop by CPU). One thread is also the fastest
    choice on a busy machine: with two, every small float64 exp/tanh waits for a descheduled
    OpenMP worker (measured: 14 ms instead of 0.01 ms per call under load).
Alternatives: ``adam`` (shuffled minibatches of ``batch_size``, one epoch = one pass, order from a
Generator seeded with ``[seed, 2]``) and ``lbfgs`` (full batch, up to 20 iterations per epoch).
The loss and gradient are hand-written (see :class:`_Net`) and checked against autograd.

Measured on the paper's 70 published samples (H = 15, full trainscg defaults, 2026-12-13):
  * ``precondition="none"`` (MATLAB): validation stop at epoch 585, test accuracy 0.6915, the
    paper's figure (it reports 0.693 and a best validation error of 0.111 at epoch 747). Train,
    validation and test accuracy stay within 0.5 % of each other: the limit is how fast SCG
    converges, not overfitting; without early stopping it first reaches 0.725 after ~6800 epochs.
    A convex linear softmax on the same inputs, solved to convergence, scores 0.687: the network
    sits at the linear solution and the nonlinear part is what SCG is slow to find.
  * ``"whiten"`` (default): validation stop at epoch 305-494, test accuracy 0.7415 / 0.7508 /
    0.7483 / 0.7488 for seeds 0-3, in 17-26 s instead of 30 s.
Re-measured 2026-12-24 on another machine of this project (tanh and exp now through numpy, see
:class:`_Net`): ``"none"`` validation stop at epoch 557, test accuracy 0.6885, 37 s; ``"whiten"``
stops at epochs 305-579, 0.7415 / 0.7512 / 0.7489 / 0.7490 for seeds 0-3, in 22-36 s. The code
before the numpy change, on that same machine: ``"none"`` ran all 1,000 epochs (0.6965, 108 s),
``"whiten"`` seed 1 0.7448 at epoch 348: the last bits differ between machines and builds, and SCG's
path, hence these figures, moves with them.

Final metrics are computed by the exported :class:`ann.ANNModel` (numpy float64), i.e. by the
artifact the controller runs, not by the torch graph.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace

import numpy as np

from .. import __version__
from ..control.ann import ANNModel, minmax_gain_offset
from ..errors import ConfigError
from ..physics.vectors import N_VECTORS

OPTIMIZERS = ("scg", "adam", "lbfgs")
PRECONDITIONERS = ("whiten", "none")
SPLIT = (0.70, 0.15, 0.15)
DEFAULT_LR = {"adam": 1e-2, "lbfgs": 1.0}
LBFGS_ITERS = 20
CHUNK = 16384             # columns per block of the hand-written forward/backward pass


@dataclass(frozen=True)
class TrainConfig:
    hidden: int = 15
    optimizer: str = "scg"
    epochs: int = 1000
    max_fail: int = 6
    min_grad: float = 1e-6
    sigma: float = 5e-5           # SCG
    lambda_: float = 5e-7         # SCG
    lr: float | None = None       # adam / lbfgs (default DEFAULT_LR)
    batch_size: int = 512         # adam only: minibatches per epoch = ceil(N_train / batch_size)
    seed: int = 0
    threads: int = 1
    precondition: str = "whiten"  # or "none" (MATLAB: SCG directly on the mapminmax inputs)
    soft_alpha: float = 0.0       # weight of the soft targets' KL term (train(..., soft=...)); 0: labels only

    def __post_init__(self) -> None:
        if self.optimizer not in OPTIMIZERS:
            raise ConfigError(f"optimizer must be one of {', '.join(OPTIMIZERS)}, got {self.optimizer!r}")
        if not (isinstance(self.hidden, int) and 1 <= self.hidden <= 1024):
            raise ConfigError(f"hidden units must be 1..1024, got {self.hidden!r}")
        if not (isinstance(self.epochs, int) and 0 <= self.epochs <= 1_000_000):
            raise ConfigError(f"epochs must be 0..1000000, got {self.epochs!r}")
        if not (isinstance(self.max_fail, int) and self.max_fail >= 1):
            raise ConfigError(f"max-fail must be an integer >= 1, got {self.max_fail!r}")
        if not (math.isfinite(self.min_grad) and self.min_grad >= 0):
            raise ConfigError(f"min-grad must be finite and >= 0, got {self.min_grad!r}")
        for name, v in (("sigma", self.sigma), ("lambda", self.lambda_)):
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"SCG {name} must be finite and > 0, got {v!r}")
        if self.lr is not None and not (math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"learning rate must be > 0, got {self.lr!r}")
        if not (isinstance(self.seed, int) and 0 <= self.seed < 2 ** 63):
            raise ConfigError(f"seed must be a non-negative integer, got {self.seed!r}")
        if not (isinstance(self.batch_size, int) and 1 <= self.batch_size <= CHUNK):
            raise ConfigError(f"batch size must be 1..{CHUNK}, got {self.batch_size!r}")
        if not (isinstance(self.threads, int) and 1 <= self.threads <= 256):
            raise ConfigError(f"threads must be 1..256, got {self.threads!r}")
        if not (math.isfinite(self.soft_alpha) and 0 <= self.soft_alpha <= 100):
            raise ConfigError(f"soft-target weight must be in [0, 100], got {self.soft_alpha!r}")
        if self.precondition not in PRECONDITIONERS:
            raise ConfigError(f"precondition must be one of {', '.join(PRECONDITIONERS)}, "
                              f"got {self.precondition!r}")

    def optimizer_settings(self) -> dict:
        soft = {"soft_alpha": self.soft_alpha} if self.soft_alpha else {}
        if self.optimizer == "scg":
            return {"name": "scg", "sigma": self.sigma, "lambda": self.lambda_, "min_grad": self.min_grad,
                    "epochs": self.epochs, "max_fail": self.max_fail, "batch": "full",
                    "precondition": self.precondition, **soft}
        return {**soft, "name": self.optimizer, "precondition": self.precondition,
                "lr": self.lr or DEFAULT_LR[self.optimizer],
                **({"min_grad": self.min_grad} if self.optimizer == "lbfgs" else {}),     # adam does not use it
                "epochs": self.epochs, "max_fail": self.max_fail,
                "batch": self.batch_size if self.optimizer == "adam" else "full",
                **({"max_iter_per_epoch": LBFGS_ITERS, "history_size": 100, "line_search": "strong_wolfe"}
                   if self.optimizer == "lbfgs" else {})}


def _split_counts(n: int, fractions=SPLIT) -> tuple:
    """(train, validation, test) sizes of :func:`split_indices` for ``n`` samples."""
    n_tr = max(1, int(round(fractions[0] * n)))
    n_va = max(1, int(round(fractions[1] * n)))
    n_va = max(0, min(n_va, n - n_tr - 1))
    return n_tr, n_va, max(0, n - n_tr - n_va)


def min_split_samples(fractions=SPLIT) -> int:
    """The fewest samples whose split leaves no part empty (6 for 70/15/15)."""
    return next(m for m in range(3, 1_000_000) if min(_split_counts(m, fractions)) > 0)


def split_indices(n: int, seed: int, fractions=SPLIT):
    """dividerand: a random permutation cut into round(0.70 n), round(0.15 n) and the rest.
    A dataset too small for every part to get a sample is refused: an empty validation split
    would stop nothing and an empty test split would score nothing (NaN metrics)."""
    counts = _split_counts(n, fractions)
    if min(counts) == 0:
        need = min_split_samples(fractions)
        shares = "/".join(f"{100 * f:g}" for f in fractions)
        raise ConfigError(f"the dataset has {n} sample{'' if n == 1 else 's'}: too few for a {shares} "
                          f"train/validation/test split with a sample in each part (need at least {need})")
    n_tr, n_va, _ = counts
    perm = np.random.default_rng([seed, 0]).permutation(n)
    return np.sort(perm[:n_tr]), np.sort(perm[n_tr:n_tr + n_va]), np.sort(perm[n_tr + n_va:])


@dataclass(frozen=True)
class Whitening:
    """z = (x - mean) @ T: PCA-whitened inputs (zero mean, identity covariance on the split it
    was fitted on)."""
    mean: np.ndarray        # (F,)
    T: np.ndarray           # (F, r), r <= F (directions without variance are dropped)

    def apply(self, X):
        return (np.asarray(X, float) - self.mean) @ self.T

    def fold(self, W1z, b1z):
        """First-layer weights on z -> the same layer on x (a = W1 x + b1)."""
        W1 = W1z @ self.T.T
        return W1, b1z - W1 @ self.mean


def whitening(X) -> Whitening:
    X = np.asarray(X, float)
    mean = X.mean(axis=0)
    lam, V = np.linalg.eigh(np.cov(X - mean, rowvar=False).reshape(X.shape[1], X.shape[1]))
    keep = lam > 1e-12 * max(float(lam.max()), 1e-300)
    if not keep.any():
        raise ConfigError("every input feature is constant on the training split; nothing to learn")
    return Whitening(mean, V[:, keep] / np.sqrt(lam[keep]))


def nguyen_widrow(rng: np.random.Generator, hidden: int, inputs: int, outputs: int = N_VECTORS):
    """MATLAB initnw for the tanh layer on inputs in [-1, 1]; rands for the softmax layer."""
    w_mag = 0.7 * hidden ** (1.0 / inputs)
    d = rng.uniform(-1.0, 1.0, (hidden, inputs))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    W1 = w_mag * d
    b1 = (w_mag * np.linspace(-1.0, 1.0, hidden) * np.sign(W1[:, 0])) if hidden > 1 else np.zeros(1)
    W1, b1 = 2.0 * W1, 2.0 * b1                       # [-1, 1] -> tansig's active range [-2, 2]
    W2 = rng.uniform(-1.0, 1.0, (outputs, hidden))
    b2 = rng.uniform(-1.0, 1.0, outputs)
    return W1, b1, W2, b2


class EarlyStopping:
    """MATLAB's validation check: a failure is an epoch whose validation performance is worse
    than the best so far; a better one resets the count and becomes the best; an equal one (e.g. a
    rejected SCG step, which leaves the weights unchanged) does neither. Stop at ``max_fail``."""

    def __init__(self, max_fail: int):
        self.max_fail = int(max_fail)
        self.best = math.inf
        self.best_epoch = None
        self.fails = 0

    def update(self, epoch: int, perf: float) -> bool:
        """Record one epoch's validation performance; True if it is the new best."""
        if not math.isfinite(perf):
            self.fails += 1
            return False
        if perf < self.best:
            self.best, self.best_epoch, self.fails = perf, epoch, 0
            return True
        if perf > self.best:
            self.fails += 1
        return False

    @property
    def stop(self) -> bool:
        return self.fails >= self.max_fail


@dataclass
class TrainResult:
    model: ANNModel
    metrics: dict
    history: dict = field(default_factory=dict)   # per epoch: loss/acc of train, val, test


def evaluate(model: ANNModel, X, y) -> dict:
    """Accuracy and per-sample cross-entropy (nats) of the exported model."""
    z = model.logits(X)
    z = z - z.max(axis=1, keepdims=True)
    logp = z - np.log(np.exp(z).sum(axis=1, keepdims=True))
    pred = np.argmax(z, axis=1)
    return {"accuracy": float(np.mean(pred == y)) if len(y) else math.nan,
            "cross_entropy": float(-np.mean(logp[np.arange(len(y)), y])) if len(y) else math.nan}


def confusion_matrix(y_true, y_pred, n: int = N_VECTORS) -> list:
    """rows = true class, columns = predicted class."""
    m = np.zeros((n, n), np.int64)
    np.add.at(m, (np.asarray(y_true), np.asarray(y_pred)), 1)
    return m.tolist()


def train(ds, cfg: TrainConfig = TrainConfig(), *, progress: bool = False, split=None, soft=None) -> TrainResult:
    """Train one network on dataset ``ds`` (an annmpc Dataset); see the module docstring.

    ``soft`` (N, 7): a target distribution per sample (e.g. from the expert's costs), used with
    ``cfg.soft_alpha`` > 0: the loss is then cross-entropy to the labels + soft_alpha x KL(soft ||
    network), on every split (validation too: early stopping watches the same loss)."""
    import torch

    t0 = time.perf_counter()
    rotation = ds.rotation                  # one model, one reference rotation: check before training
    X, y = np.asarray(ds.X, np.float64), np.asarray(ds.y, np.int64)
    n, n_in = X.shape
    if (soft is None) != (cfg.soft_alpha == 0):
        raise ConfigError("soft targets and a soft-target weight > 0 go together")
    if soft is not None:
        soft = np.asarray(soft, np.float64)
        if soft.shape != (n, N_VECTORS) or not np.all(np.isfinite(soft)) or soft.min() < 0 \
                or np.abs(soft.sum(axis=1) - 1).max() > 1e-9:
            raise ConfigError(f"soft targets must be ({n}, {N_VECTORS}) probabilities")
    tr, va, te = split if split is not None else split_indices(n, cfg.seed)
    if min(len(tr), len(va), len(te)) == 0:
        raise ConfigError(f"the split leaves an empty part ({len(tr)} train / {len(va)} validation / {len(te)} test "
                          "samples): every part needs at least one")
    x_min, x_max = X[tr].min(axis=0), X[tr].max(axis=0)
    gain, offset = minmax_gain_offset(x_min, x_max)
    Xs = X * gain + offset                  # the model's inputs (mapminmax)
    pre = whitening(Xs[tr]) if cfg.precondition == "whiten" else None
    Z = Xs if pre is None else pre.apply(Xs)
    W1, b1, W2, b2 = nguyen_widrow(np.random.default_rng([cfg.seed, 1, cfg.hidden]), cfg.hidden, Z.shape[1])

    old_threads = torch.get_num_threads()
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    try:
        net = _Net(Z, y, tr, va, te, (W1, b1, W2, b2), soft=soft, alpha=cfg.soft_alpha)
        opt = _make_optimizer(cfg, net.params)
        hist = {f"{p}_{m}": [] for p in ("train", "val", "test") for m in ("loss", "acc")}

        def record():
            out = net.metrics()
            for p, (loss, acc) in out.items():
                hist[f"{p}_loss"].append(loss)
                hist[f"{p}_acc"].append(acc)
            return out

        es = EarlyStopping(cfg.max_fail)
        batch_rng = np.random.default_rng([cfg.seed, 2])      # adam's minibatch order
        best = [p.detach().clone() for p in net.params]
        es.update(0, record()["val"][0])
        bar = None
        if progress:
            from ..progress import bar as progress_bar
            bar = progress_bar(cfg.epochs, f"{cfg.optimizer} H={cfg.hidden}", "epoch")
        stop, epoch, grad_norm = "maximum epochs", 0, math.inf
        try:
            for epoch in range(1, cfg.epochs + 1):
                if cfg.optimizer == "adam":
                    loss = _adam_epoch(opt, net, batch_rng, cfg.batch_size)
                else:
                    w0 = net._flat() if cfg.optimizer == "lbfgs" else None
                    loss = opt.step(net.closure)
                    if w0 is not None:
                        _restart_lbfgs_on_stall(opt, net.params[0], w0, net._flat())
                if not math.isfinite(float(loss)):
                    raise ConfigError(f"training diverged at epoch {epoch} (non-finite loss); "
                                      "try a smaller learning rate")
                # (adam's gradient is a minibatch's: not a convergence test)
                grad_norm = _grad_norm(opt, net.params) if cfg.optimizer != "adam" else math.nan
                perf = record()
                if es.update(epoch, perf["val"][0]):
                    best = [p.detach().clone() for p in net.params]
                if bar is not None:
                    bar.update(1)
                    if epoch % 10 == 0:
                        bar.set_postfix(val_acc=f"{hist['val_acc'][-1]:.4f}", fails=es.fails, refresh=False)
                if es.stop:
                    stop = "validation stop"
                    break
                if grad_norm <= cfg.min_grad:           # False for nan
                    stop = "minimum gradient"
                    break
        finally:
            if bar is not None:
                bar.close()
        W = [b.numpy().copy() for b in best]
        if pre is not None:
            W[0], W[1] = pre.fold(W[0], W[1])
    finally:
        torch.set_num_threads(old_threads)

    model = ANNModel.mlp(W[0], W[1], W[2], W[3], x_min, x_max, rotation=rotation, features=tuple(ds.features))
    metrics = {"hidden": cfg.hidden}
    for p, idx in (("train", tr), ("val", va), ("test", te)):
        m = evaluate(model, X[idx], y[idx])
        metrics[f"{p}_accuracy"] = m["accuracy"]
        metrics[f"{p}_cross_entropy"] = m["cross_entropy"]
    metrics["val_perf_matlab"] = metrics["val_cross_entropy"] / N_VECTORS
    metrics.update({
        "confusion_test": confusion_matrix(y[te], model.predict(X[te])),
        "best_epoch": int(es.best_epoch if es.best_epoch is not None else 0),
        "epochs_run": int(epoch),
        "stop_reason": stop,
        "final_grad_norm": float(grad_norm) if math.isfinite(grad_norm) else None,
        "split_counts": [int(len(tr)), int(len(va)), int(len(te))],
        "wall_s": time.perf_counter() - t0,
    })
    if cfg.optimizer == "scg":
        metrics["scg"] = {"iterations": opt.n_iter, "evaluations": opt.n_evals,
                          "rejected_steps": int(opt.scg_state.get("n_fail", 0)), "final_lambda": opt.lambda_k}
    model.meta = _meta(ds, cfg, metrics)
    return TrainResult(model, metrics, hist)


def _numpy_inplace(ufunc, t):
    """``ufunc`` (np.tanh, np.exp) applied to tensor ``t`` in place, through numpy (see _Net);
    returns ``t``."""
    ufunc(t.numpy(), out=t.numpy())
    return t


class _Net:
    """The MLP with a hand-written loss and gradient, samples as columns (MATLAB's layout).

    Autograd through ``F.cross_entropy`` on (N, 7) logits allocates a fresh 20 MB temporary per
    operation and costs about three times as much. Here the columns are processed in blocks of
    ``CHUNK`` that stay in cache, in buffers allocated once, with the gradient accumulated over
    the blocks (checked against autograd in the tests). The closure leaves the training loss and
    accuracy behind, so recording an accepted SCG step does not repeat its forward pass.

    tanh and exp run as numpy's ufuncs on the buffers (shared memory, in place): torch 2.13's
    float64 tanh is scalar code, numpy's is vectorised (measured here, one thread, 12 x 16,384
    blocks: tanh 6.6 vs 1.4 ns per element, exp 2.2 vs 0.9; the two agree within 1 ulp). tanh was
    a third of a cold hardware h3 training (96 s of 300, cProfile, Dec 2026). numpy picks its SIMD
    loop by CPU, so the last bits, like the thread count's reductions, may differ between
    machines."""

    CHUNK = CHUNK

    def __init__(self, Xs, y, tr, va, te, weights, soft=None, alpha: float = 0.0):
        import torch
        dt = torch.float64
        parts = (("train", tr), ("val", va), ("test", te))
        self.XT = {p: torch.from_numpy(np.ascontiguousarray(Xs[idx].T)).to(dt) for p, idx in parts}
        self.y = {p: torch.from_numpy(np.ascontiguousarray(y[idx])[None, :]) for p, idx in parts}
        self.params = [torch.tensor(a, dtype=dt) for a in weights]
        n, h = len(tr), self.params[0].shape[0]
        self.scale = 1.0 / (max(n, 1) * N_VECTORS)                 # MATLAB crossentropy: mean over N x 7
        self.Ys = torch.zeros((N_VECTORS, n), dtype=dt)           # one-hot targets times the scale
        self.Ys[self.y["train"][0], torch.arange(n)] = self.scale
        # Soft targets q (7, n) per split: the loss per sample is CE + alpha KL(q || p) =
        # (1 + alpha) logsumexp(z) - z_y - alpha q.z + alpha q.log q, whose gradient in the logits
        # is (1 + alpha) softmax - onehot - alpha q: the targets Ys gain alpha q.
        self.alpha, self.Q, self.qlogq = float(alpha), None, {}
        if soft is not None and self.alpha > 0:
            self.Q = {p: torch.from_numpy(np.ascontiguousarray(soft[idx].T)).to(dt) for p, idx in parts}
            self.qlogq = {p: float(np.sum(soft[idx] * np.log(np.where(soft[idx] > 0, soft[idx], 1.0))))
                          for p, idx in parts}
            self.Ys.add_(self.Q["train"], alpha=self.alpha * self.scale)
        c = min(self.CHUNK, max(n, len(va), len(te), 1))
        self._H = torch.empty((h, c), dtype=dt)                   # tanh activations
        self._D = torch.empty((h, c), dtype=dt)                   # 1 - h^2
        self._G = torch.empty((h, c), dtype=dt)                   # hidden-layer delta
        self._Z = torch.empty((N_VECTORS, c), dtype=dt)           # logits -> softmax -> d loss / d logits
        self._one = torch.ones((), dtype=dt)
        self._cache = None                                        # (flat weights, train CE, accuracy)

    def _flat(self):
        import torch
        return torch.cat([p.reshape(-1) for p in self.params])

    def _blocks(self, part):
        XT, y = self.XT[part], self.y[part]
        for c0 in range(0, XT.shape[1], self.CHUNK):
            n = min(self.CHUNK, XT.shape[1] - c0)
            yield c0, n, XT[:, c0:c0 + n], y[:, c0:c0 + n]

    def _forward(self, x, n):
        """Shifted logits z - max(z) of one block (in the Z buffer), activations in H."""
        import torch
        W1, b1, W2, b2 = self.params
        h, z = self._H[:, :n], self._Z[:, :n]
        torch.addmm(b1[:, None], W1, x, out=h)
        _numpy_inplace(np.tanh, h)
        torch.addmm(b2[:, None], W2, h, out=z)
        z.sub_(z.amax(dim=0, keepdim=True))                       # log-sum-exp shift
        return h, z

    def closure(self):
        """MATLAB crossentropy on the training split; sets each parameter's .grad."""
        import torch
        W1, b1, W2, b2 = self.params
        grads = [torch.zeros_like(p) for p in self.params]
        gW1, gb1, gW2, gb2 = grads
        ce = 0.0
        correct = 0
        for c0, n, x, yb in self._blocks("train"):
            h, z = self._forward(x, n)
            zy = z.gather(0, yb)                                   # shifted logit of the true class
            correct += int((zy >= 0.0).sum())
            loss, s, a = self._block_loss(z, zy, "train", slice(c0, c0 + n))
            ce += loss
            z.mul_((1.0 + a) * self.scale / s).sub_(self.Ys[:, c0:c0 + n])    # d loss / d logits
            d = torch.addcmul(self._one, h, h, value=-1.0, out=self._D[:, :n])
            g = torch.mm(W2.T, z, out=self._G[:, :n]).mul_(d)
            gW1.addmm_(g, x.T)
            gb1.add_(g.sum(dim=1))
            gW2.addmm_(z, h.T)
            gb2.add_(z.sum(dim=1))
        n_tr = self.XT["train"].shape[1]
        ce += self.alpha * self.qlogq.get("train", 0.0)
        self._cache = (self._flat(), ce / max(n_tr, 1), correct / max(n_tr, 1))
        for p, g in zip(self.params, grads):
            p.grad = g
        return torch.tensor(ce * self.scale, dtype=torch.float64)

    def batch_closure(self, cols):
        """Mean MATLAB crossentropy of the training columns ``cols`` (one block); sets .grad."""
        import torch
        W1, b1, W2, b2 = self.params
        n = len(cols)
        x = self.XT["train"][:, cols]
        yb = self.y["train"][:, cols]
        scale = 1.0 / (n * N_VECTORS)
        h, z = self._forward(x, n)
        zy = z.gather(0, yb)
        ce, s, a = self._block_loss(z, zy, "train", cols)
        z.mul_((1.0 + a) * scale / s).scatter_add_(0, yb, torch.full((1, n), -scale, dtype=z.dtype))
        if a:
            q = self.Q["train"][:, cols]
            z.sub_(q, alpha=a * scale)
            ce += a * float((q * torch.log(torch.where(q > 0, q, torch.ones_like(q)))).sum())
        d = torch.addcmul(self._one, h, h, value=-1.0, out=self._D[:, :n])
        g = torch.mm(W2.T, z, out=self._G[:, :n]).mul_(d)
        for p, gr in zip(self.params, (g @ x.T, g.sum(dim=1), z @ h.T, z.sum(dim=1))):
            p.grad = gr
        return ce * scale

    def _block_loss(self, z, zy, part: str, cols):
        """Loss summed over one block of shifted logits ``z`` (true class's ``zy``), columns ``cols``
        of split ``part``: sum of logsumexp - z_y, with soft targets (1 + alpha) logsumexp - z_y -
        alpha q.z (the constant alpha q.log q aside). Exponentiates z in place; returns (loss, the
        columns' sums of exp, the alpha applied: 0 without soft targets)."""
        if self.Q is None:
            s = _numpy_inplace(np.exp, z).sum(dim=0, keepdim=True)
            return float(s.log().sum() - zy.sum()), s, 0.0
        qz = float((self.Q[part][:, cols] * z).sum())
        s = _numpy_inplace(np.exp, z).sum(dim=0, keepdim=True)
        return float((1.0 + self.alpha) * s.log().sum() - zy.sum()) - self.alpha * qz, s, self.alpha

    def metrics(self) -> dict:
        """{split: (per-sample loss, accuracy)} at the current weights; the loss is the cross-entropy
        (+ alpha KL with soft targets). (Accuracy here counts a tie for the maximum as correct; the
        final metrics use the exported model.)"""
        import torch
        out = {}
        for p in ("train", "val", "test"):
            n_p = self.XT[p].shape[1]
            if n_p == 0:
                out[p] = (math.nan, math.nan)
                continue
            if p == "train" and self._cache is not None and torch.equal(self._cache[0], self._flat()):
                out[p] = self._cache[1:]
                continue
            ce, correct = 0.0, 0
            for c0, n, x, yb in self._blocks(p):
                _h, z = self._forward(x, n)
                zy = z.gather(0, yb)
                correct += int((zy >= 0.0).sum())
                ce += self._block_loss(z, zy, p, slice(c0, c0 + n))[0]    # the loss the closure minimises
            ce += self.alpha * self.qlogq.get(p, 0.0)
            out[p] = (ce / n_p, correct / n_p)
        return out


def _make_optimizer(cfg: TrainConfig, params):
    import torch
    if cfg.optimizer == "scg":
        from .scg import SCG
        return SCG(params, sigma=cfg.sigma, lambda_=cfg.lambda_, min_grad=cfg.min_grad)
    lr = cfg.lr or DEFAULT_LR[cfg.optimizer]
    if cfg.optimizer == "adam":
        return torch.optim.Adam(params, lr=lr)
    # One epoch = one call of up to 20 iterations (torch's default). With max_iter=1 per call
    # torch's LBFGS stalls for good after ~30 calls on the paper's data (its line search returns
    # t = 0, with autograd as well as with our gradient).
    return torch.optim.LBFGS(params, lr=lr, max_iter=LBFGS_ITERS, history_size=100, line_search_fn="strong_wolfe")


def _adam_epoch(opt, net, rng, batch_size: int):
    """One pass over the training split in shuffled minibatches; returns the mean batch loss."""
    import torch
    n = net.XT["train"].shape[1]
    perm = torch.from_numpy(rng.permutation(n))
    total = 0.0
    for b0 in range(0, n, batch_size):
        cols = perm[b0:b0 + batch_size]
        total += net.batch_closure(cols) * len(cols)
        opt.step()
    return torch.tensor(total / max(n, 1), dtype=torch.float64)


def _restart_lbfgs_on_stall(opt, key, w_before, w_after) -> None:
    """torch's LBFGS keeps returning (almost) zero steps once its strong-Wolfe search fails on a
    stale curvature memory (seen on the paper's data after a few hundred iterations); forget the
    memory then, so that the next step starts again from steepest descent."""
    import torch
    step = float(torch.linalg.vector_norm(w_after - w_before))
    if step <= 1e-12 * max(float(torch.linalg.vector_norm(w_before)), 1.0):
        st = opt.state[key]
        opt.state[key] = {"func_evals": st.get("func_evals", 0), "n_iter": 0}


def _grad_norm(opt, params) -> float:
    """|E'(w)| at the current weights (SCG tracks it; for the others: the last closure's)."""
    if hasattr(opt, "grad_norm") and hasattr(opt, "converged"):
        return float(opt.grad_norm)
    sq = sum(float((p.grad.double() ** 2).sum()) for p in params if p.grad is not None)
    return math.sqrt(sq)


# Run timings: the commands report them (logs, --json, the bench), the model file leaves them
# out, so the same weights give the same model.json: its sha256 names the model in the firmware
# manifest, the ONNX metadata and the check of `annmpc sil --model`.
TIMING_KEYS = frozenset({"wall_s", "train_s", "rollout_s", "dataset_s", "total_s"})


def without_timings(obj):
    """``obj`` (nested dicts and lists) without the TIMING_KEYS entries."""
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if k not in TIMING_KEYS}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


def _meta(ds, cfg: TrainConfig, metrics: dict, grid=None) -> dict:
    training = {"optimizer": cfg.optimizer_settings(), "hidden": cfg.hidden,
                "loss": "softmax cross-entropy (SCG minimises MATLAB's crossentropy = per-sample / 7)"
                        + (f" + {cfg.soft_alpha:g} x KL(soft targets || softmax); the history and early stopping "
                           "use that sum, the metrics' cross-entropies the labels'" if cfg.soft_alpha else ""),
                "init": "nguyen-widrow (MATLAB initnw; softmax layer uniform [-1, 1])"
                        + (" on the whitened inputs" if cfg.precondition == "whiten" else ""),
                "precondition": cfg.precondition,
                "scaling_fit": "training split", "split": list(SPLIT), "dtype": "float64",
                "threads": cfg.threads, "metrics": metrics}
    if grid is not None:
        training["grid"] = grid
    return without_timings({"training": training,
                            "dataset": {"sha256": ds.sha256, "source": ds.source, "samples": int(ds.n_samples),
                                        "conditions": [c.name for c in ds.conditions], "options": ds.options},
                            "seed": cfg.seed, "annmpc_version": __version__})


GRID_KEYS = ("hidden", "train_accuracy", "val_accuracy", "test_accuracy", "val_cross_entropy",
             "best_epoch", "epochs_run", "stop_reason", "wall_s")


def grid_search(ds, hiddens, cfg: TrainConfig = TrainConfig(), *, progress: bool = False):
    """Train each hidden size on the same split; keep the best validation accuracy (ties: lower
    validation cross-entropy, then the smaller network). Returns (best TrainResult, all rows)."""
    hiddens = list(hiddens)
    if not hiddens:
        raise ConfigError("empty list of hidden sizes")
    split = split_indices(len(ds.y), cfg.seed)
    results = [train(ds, replace(cfg, hidden=h), progress=progress, split=split) for h in hiddens]
    rows = [{k: r.metrics[k] for k in GRID_KEYS} for r in results]
    best = min(range(len(results)), key=lambda i: (-results[i].metrics["val_accuracy"],
                                                    results[i].metrics["val_cross_entropy"], hiddens[i]))
    chosen = results[best]
    if len(results) > 1:
        chosen.model.meta = _meta(ds, replace(cfg, hidden=hiddens[best]), chosen.metrics,
                                  grid={"criterion": "validation accuracy", "results": rows})
    return chosen, rows
