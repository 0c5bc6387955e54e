"""Peer benchmark: the ``nerf`` field against nerfstudio's nerfacto on the same scan, split and rays per step.

``python -m f3rm_drake.bench nerf-peer --scan DIR [--downscale 2] [--steps N | --seconds S] [--rays 1024]
[--venv PATH] [--work DIR]``.

nerfacto (nerfstudio 1.1.5, its own ``Trainer`` and training callbacks, camera optimiser off) trains in a
subprocess of its own virtual environment (``--venv``, made and filled from the package registry when it
lacks nerfstudio; never the project's) on a nerfstudio dataset written from the scan: the training frames
only (every ``HOLDOUT_EVERY``-th frame is held out, as ``train_field`` does), the images as
``ScanDataset.load(downscale=...)`` reads them, the masks, the poses (nerfstudio orients, centres and
scales them as it does any dataset). It trains for ``--steps`` steps or ``--seconds`` seconds, then renders
the held-out frames at the pixels ``evaluate_field`` scores, mapped back to the scan's frame and metres
(depth: nerfacto's own, the median distance; its expected distance is ruined by the weight it leaves in
the far, contracted space). The nerf then trains on the same frames until it has done as many
steps and as many seconds; it is scored at both points. Both are scored by ``fields.training.evaluate_field``
(the numbers a field's metrics.json records): PSNR where the true surface is inside the field's box, median
depth error inside the workspace against the scan's depth. Training seconds exclude the scoring. The two run
one after the other with the same threads (set ``OMP_NUM_THREADS``).

Offline: nerfacto's LPIPS metric (AlexNet weights from the network) is replaced by a stub, and nerfstudio's
checkpoints are never read (torch >= 2.6 would need ``TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD=1``, set for the
subprocess all the same).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

NERFSTUDIO_VERSION = "1.1.5"
DEFAULT_VENV = Path("~/.cache/f3rm-drake/nerfstudio-venv").expanduser()
DEFAULT_STEPS = 300


# -- nerfacto, run inside the nerfstudio venv (imports nothing of f3rm_drake) ----------------------------------

def _nerfacto_main(request_path: str) -> int:
    """Trains nerfacto as ``request.json`` says and writes the held-out renders to ``renders.npz`` beside it."""
    import numpy as np
    import torch

    import warnings

    warnings.filterwarnings("ignore")  # nerfstudio 1.1.5 on this torch warns on every camera indexing
    req = json.loads(Path(request_path).read_text())
    torch.set_num_threads(int(req["threads"]))
    torch.manual_seed(0)
    import torchmetrics.image.lpip
    from nerfstudio.cameras.cameras import Cameras, CameraType
    from nerfstudio.configs.method_configs import method_configs
    from nerfstudio.data.dataparsers.nerfstudio_dataparser import NerfstudioDataParserConfig
    from nerfstudio.engine.callbacks import TrainingCallbackLocation

    class _NoLPIPS(torch.nn.Module):  # nerfacto builds LPIPS (AlexNet weights downloaded) for its eval metrics
        def forward(self, *args, **kwargs):
            return torch.zeros(())

    torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity = lambda *a, **k: _NoLPIPS()
    config = method_configs["nerfacto"]
    config.data = Path(req["data"])
    config.output_dir = Path(req["out"])
    config.vis = "tensorboard"
    config.machine.device_type = "cpu"
    config.mixed_precision = False
    never = 10**9
    config.max_num_iterations = never
    config.steps_per_save = config.steps_per_eval_batch = config.steps_per_eval_image = never
    config.steps_per_eval_all_images = never
    dm = config.pipeline.datamanager
    dm.train_num_rays_per_batch = dm.eval_num_rays_per_batch = int(req["rays"])
    dm.dataparser = NerfstudioDataParserConfig(data=Path(req["data"]), downscale_factor=1, eval_mode="all",
                                               load_3D_points=False)  # nerfstudio's orientation, centring, scale
    dm.data = Path(req["data"])
    config.pipeline.model.camera_optimizer.mode = "off"
    config.pipeline.model.eval_num_rays_per_chunk = 4096
    trainer = config.setup(local_rank=0, world_size=1)
    trainer.setup()
    train_s, step = 0.0, 0
    steps, seconds = req["steps"], req["seconds"]
    while (steps is not None and step < steps) or (seconds is not None and train_s < seconds):
        t0 = time.perf_counter()
        trainer.pipeline.train()
        for callback in trainer.callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.BEFORE_TRAIN_ITERATION)
        trainer.train_iteration(step)
        for callback in trainer.callbacks:
            callback.run_callback_at_location(step, location=TrainingCallbackLocation.AFTER_TRAIN_ITERATION)
        train_s += time.perf_counter() - t0
        step += 1
        if step % 25 == 0:
            print(f"nerfacto step {step}: {train_s:.1f} s", flush=True)
    model = trainer.pipeline.model
    model.eval()
    intr = req["intrinsics"]
    u, v = np.asarray(req["u"], np.float32), np.asarray(req["v"], np.float32)
    z_per_t = 1.0 / np.sqrt(((u - intr["cx"]) / intr["fx"]) ** 2 + ((v - intr["cy"]) / intr["fy"]) ** 2 + 1.0)
    outputs = trainer.pipeline.datamanager.train_dataparser_outputs  # the world -> nerfstudio similarity
    to_ns = torch.eye(4)
    to_ns[:3] = outputs.dataparser_transform
    scale = float(outputs.dataparser_scale)
    rgb, depth = [], []
    for c2w in req["camera_to_world"]:  # OpenGL camera-to-world in the scan's world frame
        X = to_ns @ torch.tensor(c2w, dtype=torch.float32)
        X[:3, 3] *= scale
        cameras = Cameras(camera_to_worlds=X[None, :3, :4], fx=intr["fx"], fy=intr["fy"], cx=intr["cx"],
                          cy=intr["cy"], width=intr["width"], height=intr["height"],
                          camera_type=CameraType.PERSPECTIVE)
        coords = torch.from_numpy(np.stack([v, u], -1))[:, None, :]  # (P, 1, 2): (row, column) pixel coordinates
        bundle = cameras.generate_rays(camera_indices=0, coords=coords)
        with torch.no_grad():
            out = model.get_outputs_for_camera_ray_bundle(bundle)
        rgb.append(out["rgb"].reshape(-1, 3).numpy())
        depth.append(out["depth"].reshape(-1).numpy() * z_per_t / scale)  # nerfacto's depth: the median distance
    np.savez(Path(request_path).with_name("renders.npz"), rgb=np.stack(rgb), depth=np.stack(depth),
             steps=step, train_s=train_s)
    return 0


# -- the benchmark (project venv) ---------------------------------------------------------------------------

def ensure_nerfstudio_venv(venv: Path) -> Path:
    """The venv's Python, with nerfstudio installed there first when it lacks it (torch pinned to the
    project's version, so that pip can reuse what it has). Fails with a clear message when it cannot."""
    python = venv / "bin" / "python"
    probe = [str(python), "-c", f"import nerfstudio, importlib.metadata as m; "
             f"assert m.version('nerfstudio') == '{NERFSTUDIO_VERSION}'"]
    if python.is_file() and subprocess.run(probe, capture_output=True).returncode == 0:
        return python
    import torch
    import torchvision

    pins = [f"nerfstudio=={NERFSTUDIO_VERSION}", f"torch=={torch.__version__.split('+')[0]}",
            f"torchvision=={torchvision.__version__.split('+')[0]}"]
    print(f"installing {' '.join(pins)} into {venv} (once; a few GB) ...", flush=True)
    steps = [[sys.executable, "-m", "venv", "--clear", str(venv)], [str(python), "-m", "pip", "install", *pins]]
    if python.is_file():
        steps = steps[1:]
    for cmd in steps:
        if subprocess.run(cmd).returncode != 0:
            raise SystemExit(f"could not set up nerfstudio in {venv} (`{' '.join(cmd)}` failed); install it there "
                             f"by hand (`{python} -m pip install {' '.join(pins)}`) or pass --venv with one that "
                             "has it")
    if subprocess.run(probe).returncode != 0:
        raise SystemExit(f"nerfstudio {NERFSTUDIO_VERSION} is installed in {venv} but does not import; see above")
    return python


