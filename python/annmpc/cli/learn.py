"""``annmpc dataset`` and ``annmpc train``: the expert's data and the network that imitates it."""
from __future__ import annotations

import time
from pathlib import Path

from .common import UsageError, comma_list, int_in, print_json, si_value


def _progress_enabled(a) -> bool:
    return not a.json


def _count(n: int, noun: str) -> str:
    """"1 condition", "70 conditions", "1,234 samples"."""
    return f"{n:,} {noun}{'' if n == 1 else 's'}"


# ---------------------------------------------------------------------------- dataset
def cmd_dataset(a) -> int:
    from ..fileio import check_out_file, write_json
    from ..learn import dataset as dsm
    from ..physics.conditions import load_conditions_file, training_conditions
    inputs = [("--conditions", a.conditions)]
    out = check_out_file(a.out, "--out", suffix=".npz", inputs=inputs)
    summary_path = check_out_file(out.with_suffix(".json"), "the summary", inputs=inputs)
    if a.paper_dataset and a.conditions:
        raise UsageError("--paper-dataset and --conditions exclude each other")
    if a.paper_dataset and a.delay_comp:
        raise UsageError("--delay-comp needs the expert to run; the paper's labels are imported as they are")
    if a.conditions and a.only:
        raise UsageError("--only selects among the paper's T1..T70; it does not apply to --conditions")
    t0 = time.perf_counter()
    if a.paper_dataset:
        ds = dsm.import_paper_dataset(a.paper_dataset, only=a.only or 70, delay_features=a.delay_features)
    else:
        conds = load_conditions_file(a.conditions) if a.conditions else training_conditions(a.only or 70)
        ds = dsm.build_dataset(conds, delay_features=a.delay_features, delay_comp=a.delay_comp,
                               workers=a.workers, progress=_progress_enabled(a))
    wall = time.perf_counter() - t0
    summary = {**ds.summary(), "path": str(out), "wall_s": wall}
    ds.save(out)
    write_json(summary_path, summary)
    if a.json:
        print_json({**summary, "summary_path": str(summary_path)})
    else:
        shares = "  ".join(f"{c}:{100 * s:.1f}%" for c, s in zip(dsm.CLASSES, summary["class_shares"]))
        print(f"{out}: {_count(ds.n_samples, 'sample')} x {_count(len(ds.features), 'feature')} from "
              f"{_count(len(ds.conditions), 'condition')} ({ds.source}) in {wall:.1f} s")
        print(f"  class shares {shares}")
        print(f"  sha256 {summary['sha256']}")
        print(f"  summary: {summary_path}")
    return 0


# ---------------------------------------------------------------------------- train
def _hidden_list(text: str) -> list:
    try:
        hs = [int(x) for x in comma_list(text)]
    except ValueError:
        raise UsageError(f"--hidden {text!r}: expected an integer or a comma-separated list (5,10,15)") from None
    if not hs or any(not 1 <= h <= 1024 for h in hs):
        raise UsageError(f"--hidden {text!r}: sizes must be 1..1024")
    if len(set(hs)) != len(hs):
        raise UsageError(f"--hidden {text!r}: repeated size")
    return hs


# Which optimiser each optimiser-specific option belongs to (the others are common to all three).
OPTION_OWNERS = (
    ("sigma", "--sigma", ("scg",), "an SCG parameter"),
    ("lambda_", "--lambda", ("scg",), "an SCG parameter"),
    ("lr", "--lr", ("adam", "lbfgs"), "SCG has no learning rate"),
    ("batch_size", "--batch-size", ("adam",), "scg and lbfgs are full batch"),
    ("min_grad", "--min-grad", ("scg", "lbfgs"), "adam's gradient is a minibatch's, not a convergence test"),
)


def _check_optimizer_options(a) -> None:
    """Refuse an option the chosen optimiser would silently ignore."""
    for dest, flag, owners, why in OPTION_OWNERS:
        if getattr(a, dest) is not None and a.optimizer not in owners:
            raise UsageError(f"{flag} applies to --optimizer {'|'.join(owners)}, not {a.optimizer} ({why})")


