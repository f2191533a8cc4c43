"""SAC's networks and the pieces of its update both implementations share: the twin critics as one
module (:class:`TwinQ`), the tanh-Gaussian actor (:class:`Actor`), the squashed sample, the critic target,
lazy metrics, Adam, and the matmul precision. ``common.algo.sac.SAC`` (the agent, the reference update)
and ``common.algo.sac_fast`` (the hand-written backward pass) both build on this module.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Mapping

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

LOG_STD_MIN = -5.0
LOG_STD_MAX = 2.0
_LOG_STD_K = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)  # log_std = _LOG_STD_K * tanh(raw) + _LOG_STD_C
_LOG_STD_C = LOG_STD_MIN + _LOG_STD_K
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


# --------------------------------------------------------------------------------------- networks
def mlp(in_dim: int, out_dim: int, hidden: int = 256, layers: int = 3) -> nn.Sequential:
    """``layers`` hidden ReLU layers of ``hidden`` units, then a linear output layer."""
    if layers < 1:
        raise ValueError("layers must be >= 1")
    mods: list[nn.Module] = []
    d = in_dim
    for _ in range(layers):
        mods += [nn.Linear(d, hidden), nn.ReLU()]
        d = hidden
    mods.append(nn.Linear(d, out_dim))
    return nn.Sequential(*mods)


class TwinQ(nn.Module):
    """``n`` Q-networks Q_i(s, a) as one module (default n = 2: SAC's twin critics).

    Layer k holds ``weights[k]`` of shape (n, in, out) and ``biases[k]`` of shape (n, 1, out);
    critic i is the MLP  x -> relu(x @ W_0[i] + b_0[i]) -> ... -> h @ W_L[i] + b_L[i]  with
    x = cat(s, a), i.e. exactly ``mlp(obs_dim + act_dim, 1, hidden, layers)`` with
    ``Linear.weight = W[i].T`` (see :meth:`load_from_sequentials`); init is nn.Linear's.
    Each layer of all n critics is one batched matmul.  ``forward`` returns (n, B).
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: int = 256, layers: int = 3, n: int = 2):
        super().__init__()
        if layers < 1:
            raise ValueError("layers must be >= 1")
        self.n, self.obs_dim, self.act_dim = n, obs_dim, act_dim
        dims = [obs_dim + act_dim] + [hidden] * layers + [1]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:]):
            bound = 1.0 / math.sqrt(d_in)  # nn.Linear default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
            self.weights.append(nn.Parameter(torch.empty(n, d_in, d_out).uniform_(-bound, bound)))
            self.biases.append(nn.Parameter(torch.empty(n, 1, d_out).uniform_(-bound, bound)))

    def forward(self, obs: torch.Tensor, action: torch.Tensor, *, detach_params: bool = False) -> torch.Tensor:
        """Q-values of all critics, shape (n, B).

        With ``detach_params`` the weights are used as constants: gradients reach ``obs`` and
        ``action`` only, and no critic weight gradient is ever computed (the actor step).
        """
        ws, bs = list(self.weights), list(self.biases)
        if detach_params:
            ws, bs = [w.detach() for w in ws], [b.detach() for b in bs]
        x = torch.cat([obs, action], dim=-1)
        h = x.unsqueeze(0).expand(self.n, *x.shape)  # the same input for every critic
        for k, (w, b) in enumerate(zip(ws, bs)):
            h = torch.baddbmm(b, h, w)
            if k < len(ws) - 1:
                h = torch.relu(h)
        return h.squeeze(-1)

    @torch.no_grad()
    def load_from_sequentials(self, nets: list[nn.Sequential]) -> None:
        """Copy ``n`` MLPs built by :func:`mlp` into this module (critic i <- nets[i])."""
        for i, net in enumerate(nets):
            linears = [m for m in net if isinstance(m, nn.Linear)]
            for k, lin in enumerate(linears):
                self.weights[k][i].copy_(lin.weight.t())
                self.biases[k][i, 0].copy_(lin.bias)