def write_nerfstudio_dataset(dataset, train: list[int], out: Path) -> None:
    """The training frames of ``dataset`` as a nerfstudio ``transforms.json`` dataset in ``out``: its images
    and masks as read (downscaled), OpenGL poses, no depth (nerfacto uses none)."""
    import cv2
    import numpy as np

    from f3rm_drake.frames import opencv_to_opengl

    intr = dataset.intrinsics
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "masks").mkdir(exist_ok=True)
    frames = []
    for i in train:
        name = f"frame_{i:05d}.png"
        cv2.imwrite(str(out / "images" / name), cv2.cvtColor(np.asarray(dataset.load_image(i)), cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out / "masks" / name), dataset.load_mask(i).astype(np.uint8) * 255)
        X = opencv_to_opengl(dataset.frames[i].X_WC)
        frames.append({"file_path": f"images/{name}", "mask_path": f"masks/{name}", "transform_matrix": X.tolist()})
    meta = {"camera_model": "OPENCV", "w": intr.width, "h": intr.height, "fl_x": intr.fx, "fl_y": intr.fy,
            "cx": intr.cx, "cy": intr.cy, "k1": 0.0, "k2": 0.0, "p1": 0.0, "p2": 0.0, "frames": frames}
    (out / "transforms.json").write_text(json.dumps(meta, indent=1))


