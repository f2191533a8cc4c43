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
  ``common/algo/sac_fast.py`` (buffers allocated once per batch size, no autograd graph, only the
  gradients SAC needs).  It calls private torch APIs, probed once per device when a SAC is built;
  where the probe fails SAC logs a warning and uses the reference.  ``tests/test_sac.py`` checks
  the two against each other.

On CUDA, ``SAC(cuda_graphs=True)`` (the default) captures the manual step as CUDA graphs
(:class:`common.algo.sac_fast.GraphedUpdate`: SAC at batch 512 on a GPU is launch-bound), checked at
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

import math

import torch

from common.algo import sac_fast
from common.algo.sac_nets import (
    Actor,
    LazyMetrics,
    TwinQ,
    _adam,
    check_matmul_precision,
    critic_target,
    matmul_precision,
)


class SAC:
    """SAC learner: twin critics (one batched module), tanh-Gaussian actor, learned temperature.

    ``impl="manual"`` (default) runs the hand-written backward pass of ``common/algo/sac_fast.py``,
    ``impl="autograd"`` the reference autograd one below; both compute the same update (up to
    float rounding).  Where the fast path's private torch calls fail their start-up probe
    (:func:`common.algo.sac_fast.probe`, one warning per device), ``impl="manual"`` falls back to the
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
        self._manual = None  # the fast path's state (a common.algo.sac_fast.ManualUpdate), if it runs
        self._graphed = None  # the fast path captured as CUDA graphs (common.algo.sac_fast.GraphedUpdate), on CUDA
        if impl == "manual":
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