class Actor(nn.Module):
    """Tanh-squashed diagonal Gaussian policy, rescaled to [action_low, action_high].

    An MLP of ``layers`` hidden ReLU layers of ``hidden`` units outputs (mean, raw log-std) of the
    pre-squash Gaussian; log_std = LOG_STD_MIN + (LOG_STD_MAX - LOG_STD_MIN) * (tanh(raw) + 1) / 2.
    """

    def __init__(self, obs_dim: int, act_dim: int, action_low: np.ndarray, action_high: np.ndarray,
                 hidden: int = 256, layers: int = 3):
        super().__init__()
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.net = mlp(obs_dim, 2 * act_dim, hidden, layers)
        low = torch.as_tensor(np.asarray(action_low, dtype=np.float32)).reshape(act_dim)
        high = torch.as_tensor(np.asarray(action_high, dtype=np.float32)).reshape(act_dim)
        if not bool(torch.all(torch.isfinite(low) & torch.isfinite(high) & (high > low))):
            raise ValueError("action bounds must be finite with high > low")
        self.register_buffer("action_scale", (high - low) / 2.0)
        self.register_buffer("action_bias", (high + low) / 2.0)
        self.register_buffer("log_scale_sum", torch.log((high - low) / 2.0).sum())

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean, log_std) of the pre-tanh Gaussian, each (B, act_dim)."""
        out = self.net(obs)
        A = self.act_dim  # contiguous halves: transcendental ops on strided views are ~8x slower
        mean, raw = out[..., :A].contiguous(), out[..., A:].contiguous()
        return mean, _LOG_STD_K * torch.tanh(raw) + _LOG_STD_C

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None,
               eps: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(action, log_prob, deterministic_action); actions in [low, high], log_prob (B,).

        u = mean + std * eps, a = tanh(u) * scale + bias and
        log pi(a|s) = sum_j [log N(u_j; mean_j, std_j) - log(1 - tanh(u_j)^2) - log scale_j],
        with the squash correction in its exact, stable form
        log(1 - tanh(u)^2) = 2 * (log 2 - u - softplus(-2u)).
        The noise eps ~ N(0, 1) is drawn from ``generator`` unless given.
        """
        mean, log_std = self(obs)
        action, log_prob = squash_sample(mean, log_std, self.action_scale, self.action_bias,
                                         self.log_scale_sum, generator, eps)[:2]
        return action, log_prob, torch.tanh(mean) * self.action_scale + self.action_bias

    @torch.no_grad()
    def act(self, obs: np.ndarray, deterministic: bool, eps: np.ndarray | None = None) -> np.ndarray:
        """Numpy in, numpy out; ``obs`` is one observation (obs_dim,) or a batch (B, obs_dim). ``eps``:
        the noise ε ~ N(0, 1) of a sample, shaped like the actions (drawn from torch's generator if not
        given)."""
        p = next(self.parameters())
        x = torch.as_tensor(np.asarray(obs, dtype=np.float32), device=p.device)
        single = x.dim() == 1
        if single:
            x = x.unsqueeze(0)
        mean, log_std = self(x)
        if deterministic:
            a = torch.tanh(mean) * self.action_scale + self.action_bias
        else:
            e = None if eps is None else torch.as_tensor(np.asarray(eps, np.float32), device=p.device).reshape(mean.shape)
            a = squash_sample(mean, log_std, self.action_scale, self.action_bias, self.log_scale_sum, eps=e)[0]
        a = a.cpu().numpy()
        return a[0] if single else a


def squash_sample(mean: torch.Tensor, log_std: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor,
                  log_scale_sum: torch.Tensor, generator: torch.Generator | None = None,
                  eps: torch.Tensor | None = None):
    """Reparameterised tanh-Gaussian sample: (action, log_prob, eps, y = tanh(u), std)."""
    std = log_std.exp()
    if eps is None:
        eps = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
    u = mean + std * eps
    y = torch.tanh(u)
    log_prob = ((-0.5 * eps.square() - log_std - _HALF_LOG_2PI).sum(-1)
                - (2.0 * (_LOG_2 - u - F.softplus(-2.0 * u))).sum(-1) - log_scale_sum)
    return y * scale + bias, log_prob, eps, y, std