def cmd_train(a) -> int:
    from ..fileio import check_out_file, check_plot, same_file
    from ..learn.train import TrainConfig, grid_search
    from ..report.plots import plot_history
    if a.dataset:
        summary = Path(a.dataset).with_suffix(".json")      # where `annmpc dataset` writes its summary
        if same_file(a.out, summary):
            raise UsageError(f"--out {a.out} is the summary of --dataset {a.dataset} (annmpc dataset writes it "
                             "beside the .npz): writing the model there would destroy it; choose another name")
    out = check_out_file(a.out, "--out", suffix=".json", inputs=[("--dataset", a.dataset)])
    plot = check_plot(a.plot) if a.plot else None
    hiddens = _hidden_list(a.hidden)
    if a.dataset and (a.only or a.delay_features):
        raise UsageError("--only and --delay-features apply to --paper-dataset; a --dataset file is used as it is")
    _check_optimizer_options(a)
    given = {k: getattr(a, k) for k in ("sigma", "lambda_", "min_grad", "batch_size") if getattr(a, k) is not None}
    cfg = TrainConfig(hidden=hiddens[0], optimizer=a.optimizer, epochs=a.epochs, max_fail=a.max_fail,
                      lr=a.lr, seed=a.seed, threads=a.threads, precondition=a.precondition, **given)
    if a.dataset:
        from ..learn.dataset import load_dataset
        ds = load_dataset(a.dataset)
        source = str(a.dataset)
    else:
        from ..learn.dataset import import_paper_dataset
        ds = import_paper_dataset(a.paper_dataset, only=a.only or 70, delay_features=a.delay_features)
        source = str(a.paper_dataset)
    ds.rotation  # a dataset mixing rotations cannot make one model: fail before training
    t0 = time.perf_counter()
    best, rows = grid_search(ds, hiddens, cfg, progress=_progress_enabled(a))
    wall = time.perf_counter() - t0
    best.model.meta["dataset"]["path"] = source
    best.model.save(out)
    if plot:
        m = best.metrics
        title = (f"{a.optimizer.upper()} {best.model.inputs}-{best.model.hidden}-7 on {ds.source} data; test acc "
                 f"{m['test_accuracy']:.4f}; {m['stop_reason']} at epoch {m['epochs_run']}")
        plot_history(best, plot, title)
    metrics = {k: v for k, v in best.metrics.items()}
    report = {"model": str(out), **metrics, "rotation": best.model.rotation, "inputs": best.model.inputs,
              "optimizer": cfg.optimizer_settings(), "seed": cfg.seed, "threads": cfg.threads,
              "dataset": {"source": ds.source, "path": source, "sha256": ds.sha256, "samples": ds.n_samples},
              "total_wall_s": wall}
    if len(rows) > 1:
        report["grid"] = rows
    if plot:
        report["plot"] = str(plot)
    if a.json:
        print_json(report)
    else:
        for r in rows if len(rows) > 1 else []:
            print(f"  H={r['hidden']:4d}: train {r['train_accuracy']:.4f}  val {r['val_accuracy']:.4f}  "
                  f"test {r['test_accuracy']:.4f}  ({r['stop_reason']} at epoch {r['epochs_run']}, "
                  f"{r['wall_s']:.1f} s)")
        m = best.metrics
        print(f"{out}: {best.model.inputs}-{best.model.hidden}-7, accuracy train {m['train_accuracy']:.4f}  "
              f"val {m['val_accuracy']:.4f}  test {m['test_accuracy']:.4f}; best epoch {m['best_epoch']} "
              f"({m['stop_reason']} at {m['epochs_run']}); {wall:.1f} s")
        if plot:
            print(f"  plot: {plot}")
    return 0


# ---------------------------------------------------------------------------- registration
_nonneg_float = si_value(lo=0.0, lo_open=False)
_pos_float = si_value(lo=0.0)


