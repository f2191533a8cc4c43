"""The preference model r_ψ over single images and its losses (paper Sec. 3.3, Eq. 3, 4).

Labels follow the paper: y = 0 if image 1 (σ⁰) is better, y = 1 if image 2 (σ¹) is, y = −1
for no preference; pairs with y = −1 are excluded from both losses.
Bradley–Terry: P[σ⁰ ≻ σ¹] = exp r_ψ(σ⁰) / (exp r_ψ(σ⁰) + exp r_ψ(σ¹)) = σ(r_ψ(σ⁰) − r_ψ(σ¹)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.algo.pbrs import potential

HEADS = ("reference", "mlp")


class PreferenceCNN(nn.Module):
    """r_ψ: the paper's CNN (Table 2: kernels [5,3,3,3], channels [16,32,64,128], strides [3,2,2,2]).

    Input uint8 images (B, H, W, 3); output one score f per image. ``head``:

    * ``reference`` (default) — exactly RL-VLM-F's image reward network, which the paper takes its
      values from (github yufeiwang63/RL-VLM-F, ``conv_net.CNN`` via ``reward_model.gen_image_net``):
      unpadded convolutions each followed by ReLU, flatten, one Linear to a scalar; pixels / 255; conv
      weights uniform ±1/√fan-in with zero bias, the last layer uniform ±1e-3. At 300 px: 113,697
      parameters (the reference also builds 480 BatchNorm parameters it never uses; not copied).
    * ``mlp`` — this project's earlier head: LeakyReLU convolutions, Linear(·→256), LeakyReLU,
      Linear(256→1), pixels / 255 − 0.5 (≈4M parameters at 300 px).

    "Output activation: sigmoid" (Table 2). The reference ends in an output activation (tanh)
    applied inside the network, and trains the Bradley–Terry loss on those bounded outputs. The
    paper lists sigmoid in its place and says the sigmoid is what "transform[s] the preference
    model into the potential function". Read together: one sigmoid, σ(f), is both the bounded
    output that the loss sees (``bounded_scores``: the trainer applies σ before Eq. 3/4) and what λ
    scales into the potential, Φ = λσ(f) (Eq. 5 with r_ψ = f) — not a sigmoid on top of another.
    The module returns f itself, so Φ is computed in one place (common.algo.pbrs) for every head.
    """

    def __init__(self, image_size: int, kernels: Sequence[int] = (5, 3, 3, 3),
                 channels: Sequence[int] = (16, 32, 64, 128), strides: Sequence[int] = (3, 2, 2, 2),
                 head: str = "reference"):
        super().__init__()
        if head not in HEADS:
            raise ValueError(f"unknown preference head {head!r}; known: {', '.join(HEADS)}")
        act = nn.ReLU if head == "reference" else (lambda: nn.LeakyReLU(0.01))
        layers: list[nn.Module] = []
        c_in = 3
        for k, c, s in zip(kernels, channels, strides, strict=True):
            layers += [nn.Conv2d(c_in, c, kernel_size=k, stride=s), act()]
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
        if head == "reference":
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, 1))
            with torch.no_grad():
                for m in self.conv:
                    if isinstance(m, nn.Conv2d):
                        bound = 1.0 / math.sqrt(m.in_channels * m.kernel_size[0] * m.kernel_size[1])
                        m.weight.uniform_(-bound, bound)
                        m.bias.zero_()
                self.head[1].weight.uniform_(-1e-3, 1e-3)
                self.head[1].bias.uniform_(-1e-3, 1e-3)
            self.shift = 0.0
        else:
            self.head = nn.Sequential(nn.Flatten(), nn.Linear(n_flat, 256), nn.LeakyReLU(0.01), nn.Linear(256, 1))
            self.shift = 0.5
        self.bounded_scores = head == "reference"
        self.image_size = image_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
        if self.shift:
            x = x.sub_(self.shift)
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
    """r_ψ for Franka Kitchen (Table 2: ResNet-18), one score per image.

    As the reference (RL-VLM-F's ``gen_image_net2``: torchvision ``ResNet(BasicBlock, [2, 2, 2, 2],
    num_classes=1)``): randomly initialised — no pretrained weights — pixels / 255, global average
    pooling, Linear(512 → 1); 11,177,025 parameters, torchvision's resnet18(num_classes=1) layout.
    Written here rather than imported because torchvision's wheels pin one torch build each and
    the CPU torch this project pins has no matching torchvision (it fails to import beside it).
    Output: as ``PreferenceCNN`` (``bounded_scores``: σ before the loss, Φ = λσ(f))."""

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
        self.bounded_scores = True
        self.image_size = image_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.permute(0, 3, 1, 2).float().div_(255.0)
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


def loss_scores(model: nn.Module, scores: torch.Tensor) -> torch.Tensor:
    """What Eq. 3/4 see of the model's scores f: σ(f) for a model with the paper's bounded output
    (Table 2, "output activation: sigmoid"; see PreferenceCNN), f itself otherwise."""
    return torch.sigmoid(scores) if getattr(model, "bounded_scores", False) else scores


@torch.no_grad()
def preference_accuracy(score0: torch.Tensor, score1: torch.Tensor, labels: torch.Tensor) -> float:
    keep = _valid(labels)
    if not keep.any():
        return float("nan")
    pred = (score1[keep] > score0[keep]).long()
    return float((pred == labels[keep].long()).float().mean())


class PreferenceEnsemble(nn.Module):
    """r_ψ as an ensemble of members (RL-VLM-F and PEBBLE: 3), each trained on its own shuffled batches.

    The reference combines its members as the mean of their activated outputs (RL-VLM-F
    ``reward_model.r_hat``: the mean of the tanh outputs). Here a member's activated output is σ(f_i)
    (``bounded_scores``), so the ensemble's σ(f) is their mean: ``forward`` returns f = logit(mean_i σ(f_i)),
    and Φ = λσ(f) = λ·mean_i σ(f_i) (Eq. 5) everywhere a single model's f went. Members without a bounded
    output (the ``mlp`` head) are combined as the mean of their f_i."""

    def __init__(self, members: Sequence[nn.Module]):
        super().__init__()
        if len(members) < 2:
            raise ValueError("an ensemble needs at least 2 members (1: use the member itself)")
        self.members = nn.ModuleList(members)
        self.bounded_scores = bool(getattr(members[0], "bounded_scores", False))
        self.image_size = members[0].image_size

    def member_scores(self, images: torch.Tensor) -> torch.Tensor:
        """(members, B): each member's f_i."""
        return torch.stack([m(images) for m in self.members])

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        f = self.member_scores(images)
        if not self.bounded_scores:
            return f.mean(0)
        p = torch.sigmoid(f).mean(0).clamp(1e-7, 1 - 1e-7)     # mean_i σ(f_i), away from 0 and 1 in float32
        return torch.log(p) - torch.log1p(-p)                   # logit: σ(forward) is the members' mean


