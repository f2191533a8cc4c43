"""Soft Actor-Critic for continuous actions and state observations.

A single-file, CleanRL-style SAC (Haarnoja et al. 2018, learned temperature) with the paper's
defaults (appendix table "Hyperparameters of SAC"): 3x256 ReLU MLPs, Adam (0.9, 0.999) at 3e-4,
initial temperature 0.1, gamma 0.99, tau 0.005, target update every 2 gradient steps.

Semantics (CleanRL / Stable-Baselines3):

* critic target  y = r + gamma * (1 - terminated) * (min_i Q_targ_i(s', a') - alpha * log pi(a'|s')),
  a' ~ pi(.|s').  Only *termination* cuts the bootstrap: a time-limit truncation is passed as
  terminated = 0 (the caller's job).  ``r`` is whatever the caller passes (the learner passes the
  shaped reward r + gamma*Phi(s') - Phi(s)).  See :func:`critic_target`.
* critic loss    sum_i mean_b (Q_i(s, a) - y)^2                      (CleanRL: qf1_loss + qf2_loss)
* actor loss     mean_b (alpha * log pi(a~|s) - min_i Q_i(s, a~)),    a~ ~ pi(.|s) reparameterised,
  through the critic *after* this step's critic update; the critic is a constant here.
* alpha loss     -mean_b (log_alpha * (log pi(a~|s) + target_entropy)), target_entropy = -act_dim;
  alpha = exp(log_alpha) as it was at the start of the step is used in the target and actor loss.
* Polyak         theta_targ <- tau * theta + (1 - tau) * theta_targ after every
  ``target_update_every``-th gradient step (counted by ``SAC.updates``).

Two implementations of the same step, chosen by ``SAC(impl=...)``:

* ``"autograd"``: the readable reference in this module — plain torch autograd, ~40 lines in
  ``SAC._update_autograd``.
* ``"manual"`` (default): the same maths with the backward pass written out by hand, in
  ``common/sac_fast.py`` (buffers allocated once per batch size, no autograd graph, only the
  gradients SAC needs).  It calls private torch APIs, probed once per device when a SAC is built;
  where the probe fails SAC logs a warning and uses the reference.  ``tests/test_sac.py`` checks
  the two against each other.

On CUDA, ``SAC(cuda_graphs=True)`` (the default) captures the manual step as CUDA graphs
(:class:`common.sac_fast.GraphedUpdate`: SAC at batch 512 on a GPU is launch-bound), checked at
start-up against the reference from a snapshot; where capture or the check fails it warns once and
runs the eager fast path.  Not yet run on a GPU (2026-12-15); ``bench/gpu.sh`` exercises it.

Both use the twin critics as ONE module (:class:`TwinQ`, weights with a leading critic axis of
size 2, one ``baddbmm`` per layer for both Q-nets), fused Adam (one kernel per optimiser; foreach
where fused is unavailable) and one ``torch._foreach_lerp_`` for the Polyak update.

``SAC(matmul_precision="reduced")`` (config ``sac.matmul_precision``) runs the update's fp32 matmuls
at the device's fast precision: bfloat16 products with fp32 sums on a CPU with AMX or AVX512-BF16,
TF32 on CUDA (:func:`matmul_precision`, around ``update`` only); the default ``"ieee"`` is exact fp32.

``update`` never synchronises with the device: it returns a :class:`LazyMetrics`, a mapping
str -> float whose values stay on the device until first read (one sync for all of them), so a
loop that logs every N steps pays one sync per N updates.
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


class SAC:
    """SAC learner: twin critics (one batched module), tanh-Gaussian actor, learned temperature.

    ``impl="manual"`` (default) runs the hand-written backward pass of ``common/sac_fast.py``,
    ``impl="autograd"`` the reference autograd one below; both compute the same update (up to
    float rounding).  Where the fast path's private torch calls fail their start-up probe
    (:func:`common.sac_fast.probe`, one warning per device), ``impl="manual"`` falls back to the
    reference: ``self.impl`` then reads ``"autograd"``.
    """

    def __init__(self, obs_dim: int, act_dim: int, action_low, action_high, *, hidden: int = 256,
                 layers: int = 3, actor_lr: float = 3e-4, critic_lr: float = 3e-4, alpha_lr: float = 3e-4,
                 init_temperature: float = 0.1, gamma: float = 0.99, tau: float = 0.005,
                 target_update_every: int = 2, actor_update_every: int = 1,
                 target_entropy: float | None = None, device: str | torch.device = "cpu", seed: int = 0,
                 impl: str = "manual", cuda_graphs: bool = True, matmul_precision: str = "ieee"):
        if target_update_every < 1 or actor_update_every < 1:
            raise ValueError("target_update_every and actor_update_every must be >= 1")
        if impl not in ("manual", "autograd"):
            raise ValueError(f"impl must be 'manual' or 'autograd', not {impl!r}")
        if init_temperature <= 0:
            raise ValueError("init_temperature must be > 0")
        self.impl = impl
        self.device = torch.device(device)
        self.matmul_precision = matmul_precision                      # 'ieee' or 'reduced'
        self._fp32_precision = check_matmul_precision(matmul_precision, self.device)  # torch's name
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.hidden, self.layers = int(hidden), int(layers)
        self.gamma, self.tau = float(gamma), float(tau)
        self.target_update_every = int(target_update_every)
        self.actor_update_every = int(actor_update_every)
        self.target_entropy = -float(act_dim) if target_entropy is None else float(target_entropy)

        with torch.random.fork_rng(devices=[]):  # seeded init without touching the global RNG
            torch.manual_seed(seed)
            self.actor = Actor(obs_dim, act_dim, action_low, action_high, hidden, layers)
            self.qf = TwinQ(obs_dim, act_dim, hidden, layers)
        self.actor.to(self.device)
        self.qf.to(self.device)
        self.qf_target = TwinQ(obs_dim, act_dim, hidden, layers).to(self.device)
        self.qf_target.load_state_dict(self.qf.state_dict())
        self.qf_target.requires_grad_(False)
        self.log_alpha = torch.tensor(math.log(init_temperature), device=self.device, requires_grad=True)
        self.generator = torch.Generator(device=self.device)  # the update's own noise stream
        self.generator.manual_seed(seed + 1)

        self.actor_optimizer = _adam(self.actor.parameters(), actor_lr)
        self.critic_optimizer = _adam(self.qf.parameters(), critic_lr)
        self.alpha_optimizer = _adam([self.log_alpha], alpha_lr)
        self._q_params = list(self.qf.parameters())
        self._q_target_params = list(self.qf_target.parameters())
        self.updates = 0
        self._manual = None  # the fast path's state (a common.sac_fast.ManualUpdate), if it runs
        self._graphed = None  # the fast path captured as CUDA graphs (common.sac_fast.GraphedUpdate), on CUDA
        if impl == "manual":
            from common import sac_fast  # it imports this module, so not at the top

            if sac_fast.probe(self.device) is None:
                self._manual = sac_fast.ManualUpdate(self)
                if cuda_graphs and self.device.type == "cuda":
                    self._graphed = sac_fast.GraphedUpdate(self, self._manual)
            else:
                self.impl = "autograd"

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    # ---------------------------------------------------------------------------------- update
    def update(self, obs: torch.Tensor, action: torch.Tensor, reward: torch.Tensor,
               next_obs: torch.Tensor, terminated: torch.Tensor) -> LazyMetrics:
        """One SAC gradient step on a batch (float32 tensors on ``self.device``; reward and
        terminated (B,), terminated may also be bool).

        Returns a :class:`LazyMetrics` with critic_loss, q1, q2 (batch means of Q_i(s, a)),
        target_q (mean y), alpha (used in this step) and, on steps that update the actor,
        actor_loss, alpha_loss and log_prob (batch mean).  Nothing syncs unless it is read.
        """
        if terminated.dtype != reward.dtype:  # a bool/uint8 done flag from a replay buffer
            terminated = terminated.to(reward.dtype)
        if self._fp32_precision == "ieee":           # the default: no setting to change per update
            return self._update(obs, action, reward, next_obs, terminated)
        with matmul_precision(self.device, self._fp32_precision):
            return self._update(obs, action, reward, next_obs, terminated)

    def _update(self, obs, action, reward, next_obs, terminated) -> LazyMetrics:
        do_actor = self.updates % self.actor_update_every == 0
        if self._graphed is not None:
            do_target = (self.updates + 1) % self.target_update_every == 0
            metrics = self._graphed.update(obs, action, reward, next_obs, terminated, do_actor, do_target)
            if metrics is not None:  # Polyak included
                self.updates += 1
                return metrics
            self._graphed = None  # capture or its start-up check failed (warned): eager from now on
        if self._manual is not None:
            metrics = self._manual.update(obs, action, reward, next_obs, terminated, do_actor)
        else:
            metrics = self._update_autograd(obs, action, reward, next_obs, terminated, do_actor)
        self.updates += 1
        if self.updates % self.target_update_every == 0:
            self.update_target()
        return metrics

    @torch.no_grad()
    def update_target(self) -> None:
        """theta_targ <- tau * theta + (1 - tau) * theta_targ (one foreach op)."""
        torch._foreach_lerp_(self._q_target_params, self._q_params, self.tau)

    def _noise(self, rows: int, like: torch.Tensor) -> torch.Tensor:
        """The step's policy noise: rows [:B] for a' ~ pi(.|s'), rows [B:] (if any) for a~ ~ pi(.|s)."""
        return torch.randn((rows, self.act_dim), generator=self.generator, device=like.device, dtype=like.dtype)

    def _update_autograd(self, obs, action, reward, next_obs, terminated, do_actor):
        """Reference implementation: the step in plain autograd (the semantics in the module doc)."""
        B = obs.shape[0]
        eps = self._noise(2 * B if do_actor else B, obs)
        alpha = self.log_alpha.detach().exp()
        with torch.no_grad():
            next_action, next_log_prob, _ = self.actor.sample(next_obs, eps=eps[:B])
            next_q = self.qf_target(next_obs, next_action).min(dim=0).values
            y = critic_target(reward, terminated, next_q, next_log_prob, alpha, self.gamma)
        q = self.qf(obs, action)  # (2, B)
        critic_loss = (q - y).square().mean(dim=1).sum()
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        keys = ["critic_loss", "q1", "q2", "target_q", "alpha"]
        vals = [critic_loss.detach(), q.detach()[0].mean(), q.detach()[1].mean(), y.mean(), alpha]

        if do_actor:
            pi_action, log_prob, _ = self.actor.sample(obs, eps=eps[B:])
            q_pi = self.qf(obs, pi_action, detach_params=True).min(dim=0).values  # critic frozen
            actor_loss = (alpha * log_prob - q_pi).mean()
            self.actor_optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_optimizer.step()

            log_prob = log_prob.detach()
            alpha_loss = -(self.log_alpha * (log_prob + self.target_entropy)).mean()
            self.alpha_optimizer.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_optimizer.step()
            keys += ["actor_loss", "alpha_loss", "log_prob"]
            vals += [actor_loss.detach(), alpha_loss.detach(), log_prob.mean()]
        return LazyMetrics(keys, vals)

    # ------------------------------------------------------------------------------ checkpoints
    def policy_state_dict(self) -> dict[str, torch.Tensor]:
        """What an :class:`Actor` of the same shapes loads (``Actor.load_state_dict``), on CPU."""
        return {k: v.detach().to("cpu", copy=True) for k, v in self.actor.state_dict().items()}

    def state_dict(self) -> dict:
        """Everything needed to continue training bit-for-bit: nets, optimisers, counters, RNG."""
        return {
            "actor": self.actor.state_dict(),
            "qf": self.qf.state_dict(),
            "qf_target": self.qf_target.state_dict(),
            "log_alpha": self.log_alpha.detach().clone(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "alpha_optimizer": self.alpha_optimizer.state_dict(),
            "updates": self.updates,
            "generator": self.generator.get_state(),
        }

    def load_state_dict(self, d: dict) -> None:
        self.actor.load_state_dict(d["actor"])
        self.qf.load_state_dict(d["qf"])
        self.qf_target.load_state_dict(d["qf_target"])
        with torch.no_grad():
            self.log_alpha.copy_(d["log_alpha"])
        self.actor_optimizer.load_state_dict(d["actor_optimizer"])
        self.critic_optimizer.load_state_dict(d["critic_optimizer"])
        self.alpha_optimizer.load_state_dict(d["alpha_optimizer"])
        if self._manual is not None:
            self._manual.optimizer_state_replaced()  # the optimisers' state tensors were replaced
        if self._graphed is not None:
            self._graphed.invalidate()  # graphs hold the old state tensors' addresses: re-capture
        self.updates = int(d["updates"])
        self.generator.set_state(d["generator"])