def register(sub) -> None:
    d = sub.add_parser(
        "dataset", help="run the FS-MPC expert over the training conditions and store its decisions",
        description="Run the paper's FS-MPC expert in closed loop over the 70 training conditions T1..T70 "
                    "(or --only 60, or a --conditions file) and write features (measured io; the input order "
                    "if_alpha .. vref_beta of README.md, section Conventions) "
                    "and labels (vector index 0..6) to an .npz, with a JSON summary beside it. "
                    "--paper-dataset imports the published .mat files into the same format instead.")
    src = d.add_argument_group("source")
    src.add_argument("--paper-dataset", metavar="DIR", help="import the published dataset (Input_8Features/, "
                                                            "Targets-8inputs/) instead of running the expert")
    src.add_argument("--conditions", metavar="FILE",
                     help="TOML or JSON list of conditions for a custom sweep: each entry has name, params "
                          "(Vdc, L, C, Ts, Vref, f, rotation, R_f), load (kind + fields) and t_end")
    src.add_argument("--only", type=int, choices=(60, 70), help="the paper's first 60 (resistive) or all 70 conditions "
                                                                "(default 70)")
    g = d.add_argument_group("what to record")
    g.add_argument("--delay-features", action="store_true",
                   help="16 features: the 8 at sample k, then the same 8 at k-1 (zeros at k = 0)")
    g.add_argument("--delay-comp", action="store_true",
                   help="use the delay-compensated expert; the plant then applies each decision one sample late")
    d.add_argument("--workers", type=int_in(0, 64), default=2, help="processes for the diode-bridge runs (default 2; 0 or 1: "
                                                          "in this process)")
    d.add_argument("--out", default="dataset.npz", metavar="PATH.npz",
                   help="output file (default dataset.npz; the summary goes to PATH.json)")
    d.add_argument("--json", action="store_true", help="print the summary as JSON (no progress bar)")
    d.set_defaults(func=cmd_dataset)

    t = sub.add_parser(
        "train", help="train the MLP (inputs -> tanh hidden layer -> 7) to imitate the expert",
        description="Train the paper's network: min-max scaling to [-1, 1] fitted on the training split, tanh "
                    "hidden layer, softmax + cross-entropy, random 70/15/15 split. Default optimiser: scaled "
                    "conjugate gradient with MATLAB trainscg defaults, early stopping after --max-fail validation "
                    "failures, keeping the best validation epoch. Writes model.json (annmpc.model/1).")
    src = t.add_argument_group("data (one of)").add_mutually_exclusive_group(required=True)
    src.add_argument("--dataset", metavar="FILE.npz", help="a dataset written by annmpc dataset")
    src.add_argument("--paper-dataset", metavar="DIR", help="the published dataset, imported on the fly")
    t.add_argument("--only", type=int, choices=(60, 70), help="with --paper-dataset: samples 1-60 or 1-70 (default)")
    t.add_argument("--delay-features", action="store_true", help="with --paper-dataset: 16 features (k and k-1)")
    n = t.add_argument_group("network and optimiser")
    n.add_argument("--hidden", default="15", help="hidden units (default 15), or a list such as 5,10,15,20,30 for "
                                                  "a grid search that keeps the best validation accuracy")
    n.add_argument("--optimizer", choices=("scg", "adam", "lbfgs"), default="scg",
                   help="scg (default; full batch, one iteration per epoch), adam (minibatches), lbfgs (full batch, "
                        "up to 20 iterations per epoch)")
    n.add_argument("--epochs", type=int_in(1, 1_000_000), default=1000, help="maximum epochs (default 1000)")
    n.add_argument("--max-fail", type=int_in(1, 1_000_000), default=6, help="stop after this many validation failures (default 6)")
    n.add_argument("--min-grad", type=_nonneg_float, help="scg and lbfgs: stop below this gradient norm "
                                                          "(>= 0; default 1e-6)")
    n.add_argument("--sigma", type=_pos_float, help="SCG sigma (> 0; default 5e-5)")
    n.add_argument("--lambda", dest="lambda_", type=_pos_float, help="SCG lambda (> 0; default 5e-7)")
    n.add_argument("--lr", type=_pos_float, help="learning rate of adam (default 0.01) or lbfgs (default 1)")
    n.add_argument("--batch-size", type=int_in(1, 16384), help="adam's minibatch size (default 512; an epoch is one shuffled pass)")
    n.add_argument("--precondition", choices=("whiten", "none"), default="whiten",
                   help="whiten (default): the optimiser works on PCA-whitened inputs, folded back into the "
                        "first layer, so model.json holds the same network on min-max inputs; none: MATLAB's "
                        "behaviour (about 0.69 test accuracy on the paper's data instead of 0.74)")
    n.add_argument("--seed", type=int_in(0, 2**63 - 1), default=0, help="split and initialisation seed (default 0)")
    n.add_argument("--threads", type=int_in(1, 256), default=1, help="torch threads (default 1; results are reproducible for "
                                                         "a given seed and thread count)")
    t.add_argument("--out", default="model.json", metavar="FILE.json", help="output model (default model.json)")
    t.add_argument("--plot", metavar="FILE.png", help="draw the training curves (.png, .pdf, .svg, ...: the "
                                                     "extension picks the format)")
    t.add_argument("--json", action="store_true", help="print the metrics as JSON (no progress bar)")
    t.set_defaults(func=cmd_train)