class Standardized(nn.Module):
    """Ours, beyond the paper (``potential.standardize``): r_ψ's score standardised by the statistics of the
    images the run has seen, f' = (f − μ) / s, so that Φ = λσ(f') keeps f's order but does not saturate as
    f grows over the rounds (Φ within 0.01 of 0 or λ on most of a trajectory shapes nothing there). μ and s
    are buffers, set after each round's training from the trainer's reservoir (``calibrate``), and travel
    with the weights to the learner. Training sees the inner model's f; only Φ (and its ranks: none) change."""

    def __init__(self, inner: nn.Module):
        super().__init__()
        self.inner = inner
        self.register_buffer("mu", torch.zeros(()))
        self.register_buffer("sd", torch.ones(()))
        self.bounded_scores = getattr(inner, "bounded_scores", False)
        self.image_size = inner.image_size

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return (self.inner(images) - self.mu) / self.sd


@torch.no_grad()
def calibrate(model: nn.Module, images: np.ndarray, batch: int = 256) -> dict[str, float]:
    """Set a ``Standardized`` r_ψ's μ and s from its inner scores on ``images`` (uint8, N×H×W×3); nothing for
    another model. The statistics set, or {}."""
    if not isinstance(model, Standardized) or len(images) < 2:
        return {}
    device = model.mu.device
    was_training = model.training
    model.eval()
    f = torch.cat([model.inner(torch.from_numpy(np.ascontiguousarray(images[k:k + batch])).to(device))
                   for k in range(0, len(images), batch)])
    model.train(was_training)
    model.mu.fill_(float(f.mean()))
    model.sd.fill_(max(float(f.std()), 1e-3))
    return {"potential/standardize_mu": float(model.mu), "potential/standardize_sd": float(model.sd)}