class RenderedViews:
    """Stands in for a field in ``evaluate_field``: hands back renders made elsewhere, frame by frame in the
    order they are asked for (checked against the poses and pixel count)."""

    def __init__(self, bounds, poses, renders: dict) -> None:
        import torch

        self.bounds = torch.as_tensor(bounds, dtype=torch.float32)
        self.teacher = "rgb"
        self._queue = list(zip(poses, renders["rgb"], renders["depth"]))

    def render_pixels(self, X_WC, intrinsics, u, v, outputs):
        import numpy as np
        import torch

        pose, rgb, depth = self._queue.pop(0)
        if not np.allclose(pose, X_WC) or rgb.shape[0] != u.numel():
            raise ValueError("renders asked for in another order or at other pixels than they were made")
        return {"rgb": torch.from_numpy(rgb).float().reshape(*u.shape, 3),
                "depth": torch.from_numpy(depth).float().reshape(u.shape)}


def _scores(metrics: dict) -> dict:
    depth = metrics.get("depth_error_median_m")
    return {"psnr_db": metrics.get("psnr"), "depth_med_mm": 1000 * depth if depth is not None else None}


def run_nerfacto(python: Path, dataset, train: list[int], held: list[int], work: Path, steps: int | None,
                 seconds: float | None, rays: int) -> dict:
    """Trains nerfacto in its venv (or reuses the run in ``work`` made with the same request); returns its
    steps, training seconds and renders of the held-out frames."""
    import numpy as np

    from f3rm_drake.fields.components.rendering import image_pixels
    from f3rm_drake.frames import opencv_to_opengl

    data = work / "nerfstudio_data"
    write_nerfstudio_dataset(dataset, train, data)
    intr = dataset.intrinsics
    u, v = image_pixels(intr, max(1, intr.width // 160))  # evaluate_field's pixels at its default width
    poses = [opencv_to_opengl(dataset.frames[i].X_WC).tolist() for i in held]
    request = {"scan": str(Path(dataset.root).resolve()), "downscale": dataset.downscale, "data": str(data),
               "out": str(work / "nerfstudio_out"), "steps": steps, "seconds": seconds,
               "rays": rays, "threads": _threads(), "camera_to_world": poses,
               "intrinsics": {"fx": intr.fx, "fy": intr.fy, "cx": intr.cx, "cy": intr.cy, "width": intr.width,
                              "height": intr.height},
               "u": u.reshape(-1).tolist(), "v": v.reshape(-1).tolist()}
    done = work / "request.json"
    if done.is_file() and json.loads(done.read_text()) == request and (work / "renders.npz").is_file():
        print(f"nerfacto: reusing the run in {work} (the same request)", flush=True)
    else:
        done.unlink(missing_ok=True)
        pending = work / "request.pending.json"
        pending.write_text(json.dumps(request))
        env = {**os.environ, "TORCH_FORCE_NO_WEIGHTS_ONLY_LOAD": "1", "PYTHONWARNINGS": "ignore"}
        rc = subprocess.run([str(python), str(Path(__file__).resolve()), str(pending)], env=env).returncode
        if rc != 0:
            raise SystemExit(f"nerfacto training failed (exit {rc}); see its output above")
        pending.replace(done)
    r = np.load(work / "renders.npz")
    return {"steps": int(r["steps"]), "train_s": float(r["train_s"]), "rgb": r["rgb"], "depth": r["depth"]}


def _threads() -> int:
    import torch

    return torch.get_num_threads()


class _Done(Exception):
    """Stops the nerf's training once both scoring points are passed."""


def run_nerf(dataset, train: list[int], held: list[int], steps: int, seconds: float, rays: int,
             overrides: dict | None = None) -> list[dict]:
    """Trains the nerf (the CPU defaults with ``overrides``, ``rays`` a step, no feature stage) until it has
    done ``steps`` steps and ``seconds`` training seconds; scores a copy of it at the first step past each,
    finished as ``train_nerf_field`` finishes a field (a last update of every occupancy cell, fp16 rounding)."""
    import copy
    import dataclasses

    import torch

    from f3rm_drake.fields.nerf import default_config, train_nerf_field
    from f3rm_drake.fields.scene import quantize
    from f3rm_drake.fields.training import evaluate_field, field_bounds

    cfg = dataclasses.replace(default_config("cpu"), steps=100 * max(steps, 1), feature_steps=0, rays_per_batch=rays,
                              **(overrides or {}))
    clock = {"train": 0.0, "last": time.perf_counter()}
    rows: list[dict] = []
    points = {"equal steps": lambda step: step >= steps, "equal time": lambda step: clock["train"] >= seconds}

    def on_step(step: int, field) -> None:
        clock["train"] += time.perf_counter() - clock["last"]
        for name, reached in list(points.items()):
            if reached(step):
                del points[name]
                scored = copy.deepcopy(field)  # as train_nerf_field ends: all cells re-evaluated, then fp16
                scored.update_occupancy(cfg.occupancy_alpha, cfg.occupancy_decay, generator=torch.Generator())
                m = evaluate_field(quantize(scored).eval(), dataset, held, None)
                rows.append({"field": f"nerf, {cfg.sampler} sampler ({name})", "steps": step, "train_s": clock["train"],
                             "s_per_step": clock["train"] / step, **_scores(m)})
                print(rows[-1], flush=True)
        if not points:
            raise _Done
        clock["last"] = time.perf_counter()

    try:
        train_nerf_field(dataset, train, "rgb", None, field_bounds(dataset), cfg, "cpu", progress=False,
                         on_step=on_step)
    except _Done:
        pass
    return rows


def main(argv: list[str]) -> int:
    p = argparse.ArgumentParser(prog="python -m f3rm_drake.bench nerf-peer", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scan", type=Path, required=True)
    p.add_argument("--downscale", type=int, default=None, help="read the scan at 1/N (ScanDataset.load)")
    budget = p.add_mutually_exclusive_group()
    budget.add_argument("--steps", type=int, default=None, help=f"nerfacto's steps (default {DEFAULT_STEPS})")
    budget.add_argument("--seconds", type=float, default=None, help="nerfacto's training seconds")
    p.add_argument("--rays", type=int, default=1024, help="rays per step, both fields")
    p.add_argument("--nerf-set", action="append", default=[], metavar="FIELD=VALUE",
                   help="override a NerfConfig field of the nerf (JSON value), e.g. sampler=proposal")
    p.add_argument("--venv", type=Path, default=DEFAULT_VENV, help=f"nerfstudio's venv (default {DEFAULT_VENV})")
    p.add_argument("--work", type=Path, default=None,
                   help="where the nerfstudio dataset and run go (default: a temp dir); a run there with the same "
                        "request (scan, split, pixels, budget, rays, threads) is reused")
    args = p.parse_args(argv)
    import tempfile

    from f3rm_drake.bench.common import print_table
    from f3rm_drake.data.scan import ScanDataset
    from f3rm_drake.bench.field import nerf_overrides
    from f3rm_drake.fields.nerf import nerf_box, default_config
    from f3rm_drake.fields.training import evaluate_field, field_bounds, split_frames

    steps = args.steps if args.steps is not None or args.seconds is not None else DEFAULT_STEPS
    python = ensure_nerfstudio_venv(args.venv)
    work = args.work or Path(tempfile.mkdtemp(prefix="f3rm_nerf_peer_"))
    work.mkdir(parents=True, exist_ok=True)
    dataset = ScanDataset.load(args.scan, downscale=args.downscale)
    if not dataset.has_depth:
        print("the scan has no depth: PSNR only", flush=True)
    train, held = split_frames(len(dataset))
    ns = run_nerfacto(python, dataset, train, held, work, steps, args.seconds, args.rays)
    box = nerf_box(field_bounds(dataset), default_config("cpu").box_margin)  # the nerf's box: the same PSNR pixels
    m = evaluate_field(RenderedViews(box, [dataset.frames[i].X_WC for i in held], ns), dataset, held, None)
    base = {"field": "nerfacto", "steps": ns["steps"], "train_s": ns["train_s"],
            "s_per_step": ns["train_s"] / max(ns["steps"], 1), **_scores(m)}
    print(base, flush=True)
    rows = [base] + run_nerf(dataset, train, held, ns["steps"], ns["train_s"], args.rays,
                             nerf_overrides(args.nerf_set))
    for r in rows[1:]:
        ratio = lambda k: r[k] / base[k] if r.get(k) is not None and base.get(k) else None  # noqa: E731
        point = r["field"].rsplit("(", 1)[1][:-1]
        rows.append({"field": f"ratio nerf/nerfacto ({point})", "s_per_step": ratio("s_per_step"),
                     "psnr_db": ratio("psnr_db"), "depth_med_mm": ratio("depth_med_mm")})
    intr = dataset.intrinsics
    print_table(rows, title=f"nerf vs nerfacto {NERFSTUDIO_VERSION} on {args.scan} ({len(train)} training / "
                f"{len(held)} held-out views, {intr.width}x{intr.height}, {args.rays} rays a step, "
                f"{_threads()} threads; train_s excludes scoring)")
    return 0


if __name__ == "__main__":  # inside the nerfstudio venv: python nerf_peer.py REQUEST.json
    sys.exit(_nerfacto_main(sys.argv[1]))
