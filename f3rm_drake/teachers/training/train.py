"""The resumable ``sim-lseg`` training loop and its checkpoints.

``train(data, out_dir, config)`` trains ``LSegNet`` (random initialisation, seed ``config.seed``)
on a ``TeacherData`` set with the contrastive objective (``objective``) against the frozen MiniLM
embeddings of the data set's vocabulary, AdamW with linear warm-up and cosine decay, optionally
under bf16 autocast. Batch ``step`` is drawn (frames and randomisation) from a generator seeded by
(seed, step), so a resumed run sees the batches an uninterrupted one would. Files in ``out_dir``,
each written atomically: ``state.pt`` (resume state, every ``checkpoint_every`` steps) and, at the
end, ``sim-lseg.bin`` (the shipped checkpoint, ``f3rm_drake.teachers.lseg``) and ``metrics.json``.
"""

from __future__ import annotations

import dataclasses
import io
import math
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch
from tqdm import tqdm

from f3rm_drake.io import atomic_write_bytes, atomic_write_json
from f3rm_drake.teachers.lseg import LSegConfig, LSegNet, checkpoint_dict, differences, plain, random_network
from f3rm_drake.teachers.training.augment import AugmentConfig, augment
from f3rm_drake.teachers.training.data import TeacherData
from f3rm_drake.teachers.training.objective import cell_accuracy, cell_targets, contrastive_loss

STATE_FILE = "state.pt"
STATE_FORMAT = "f3rm-drake-lseg-training-state"
CHECKPOINT_FILE = "sim-lseg.bin"
METRICS_FILE = "metrics.json"


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    """Settings of a training run (all of them are recorded in the checkpoint)."""

    steps: int = 3000
    batch_size: int = 8
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup: int = 100
    #: Exponent p of the per-description loss weights n_k ** -p (``objective``; 0: plain mean over cells).
    balance: float = 0.0
    seed: int = 0
    bf16: bool = False
    checkpoint_every: int = 200
    log_every: int = 25
    augment: AugmentConfig = AugmentConfig()

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        aug = d.get("augment")
        aug = AugmentConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in aug.items()}) \
            if aug is not None else AugmentConfig()
        return cls(**{**d, "augment": aug})


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up over ``warmup`` steps, then cosine decay to zero at ``steps``."""
    if step < config.warmup:
        return config.lr * (step + 1) / config.warmup
    t = (step - config.warmup) / max(1, config.steps - config.warmup)
    return config.lr * 0.5 * (1.0 + math.cos(math.pi * min(1.0, t)))


def normalise(images: torch.Tensor, preprocessing: dict) -> torch.Tensor:
    """(B, 3, h, w) [0, 1] images -> normalised with the preprocessing's mean/std, channels-last."""
    if preprocessing.get("mean") is not None:
        mean = torch.tensor(preprocessing["mean"]).view(1, 3, 1, 1)
        std = torch.tensor(preprocessing["std"]).view(1, 3, 1, 1)
        images = (images - mean) / std
    return images.contiguous(memory_format=torch.channels_last)