def members_of(model: nn.Module) -> list[nn.Module]:
    """The models trained one by one: an ensemble's members, else the model itself."""
    if isinstance(model, Standardized):
        return members_of(model.inner)
    return list(model.members) if isinstance(model, PreferenceEnsemble) else [model]


def build_preference_model(image_size: int, kernels: Sequence[int], channels: Sequence[int],
                           strides: Sequence[int], model: str = "cnn", head: str = "reference",
                           ensemble: int = 1, standardize: bool = False) -> nn.Module:
    """r_ψ as Table 2 specifies: the CNN (Meta-World) or ResNet-18 (Franka Kitchen); with ``ensemble`` > 1
    that many independently initialised members (``PreferenceEnsemble``); ``standardize``: wrapped in
    ``Standardized`` (ours)."""
    def one() -> nn.Module:
        if model == "resnet18":
            return PreferenceResNet18(image_size)
        if model == "cnn":
            return PreferenceCNN(image_size, kernels, channels, strides, head)
        raise ValueError(f"unknown preference model {model!r}; known: cnn, resnet18")

    if ensemble < 1:
        raise ValueError(f"ensemble must be >= 1, got {ensemble}")
    net = one() if ensemble == 1 else PreferenceEnsemble([one() for _ in range(ensemble)])
    return Standardized(net) if standardize else net


REGIMENS = ("reference", "fixed")


def shift_images(images: np.ndarray, pad: int, rng: np.random.Generator) -> np.ndarray:
    """Random shifts (DrQ's augmentation): each uint8 image (B, H, W, 3) padded by ``pad`` pixels with its
    edge and cropped back to H × W at a random offset in [0, 2·pad]², independently per image."""
    if pad <= 0:
        return images
    b, h, w, _ = images.shape
    padded = np.pad(images, ((0, 0), (pad, pad), (pad, pad), (0, 0)), mode="edge")
    dy, dx = rng.integers(0, 2 * pad + 1, size=(2, b))
    out = np.empty_like(images)
    for k in range(b):
        out[k] = padded[k, dy[k]:dy[k] + h, dx[k]:dx[k] + w]
    return out


