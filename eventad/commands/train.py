"""`eventad train`: train the model on a simulated dataset (CPU) and write a checkpoint.

    eventad train --config tiny --data DIR --out CKPT [--epochs N] [--seed S]
                  [--train-graph] [--train-cnn] [--cache DIR] [--workers N]

Trains the anomaly head with the paper's class weighting (0.27 / 1) on the dataset's train
split, reports the validation AUC per epoch and keeps the best epoch; docs/training.md.
"""

from __future__ import annotations

import argparse
import os
import shlex
import sys

HELP = "train the model (anomaly head; optionally graph and CNN) on a simulated dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", default="tiny", help="model config (default tiny)")
    p.add_argument("--data", required=True, help="dataset folder (eventad simulate --dataset)")
    p.add_argument("--out", required=True, help="checkpoint file to write")
    p.add_argument("--epochs", type=int, default=None, help="epochs (default 12)")
    p.add_argument("--seed", type=int, default=0, help="init, order and dropout seed (default 0)")
    p.add_argument(
        "--train-graph",
        action="store_true",
        help="also train the graph branch (AdamW 2e-4; features recomputed: slow)",
    )
    p.add_argument(
        "--train-cnn",
        action="store_true",
        help="also train the ResNet + fusion convs (AdamW 2e-4; slow)",
    )
    p.add_argument("--clips-per-batch", type=int, default=None, help="clips per batch (default 4)")
    p.add_argument(
        "--bptt",
        type=int,
        default=None,
        help="truncated back-propagation length in frames (default 20)",
    )
    p.add_argument("--lr", type=float, default=None, help="head learning rate (default 1e-3)")
    p.add_argument(
        "--cache",
        help="folder for precomputed (frozen) object features, reused "
        "when the weights and clips are unchanged",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="processes for feature extraction (default: CPU count, at most 4)",
    )
    p.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch threads of the main process (default 1; see docs/training.md)",
    )
    p.add_argument("--force", action="store_true", help="replace an existing checkpoint")


def run(args: argparse.Namespace) -> dict:
    from pathlib import Path

    from eventad.runtime.core.config import load_config
    from eventad.runtime.core.errors import InputError, require_module

    out = Path(args.out)
    if out.exists() and not args.force:
        raise InputError(out, "already exists (use --force to replace it)")
    if out.is_dir():
        raise InputError(out, "is a folder", field="--out", expected="a checkpoint file path")
    if args.workers < 0:
        raise InputError("--workers", "", expected=">= 0", got=args.workers)
    if args.threads < 1:
        raise InputError("--threads", "", expected=">= 1", got=args.threads)
    require_module("torch", "export")
    from eventad.export.train import TrainOptions, train_dataset

    cfg = load_config(args.config)
    given = {
        "epochs": args.epochs,
        "clips_per_batch": args.clips_per_batch,
        "bptt_frames": args.bptt,
        "lr_head": args.lr,
    }
    options = TrainOptions(
        seed=args.seed,
        train_graph=args.train_graph,
        train_cnn=args.train_cnn,
        **{k: v for k, v in given.items() if v is not None},
    )
    workers = args.workers or max(1, min(4, os.cpu_count() or 1))
    command = (
        "eventad " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        if sys.argv and sys.argv[0].endswith("eventad")
        else None
    )
    log = (lambda s: None) if args.quiet else None  # None: tqdm.write to stderr
    return train_dataset(
        cfg,
        args.data,
        out,
        options,
        cache_dir=args.cache,
        workers=workers,
        threads=args.threads,
        progress=not args.quiet,
        log=log,
        command=command,
    )


def format_human(r: dict) -> str:
    lines = [
        f"checkpoint {r['checkpoint']} ({r['checkpoint_bytes'] / 1e6:.1f} MB, config "
        f"{r['config']}, trained: {', '.join(r['trained'])})"
    ]
    for split, s in r["splits"].items():
        lines.append(
            f"  {split}: {s['clips']} clips, {s['frames']} frames, {s['objects']} "
            f"objects ({s['positive_objects']} positive)"
        )
    lines.append(
        f"  {'epoch':>5s} {'train loss':>10s} {'val loss':>9s} {'val AUC':>8s} "
        f"{'val AP':>7s} {'lr':>8s}"
    )
    for h in r["history"]:

        def f(v, w):
            return f"{'-':>{w}s}" if v is None else f"{v:{w}.3f}"

        mark = " *" if h["epoch"] == r["best_epoch"] else ""
        lines.append(
            f"  {h['epoch']:5d} {h['train_loss']:10.4f} {f(h['val_loss'], 9)} "
            f"{f(h['val_auc'], 8)} {f(h['val_ap'], 7)} {h['lr_head']:8.1e}{mark}"
        )
    best = "-" if r["best_val_auc"] is None else f"{r['best_val_auc']:.3f}"
    lines.append(
        f"  best epoch {r['best_epoch']} (val AUC {best})"
        f"; features {r['feature_seconds']:.1f} s, training {r['train_seconds']:.1f} s, "
        f"total {r['total_seconds']:.1f} s"
    )
    return "\n".join(lines)