def batch(data: TeacherData, config: TrainConfig, step: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Randomised batch ``step``: ((B, 3, h, w) images in [0, 1], (B, h, w) long targets)."""
    g = torch.Generator().manual_seed(config.seed * 1_000_003 + step)
    frames = torch.randint(len(data), (config.batch_size,), generator=g).tolist()
    images, targets = [], []
    for k in frames:
        rgb, target = data.frame(k)
        image = torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
        image, target = augment(image, torch.from_numpy(target), config.augment, g)
        images.append(image)
        targets.append(target)
    return torch.stack(images), torch.stack(targets)


def _save(obj: dict, path: Path) -> None:
    buffer = io.BytesIO()
    torch.save(obj, buffer)
    atomic_write_bytes(path, buffer.getvalue())


def run_identity(data: TeacherData, config: TrainConfig, network_config: LSegConfig) -> dict:
    """What a resumed run must share with the saved one (all settings but how often it saves and logs)."""
    training = {k: v for k, v in plain(config.to_dict()).items() if k not in ("checkpoint_every", "log_every")}
    return {"training": training, "network": network_config.to_dict(), "data": data.digest()}


def default_text_encoder() -> Callable[[Sequence[str]], torch.Tensor]:
    """The frozen MiniLM sentence model of text queries (``f3rm_drake.teachers.oracle``)."""
    from f3rm_drake.teachers.oracle import MiniLMTextEncoder
    return MiniLMTextEncoder("cpu")


def train(data: TeacherData, out_dir: str | Path, config: TrainConfig = TrainConfig(),
          network_config: LSegConfig = LSegConfig(), text_encoder=None, progress: bool = True) -> dict:
    """Trains (or resumes) ``sim-lseg`` in ``out_dir`` (module doc); returns the metrics written to
    ``metrics.json`` (loss and batch accuracy history, final checkpoint path)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    identity = run_identity(data, config, network_config)
    network = random_network(network_config, config.seed)
    decay = [p for n, p in network.named_parameters() if p.ndim > 1]
    rest = [p for n, p in network.named_parameters() if p.ndim <= 1]
    optimizer = torch.optim.AdamW([{"params": decay, "weight_decay": config.weight_decay},
                                   {"params": rest, "weight_decay": 0.0}], lr=config.lr)
    step, history = 0, []
    state_path = out_dir / STATE_FILE
    if state_path.is_file():
        state = torch.load(state_path, map_location="cpu", weights_only=True)
        diffs = differences(state.get("identity", {}), identity, "saved", "now")
        if state.get("format") != STATE_FORMAT or diffs:
            raise ValueError(f"{state_path} is the state of another run (" + ("; ".join(diffs) or "format")
                             + "): pass another --out, or --overwrite to start again")
        network.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        step, history = int(state["step"]), list(state["history"])
    text_encoder = text_encoder or default_text_encoder()
    with torch.no_grad():
        text = text_encoder(data.vocabulary).float().cpu()
    preprocessing = data.manifest["preprocessing"]
    network.train().to(memory_format=torch.channels_last)

    def save_state() -> None:
        _save({"format": STATE_FORMAT, "identity": identity, "step": step, "history": history,
               "model": network.state_dict(), "optimizer": optimizer.state_dict()}, state_path)

    bar = tqdm(total=config.steps, initial=step, desc="train sim-lseg", unit="step", disable=not progress)
    running = []
    while step < config.steps:
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(config, step)
        images, targets = batch(data, config, step)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=config.bf16):
            features = network(normalise(images, preprocessing))
        cells = cell_targets(targets, LSegNet.STRIDE)
        loss = contrastive_loss(features, text, network.logit_scale, cells, config.balance)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        correct, total = cell_accuracy(features.detach(), text, cells)
        running.append((float(loss.detach()), correct, total))
        step += 1
        bar.update(1)
        if step % config.log_every == 0 or step == config.steps:
            history.append({"step": step, "loss": float(np.mean([r[0] for r in running])),
                            "accuracy": sum(r[1] for r in running) / max(1, sum(r[2] for r in running)),
                            "temperature": float(1.0 / network.logit_scale.detach().exp())})
            running = []
            bar.set_postfix(loss=f"{history[-1]['loss']:.3f}", acc=f"{history[-1]['accuracy']:.2f}")
        if step % config.checkpoint_every == 0 or step == config.steps:
            save_state()
    bar.close()
    checkpoint = out_dir / CHECKPOINT_FILE
    _save(checkpoint_dict(network.eval(), preprocessing, config.seed,
                          {**plain(config.to_dict()), "history": history}, data.summary()), checkpoint)
    metrics = {"checkpoint": str(checkpoint), "steps": step, "history": history, "data": data.summary()}
    atomic_write_json(out_dir / METRICS_FILE, metrics)
    return metrics
