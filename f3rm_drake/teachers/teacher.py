"""The ``Teacher`` interface: frames of a scan in, patch-feature grids out."""

from __future__ import annotations

import abc
import contextlib
from typing import Iterator, Sequence

import numpy as np
import torch

from f3rm_drake.data.scan import ScanDataset
from f3rm_drake.teachers.preprocess import images_to_tensor, preprocess
from f3rm_drake.teachers.registry import TeacherSpec
from f3rm_drake.teachers.weights import Weights

#: Bumped when feature computation changes in a way the cache key cannot see.
FEATURE_CODE_VERSION = 1


def resolve_compute_dtype(device: str | torch.device, dtype: torch.dtype | str | None) -> torch.dtype:
    """The autocast dtype: fp16 on CUDA, bf16 on CPUs with native bf16 (AMX /
    AVX512-BF16), else fp32; an explicit ``dtype`` ("fp32", "bf16", "fp16" or a
    torch dtype) wins."""
    if isinstance(dtype, str):
        names = {"fp32": torch.float32, "float32": torch.float32, "bf16": torch.bfloat16,
                 "bfloat16": torch.bfloat16, "fp16": torch.float16, "float16": torch.float16}
        if dtype not in names:
            raise ValueError(f"unknown dtype {dtype!r}; use one of {', '.join(names)}")
        dtype = names[dtype]
    if dtype is not None:
        return dtype
    if torch.device(device).type == "cuda":
        return torch.float16
    if torch.device(device).type == "cpu" and torch.ops.mkldnn._is_mkldnn_bf16_supported():
        return torch.bfloat16
    return torch.float32


@contextlib.contextmanager
def inference_context(device: str | torch.device, dtype: torch.dtype) -> Iterator[None]:
    """``torch.inference_mode`` plus autocast to ``dtype`` (none for fp32)."""
    dev = torch.device(device).type
    with torch.inference_mode():
        if dtype == torch.float32:
            yield
        else:
            with torch.autocast(device_type=dev, dtype=dtype):
                yield


def cache_key(spec: TeacherSpec, weights: Weights) -> dict:
    """Everything a teacher's features depend on apart from the scan content
    (known before the model is built)."""
    return {"teacher": spec.name, "arch": spec.arch, "weights": weights.identity,
            "preprocessing": spec.preprocessing.to_dict(), "code_version": FEATURE_CODE_VERSION}


class Teacher(abc.ABC):
    """A teacher bound to a device, a compute dtype and resolved weights."""

    def __init__(self, spec: TeacherSpec, weights: Weights, device: str | torch.device = "cpu",
                 dtype: torch.dtype | str | None = None) -> None:
        self.spec = spec
        self.weights = weights
        self.device = torch.device(device)
        self.dtype = resolve_compute_dtype(self.device, dtype)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def feature_dim(self) -> int:
        return int(self.spec.feature_dim)

    def grid_size(self, width: int, height: int) -> tuple[int, int]:
        """(Wf, Hf) for a ``width`` x ``height`` image."""
        return self.spec.grid_size(width, height)

    def cell_to_pixel(self, width: int, height: int) -> np.ndarray:
        """(2, 2) cell -> pixel affine map (see ``f3rm_drake.teachers.preprocess``)."""
        return self.spec.preprocessing.cell_to_pixel(width, height)

    def cache_key(self) -> dict:
        """Everything the features depend on apart from the scan content."""
        return cache_key(self.spec, self.weights)

    @abc.abstractmethod
    def encode_frames(self, scan: ScanDataset, indices: Sequence[int]) -> torch.Tensor:
        """(B, Hf, Wf, D) float features of frames ``indices`` of ``scan``."""


class ImageTeacher(Teacher):
    """A teacher computing features from RGB with ``network`` (normalised
    (B, 3, h, w) images -> (B, Hf, Wf, D))."""

    def __init__(self, spec: TeacherSpec, weights: Weights, network: torch.nn.Module,
                 device: str | torch.device = "cpu", dtype: torch.dtype | str | None = None) -> None:
        super().__init__(spec, weights, device, dtype)
        self.network = network

    def encode(self, images: np.ndarray | torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 RGB -> (B, Hf, Wf, D) float32 features on ``device``."""
        with inference_context(self.device, self.dtype):
            x = preprocess(images_to_tensor(images, self.device), self.spec.preprocessing)
            out = self.network(x.to(self.dtype))
        return out.float()

    def encode_frames(self, scan: ScanDataset, indices: Sequence[int]) -> torch.Tensor:
        return self.encode(np.stack([scan.load_image(i) for i in indices]))
