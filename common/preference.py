"""The preference model r_ψ over single images and its losses (paper Sec. 3.3, Eq. 3, 4).

Labels follow the paper: y = 0 if image 1 (σ⁰) is better, y = 1 if image 2 (σ¹) is, y = −1
for no preference; pairs with y = −1 are excluded from both losses.
Bradley–Terry: P[σ⁰ ≻ σ¹] = exp r_ψ(σ⁰) / (exp r_ψ(σ⁰) + exp r_ψ(σ¹)) = σ(r_ψ(σ⁰) − r_ψ(σ¹)).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.pbrs import potential


class PreferenceCNN(nn.Module):
    """r_ψ: the paper's CNN (Table 2: kernels [5,3,3,3], channels [16,32,64,128], strides [3,2,2,2]).

    Input uint8 images (B, H, W, 3); output one unbounded score per image. The potential is
    λσ(score) (common.pbrs); the sigmoid is not part of the module so the BT loss stays exact.
    """

    def __init__(self, image_size: int, kernels: Sequence[int] = (5, 3, 3, 3),
                 channels: Sequence[int] = (16, 32, 64, 128), strides: Sequence[int] = (3, 2, 2, 2)):
        super().__init__()
        layers: list[nn.Module] = []
        c_in = 3
        for k, c, s in zip(kernels, channels, strides, strict=True):
            layers += [nn.Conv2d(c_in, c, kernel_size=k, stride=s), nn.LeakyReLU(0.01)]
            c_in = c
        self.conv = nn.Sequential(*layers)
        try:
            with torch.no_grad():
                n_flat = self.conv(torch.zeros(1, 3, image_size, image_size)).numel()
        except RuntimeError:
            n_flat = 0
        if n_flat == 0:
            raise ValueError(f"image_size {image_size} is too small for this CNN (kernels {list(kernels)}, "
                             f"strides {list(strides)})")
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, 256), nn.LeakyReLU(0.01), nn.Linear(256, 1))
        self.image_size = image_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)
        return self.head(self.conv(x)).squeeze(-1)


class _BasicBlock(nn.Module):
    def __init__(self, c_in: int, c_out: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm2d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)))
        y = self.bn2(self.conv2(y))
        return F.relu(y + (x if self.down is None else self.down(x)))


class PreferenceResNet18(nn.Module):
    """r_ψ for Franka Kitchen (Table 2: ResNet-18), randomly initialised, one score per image.

    The standard ResNet-18 layout (7×7/2 stem, max-pool, four stages of two basic blocks with
    64, 128, 256, 512 channels, global average pooling), written here so that no torchvision
    build has to match the installed torch."""

    def __init__(self, image_size: int):
        super().__init__()
        if image_size < 32:
            raise ValueError(f"image_size {image_size} is too small for ResNet-18 (needs >= 32)")
        self.stem = nn.Sequential(nn.Conv2d(3, 64, 7, 2, 3, bias=False), nn.BatchNorm2d(64), nn.ReLU(),
                                  nn.MaxPool2d(3, 2, 1))
        blocks, c = [], 64
        for c_out, stride in ((64, 1), (128, 2), (256, 2), (512, 2)):
            blocks += [_BasicBlock(c, c_out, stride), _BasicBlock(c_out, c_out, 1)]
            c = c_out
        self.blocks = nn.Sequential(*blocks)
        self.head = nn.Linear(512, 1)
        self.image_size = image_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div_(255.0).sub_(0.5)
        x = self.blocks(self.stem(x))
        return self.head(x.mean(dim=(2, 3))).squeeze(-1)


def _valid(labels: torch.Tensor) -> torch.Tensor:
    return labels >= 0


def bradley_terry_ce(score0: torch.Tensor, score1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Eq. 3: −E[𝕀(σ⁰≻σ¹) log P[σ⁰≻σ¹] + 𝕀(σ¹≻σ⁰) log P[σ¹≻σ⁰]], −1 labels excluded."""
    keep = _valid(labels)
    if not keep.any():
        return score0.sum() * 0.0
    # logits over (image 1, image 2); the target index is y itself (0 → image 1, 1 → image 2)
    logits = torch.stack([score0[keep], score1[keep]], dim=-1)
    return F.cross_entropy(logits, labels[keep].long())


def preference_mae(score0: torch.Tensor, score1: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Eq. 4: E ½[ | |y−1| − P[σ⁰≻σ¹] | + | y − P[σ¹≻σ⁰] | ], −1 labels excluded.

    (The paper writes a leading minus; minimising the absolute error is what it means.)
    """
    keep = _valid(labels)
    if not keep.any():
        return score0.sum() * 0.0
    y = labels[keep].float()
    p0 = torch.sigmoid(score0[keep] - score1[keep])   # P[σ⁰ ≻ σ¹]
    p1 = 1.0 - p0                                     # P[σ¹ ≻ σ⁰]
    return 0.5 * ((torch.abs(torch.abs(y - 1.0) - p0) + torch.abs(y - p1))).mean()


LOSSES = {"ce": bradley_terry_ce, "mae": preference_mae}


@torch.no_grad()
def preference_accuracy(score0: torch.Tensor, score1: torch.Tensor, labels: torch.Tensor) -> float:
    keep = _valid(labels)
    if not keep.any():
        return float("nan")
    pred = (score1[keep] > score0[keep]).long()
    return float((pred == labels[keep].long()).float().mean())


def build_preference_model(image_size: int, kernels: Sequence[int], channels: Sequence[int],
                           strides: Sequence[int], model: str = "cnn") -> nn.Module:
    """r_ψ as Table 2 specifies: the CNN (Meta-World) or ResNet-18 (Franka Kitchen)."""
    if model == "resnet18":
        return PreferenceResNet18(image_size)
    if model == "cnn":
        return PreferenceCNN(image_size, kernels, channels, strides)
    raise ValueError(f"unknown preference model {model!r}; known: cnn, resnet18")


class Potential:
    """Φ(s) = λσ(r_ψ(I(s))) over uint8 images, evaluated in batches without gradients (Eq. 5).

    Terminal states are zeroed by the caller (the replay buffer knows which they are).
    With lam = 1 it is RL-VLM-F's learned reward σ(r_ψ(I(s'))) instead."""

    def __init__(self, model: nn.Module, lam: float, device: str = "cpu", batch: int = 1024):
        self.model = model.to(device).eval()
        self.lam, self.device, self.batch = lam, device, batch

    @torch.no_grad()
    def __call__(self, images: np.ndarray) -> np.ndarray:
        out = np.empty(len(images), np.float32)
        for i in range(0, len(images), self.batch):
            x = torch.from_numpy(np.ascontiguousarray(images[i:i + self.batch])).to(self.device)
            out[i:i + len(x)] = potential(self.model(x).float().cpu().numpy(), self.lam)  # Φ = λσ(r_ψ), Eq. 5
        return out