def fit_preferences(model: nn.Module, optimizer: torch.optim.Optimizer, images0: np.ndarray, images1: np.ndarray,
                    labels: np.ndarray, *, regimen: str, batch_size: int, updates: int, max_epochs: int,
                    stop_accuracy: float, loss: str, rng: np.random.Generator, device: str | torch.device = "cpu",
                    shift: int = 0, loss_on: str = "sigmoid") -> dict[str, float]:
    """Train r_ψ on the preference set 𝓓 = (σ⁰, σ¹, y) once (one label round), with Eq. 3 or 4; −1 labels
    are left out. Every member of an ensemble draws its own minibatches; their losses are summed into one
    step of one optimizer (RL-VLM-F ``train_reward``).

    ``reference`` (RL-VLM-F / PEBBLE ``learn_reward``): up to ``max_epochs`` passes over the whole of 𝓓, each
    a fresh permutation per member cut into minibatches of ``batch_size`` (the last one smaller), stopping
    after a pass whose training accuracy (the members' mean, over the pass's minibatches) exceeds
    ``stop_accuracy``. ``fixed``: ``updates`` minibatches (𝒩_r) drawn uniformly with replacement.
    ``shift`` > 0: each training image randomly shifted by up to that many pixels (ours, off by default).
    ``loss_on``: what Eq. 3/4 compare — ``sigmoid``, σ(f) for a model with the bounded output (our reading of
    Table 2, ``PreferenceCNN``), or ``logit``, f itself (Bradley–Terry on r_ψ as Sec. 3.3 writes it; σ only
    in Φ = λσ(f)).

    Returns the round's figures: ``potential/loss`` and ``potential/train_accuracy`` (over the last pass,
    or every step of ``fixed``), ``potential/epochs`` (passes run) and ``potential/updates_in_round``."""
    if regimen not in REGIMENS:
        raise ValueError(f"unknown regimen {regimen!r}; one of {', '.join(REGIMENS)}")
    if loss_on not in ("sigmoid", "logit"):
        raise ValueError(f"loss_on must be sigmoid or logit, got {loss_on!r}")
    valid = np.flatnonzero(np.asarray(labels) >= 0)
    if len(valid) == 0:
        return {}
    members = members_of(model)
    loss_fn = LOSSES[loss]

    def step(batches: list[np.ndarray]) -> tuple[float, list[float]]:
        total, accs = 0.0, []
        for member, idx in zip(members, batches):
            x0, x1 = images0[idx], images1[idx]
            if shift:
                x0, x1 = shift_images(x0, shift, rng), shift_images(x1, shift, rng)
            y = torch.from_numpy(np.asarray(labels[idx], np.int64)).to(device)
            s0 = member(torch.from_numpy(np.ascontiguousarray(x0)).to(device))     # r_ψ(σ⁰)
            s1 = member(torch.from_numpy(np.ascontiguousarray(x1)).to(device))     # r_ψ(σ¹)
            if loss_on == "sigmoid":
                s0, s1 = loss_scores(member, s0), loss_scores(member, s1)
            total = total + loss_fn(s0, s1, y)
            accs.append(preference_accuracy(s0.detach(), s1.detach(), y))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        optimizer.step()
        return float(total.detach()) / len(members), accs

    model.train()
    losses: list[float] = []
    accs: list[float] = []
    epochs = steps = 0
    try:
        if regimen == "fixed":
            n = min(batch_size, len(valid))
            for _ in range(updates):
                loss_value, a = step([rng.choice(valid, size=n, replace=len(valid) < batch_size) for _ in members])
                losses.append(loss_value)
                accs += a
                steps += 1
        else:
            for _ in range(max_epochs):
                perms = [rng.permutation(valid) for _ in members]
                losses, accs, weights = [], [], []
                for lo in range(0, len(valid), batch_size):
                    batches = [perm[lo:lo + batch_size] for perm in perms]
                    loss_value, a = step(batches)
                    losses.append(loss_value)
                    accs += a
                    weights += [len(b) for b in batches]
                    steps += 1
                epochs += 1
                # the pass's accuracy: every pair counted once per member
                accuracy = float(np.average(np.nan_to_num(accs, nan=0.0), weights=weights))
                if accuracy > stop_accuracy:
                    break
    finally:
        model.eval()
    out = {"potential/loss": float(np.mean(losses)), "potential/updates_in_round": float(steps),
           "potential/train_accuracy": float(np.nanmean(accs))}
    if regimen == "reference":
        out["potential/epochs"], out["potential/train_accuracy"] = float(epochs), accuracy
    return out


