"""``f3rm-drake train-teacher``: train the ``sim-lseg`` teacher on a teacher data set (resumable)."""

from __future__ import annotations

import argparse
import shutil
from pathlib import Path


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from f3rm_drake.teachers.training.train import TrainConfig

    d = TrainConfig()
    parser.add_argument("--data", required=True, type=Path, help="data set from `f3rm-drake teacher-data`")
    parser.add_argument("--out", required=True, type=Path,
                        help="run directory: state.pt (resumes from it), sim-lseg.bin (the checkpoint), "
                             "metrics.json")
    parser.add_argument("--steps", type=int, default=d.steps, help="optimiser steps")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="images per step")
    parser.add_argument("--lr", type=float, default=d.lr, help="peak learning rate (AdamW)")
    parser.add_argument("--balance", type=float, default=d.balance,
                        help="per-description loss weight exponent p (n_k ** -p; 0: every cell weighs the same)")
    parser.add_argument("--seed", type=int, default=d.seed, help="initialisation and batch seed")
    parser.add_argument("--bf16", action="store_true", help="bf16 autocast (CPUs with native bf16)")
    parser.add_argument("--checkpoint-every", type=int, default=d.checkpoint_every,
                        help="steps between resume states")
    parser.add_argument("--threads", type=int, default=None, help="CPU threads for torch")
    parser.add_argument("--overwrite", action="store_true", help="discard a previous run in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch

    from f3rm_drake.teachers.training.data import TeacherData
    from f3rm_drake.teachers.training.train import TrainConfig, train
    from f3rm_drake.teachers.weights import checkpoint_env

    if args.steps < 1 or args.batch_size < 1:
        raise ValueError(f"--steps and --batch-size must be at least 1, got {args.steps} and {args.batch_size}")
    if args.threads:
        torch.set_num_threads(args.threads)
    data = TeacherData(args.data)
    if args.overwrite and args.out.exists():
        shutil.rmtree(args.out)
    config = TrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, balance=args.balance, seed=args.seed,
                         bf16=args.bf16, checkpoint_every=args.checkpoint_every)
    metrics = train(data, args.out, config, progress=not args.no_progress)
    last = metrics["history"][-1] if metrics["history"] else {}
    print(f"sim-lseg: {metrics['steps']} steps on {len(data)} frames ({len(data.vocabulary)} descriptions); "
          f"last loss {last.get('loss', float('nan')):.3f}, batch cell accuracy {last.get('accuracy', 0):.3f}")
    print(f"checkpoint {metrics['checkpoint']}: use it with --checkpoint, export "
          f"{checkpoint_env('sim-lseg')}=PATH, or copy it to $F3RM_WEIGHTS_DIR/sim-lseg.bin")
    return 0
