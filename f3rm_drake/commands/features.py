"""``f3rm-drake features``: compute (or reuse) a teacher's cached patch features of a scan."""

from __future__ import annotations

import argparse

from f3rm_drake.commands import add_downscale_argument


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True,
                        help="scan directory (from `f3rm-drake scan`); the features go to "
                             "<data>/features/<teacher>/ (fp16, reused when there)")
    parser.add_argument("--teacher", required=True,
                        help="teacher name (see `f3rm-drake teachers`), e.g. clip-vit-l14-336, or sim-oracle "
                             "(PRIVILEGED simulation ground truth)")
    add_downscale_argument(parser)
    parser.add_argument("--checkpoint", default=None,
                        help="local weights file or directory (else $F3RM_<TEACHER>_CHECKPOINT, "
                             "$F3RM_WEIGHTS_DIR, the Hugging Face cache)")
    parser.add_argument("--random-init", action="store_true",
                        help="random weights (tests and benchmarks only: the features mean nothing)")
    parser.add_argument("--device", default="cpu", help="torch device, e.g. cpu or cuda")
    parser.add_argument("--dtype", default=None, choices=["fp32", "bf16", "fp16"],
                        help="autocast dtype (default: fp16 on CUDA, bf16 on CPUs that support it, else fp32)")
    parser.add_argument("--batch-size", type=int, default=None, help="images per forward pass")
    parser.add_argument("--threads", type=int, default=None,
                        help="CPU threads for torch (default: torch's; 1 is much faster on an oversubscribed CPU)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import torch

    from f3rm_drake.data.scan import ScanDataset
    from f3rm_drake.teachers import extract_features, get_spec

    if args.threads:
        torch.set_num_threads(args.threads)
    spec = get_spec(args.teacher)
    if spec.privileged:
        print(f"note: {args.teacher} is PRIVILEGED: it reads the simulator's ground-truth labels "
              "(an upper bound, not a perception model)")
    scan = ScanDataset.load(args.data, cache_mb=0, downscale=args.downscale)  # each image is read once
    fm = extract_features(scan, args.teacher, batch_size=args.batch_size, progress=not args.no_progress,
                          device=args.device, dtype=args.dtype, checkpoint=args.checkpoint,
                          random_init=args.random_init)
    n, hf, wf, d = fm.features.shape
    read_at = f" (read at 1/{scan.downscale} of their size)" if scan.downscale > 1 else ""
    print(f"{args.teacher}: {n} frames of {wf}x{hf} cells x {d} (fp16) for {fm.image_size[0]}x"
          f"{fm.image_size[1]} images{read_at} in {args.data}/features/{args.teacher}/")
    return 0