class Potential:
    """Φ(s) = λσ(r_ψ(I(s))) over uint8 images (N, H, W, 3), evaluated in batches without gradients (Eq. 5).

    Terminal states are zeroed by the caller (the replay buffer knows which they are).
    With lam = 1 it is RL-VLM-F's learned reward σ(r_ψ(I(s'))) instead.

    ``images`` may be any uint8 array, a memory-mapped replay slice included. On the CPU each batch
    is a view of it (no copy: the model's one pass converts uint8 NHWC to float). On CUDA the
    images stream through two pinned host buffers and two device buffers of ``chunk`` images:
    while the GPU runs chunk j, the host copies chunk j+1 from ``images`` into pinned memory
    and a copy stream sends it to the device (non_blocking), so the copies overlap the forward
    passes; the model runs channels_last (cuDNN's fast layout for the NHWC images) and Φ comes
    back in one transfer per call. ``chunk`` is smaller than a relabel slice (config
    ``sac.relabel_batch``) so that one slice already overlaps copy and compute.
    """

    def __init__(self, model: nn.Module, lam: float, device: str | torch.device = "cpu", batch: int = 1024,
                 chunk: int = 256):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.lam, self.batch = lam, batch
        self.chunk = min(chunk, batch)
        self._cuda = self.device.type == "cuda"
        if self._cuda:
            self.model.to(memory_format=torch.channels_last)
        self._staging: tuple | None = None  # CUDA: (pinned host buffers, their numpy views, device buffers, stream)

    def __call__(self, images: np.ndarray) -> np.ndarray:
        if len(images) == 0:
            return np.empty(0, np.float32)
        scores = self._scores_cuda(images) if self._cuda else self._scores_cpu(images)
        return potential(scores, self.lam)  # Φ = λσ(r_ψ), Eq. 5

    @torch.inference_mode()
    def _scores_cpu(self, images: np.ndarray) -> np.ndarray:
        out = np.empty(len(images), np.float32)
        for i in range(0, len(images), self.batch):
            x = torch.from_numpy(np.ascontiguousarray(images[i:i + self.batch]))  # a view when contiguous
            out[i:i + len(x)] = self.model(x).float().numpy()
        return out

    def _buffers(self, shape: tuple[int, ...]):
        if self._staging is None or self._staging[0][0].shape[1:] != shape:
            pinned = [torch.empty((self.chunk, *shape), dtype=torch.uint8, pin_memory=True) for _ in range(2)]
            dev = [torch.empty((self.chunk, *shape), dtype=torch.uint8, device=self.device) for _ in range(2)]
            self._staging = (pinned, [p.numpy() for p in pinned], dev, torch.cuda.Stream(self.device))
        return self._staging

    @torch.inference_mode()
    def _scores_cuda(self, images: np.ndarray) -> np.ndarray:
        n, b = len(images), self.chunk
        pinned, pinned_np, dev, copy_stream = self._buffers(tuple(images.shape[1:]))
        compute = torch.cuda.current_stream(self.device)
        out = torch.empty(n, device=self.device)
        copied: list = [None, None]    # event: buffer k's host-to-device copy is done
        computed: list = [None, None]  # event: the forward pass reading device buffer k is done

        def stage(j: int) -> None:     # chunk j: images -> pinned[k] (host) -> dev[k] (copy stream)
            k, lo = j % 2, j * b
            m = min(b, n - lo)
            if copied[k] is not None:
                copied[k].synchronize()   # pinned[k]'s previous chunk has left the host
            np.copyto(pinned_np[k][:m], images[lo:lo + m])
            with torch.cuda.stream(copy_stream):
                if computed[k] is not None:
                    copy_stream.wait_event(computed[k])  # dev[k]'s previous chunk has been read
                dev[k][:m].copy_(pinned[k][:m], non_blocking=True)
                copied[k] = torch.cuda.Event()
                copied[k].record(copy_stream)

        chunks = -(-n // b)
        stage(0)
        for j in range(chunks):
            k, lo = j % 2, j * b
            m = min(b, n - lo)
            compute.wait_event(copied[k])
            out[lo:lo + m] = self.model(dev[k][:m]).float()  # queued: the host goes on to stage j + 1
            computed[k] = torch.cuda.Event()
            computed[k].record(compute)
            if j + 1 < chunks:
                stage(j + 1)
        return out.cpu().numpy()