def critic_target(reward: torch.Tensor, terminated: torch.Tensor, next_q: torch.Tensor,
                  next_log_prob: torch.Tensor, alpha: torch.Tensor | float, gamma: float) -> torch.Tensor:
    """y = r + gamma * (1 - terminated) * (next_q - alpha * next_log_prob), next_q = min_i Q_targ_i."""
    return reward + gamma * (1.0 - terminated) * (next_q - alpha * next_log_prob)


# ------------------------------------------------------------------------------------------ metrics
class LazyMetrics(Mapping):
    """Read-only mapping str -> float whose values stay on the device until first read.

    Reading any value turns all of them into python floats with one device sync; ``dict(m)``
    gives a plain dict of floats.
    """

    __slots__ = ("_keys", "_tensors", "_values")

    def __init__(self, keys: list[str], tensors: list[torch.Tensor]):
        self._keys = list(keys)
        self._tensors = tensors
        self._values: dict[str, float] | None = None

    def _resolve(self) -> dict[str, float]:
        if self._values is None:
            vals = (torch.stack([t.detach().reshape(()).float() for t in self._tensors]).tolist()
                    if self._tensors else [])
            self._values = dict(zip(self._keys, vals))
            self._tensors = []
        return self._values

    def __getitem__(self, key: str) -> float:
        return self._resolve()[key]

    def __iter__(self) -> Iterator[str]:
        return iter(self._keys)

    def __len__(self) -> int:
        return len(self._keys)

    def __repr__(self) -> str:
        return f"LazyMetrics({self._resolve()!r})"


# ---------------------------------------------------------------------------------------------- SAC
def _adam(params, lr: float) -> torch.optim.Adam:
    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, betas=(0.9, 0.999), fused=True)
    except (RuntimeError, TypeError, ValueError):  # fused Adam unsupported on this device
        return torch.optim.Adam(params, lr=lr, betas=(0.9, 0.999), foreach=True)


# fp32 matmul precision of the SAC update (the config's sac.matmul_precision):
#   ieee     exact fp32: the default, the reference semantics, bit-comparable with autograd (it leaves
#            torch's process-wide setting as it is: exact unless the program itself changed it);
#   reduced  the device's fast fp32 matmul, torch's own setting torch.backends.<backend>.matmul.fp32_precision:
#            CPU "bf16" (oneDNN multiplies bfloat16 operands, about 8 significant bits, and accumulates
#            in fp32 on AMX / AVX512-BF16 cores), CUDA "tf32" (TensorFloat-32 tensor cores, 10 bits).
# Only matmuls change: inputs and outputs stay fp32 tensors, and elementwise ops, Adam, Polyak and the
# weights stay fp32. It applies inside SAC.update only, so Phi's CNN and the rest of the process keep
# their own setting.
REDUCED = {"cpu": "bf16", "cuda": "tf32"}


def cpu_has_bf16() -> bool:
    """Whether oneDNN multiplies bfloat16 in hardware here (AVX512-BF16 or AMX; torch's own probe)."""
    return bool(torch.backends.mkldnn.is_available() and torch.ops.mkldnn._is_mkldnn_bf16_supported())


def check_matmul_precision(precision: str, device: torch.device) -> str:
    """torch's fp32_precision name for ``precision`` ('ieee' or 'reduced') on ``device``, or a ValueError."""
    if precision == "ieee":
        return "ieee"
    if precision != "reduced":
        raise ValueError(f"matmul_precision must be 'ieee' or 'reduced', not {precision!r}")
    if device.type not in REDUCED:
        raise ValueError(f"matmul_precision 'reduced' has no meaning on {device.type}: use 'ieee'")
    if device.type == "cpu" and not cpu_has_bf16():
        raise ValueError("matmul_precision 'reduced' on the CPU multiplies in bfloat16, which needs AVX512-BF16 "
                         "or AMX, and this CPU has neither: use 'ieee'")
    return REDUCED[device.type]


@contextlib.contextmanager
def matmul_precision(device: torch.device, precision: str):
    """Run fp32 matmuls on ``device`` at ``precision`` inside the block, then restore the setting."""
    backend = torch.backends.cuda.matmul if device.type == "cuda" else torch.backends.mkldnn.matmul
    before = backend.fp32_precision
    if precision == before or (precision == "ieee" and before == "none"):
        yield
        return
    backend.fp32_precision = precision
    try:
        yield
    finally:
        backend.fp32_precision = before
