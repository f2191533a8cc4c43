"""The fast path of :class:`common.algo.sac.SAC`: the same gradient step with the backward pass written out.

``common/algo/sac.py`` holds the readable reference (``SAC._update_autograd``, plain autograd); this
module holds :class:`ManualUpdate`, which ``SAC(impl="manual")`` (the default) runs instead.  It is
the same maths: every activation and gradient lives in a buffer allocated once per batch size and
every matmul writes with ``out=``, so a step allocates (almost) nothing and runs no autograd graph.
It computes exactly the gradients SAC needs: critic weight gradients in the critic step, only
d/d(action) through the critic in the actor step (the critic is frozen), no input gradient of any
first layer.  The actor's weights do not change before the actor step, so a' ~ pi(.|s') (target)
and a~ ~ pi(.|s) (actor loss) come from one forward pass over the 2B rows cat(s', s).
In the actor step, where only each row's min critic carries a gradient, the CPU path
backpropagates each row through that critic alone (``_action_grad_of_min``: half the work).
``tests/test_sac.py`` checks it against the reference.

On CUDA, :class:`GraphedUpdate` captures the whole step as CUDA graphs (checked against the
reference at start-up, eager fallback); written without a GPU, not yet run on one.

It calls private torch APIs (:data:`PRIVATE_API`): the fused Adam kernel directly
(``_adam_step``) and aten's in-place ReLU backward (``_relu_backward_``).  :func:`probe` checks
them once per device when a SAC is built; where they are missing or do not behave as expected it
logs one warning and SAC falls back to the reference update.
"""

from __future__ import annotations

import functools
import logging
from typing import TYPE_CHECKING

import torch
import torch.nn as nn

from common.algo.sac_nets import _LOG_STD_C, _LOG_STD_K, LazyMetrics, TwinQ, _adam, critic_target, squash_sample

if TYPE_CHECKING:     # SAC builds this module's updates; only its type is named here
    from common.algo.sac import SAC

log = logging.getLogger(__name__)

# Every private torch name this module calls.  Tested on torch 2.13 (the Makefile's pin); pyproject.toml
# bounds torch below the next minor release for them.  probe() checks them at start-up all the same.
PRIVATE_API = ("torch._fused_adam_", "torch._foreach_add_", "torch.ops.aten.threshold_backward.grad_input")


# ------------------------------------------------------------------------------------------ probe
@functools.cache
def probe(device: torch.device) -> str | None:
    """None when the fast path runs on ``device``, else why not (logged once as a warning).

    Checks that every name in :data:`PRIVATE_API` exists, that ``_adam_step``'s direct kernel
    call gives bit for bit what ``Adam.step`` gives, and that ``_relu_backward_`` masks in place.
    Draws no random numbers (the global RNG is left as it was).
    """
    try:
        for name in PRIVATE_API:
            obj = torch
            for part in name.split(".")[1:]:
                obj = getattr(obj, part)
        _probe_kernels(torch.device(device))
    except Exception as e:  # noqa: BLE001 — any failure means: use the reference update
        reason = f"{type(e).__name__}: {e}"
        log.warning("SAC fast path unavailable with torch %s on %s (%s); SAC(impl='manual') uses the "
                    "reference autograd update instead (same maths, slower)", torch.__version__, device, reason)
        return reason
    return None


def _probe_kernels(device: torch.device) -> None:
    """Two tiny Adam steps both ways, and one ReLU backward; raises where a result is wrong."""
    x = torch.linspace(-1.0, 1.0, 6, device=device)
    ref, fast = nn.Parameter(x.clone()), nn.Parameter(x.clone())
    opt_ref, opt_fast, cache = _adam([ref], 1e-2), _adam([fast], 1e-2), {}
    for k in (1.0, -2.0):  # the first step creates Adam's state, the second runs the direct call
        ref.grad, fast.grad = k * x.flip(0), k * x.flip(0)
        opt_ref.step()
        _adam_step(opt_fast, cache)
    if not torch.equal(ref, fast):
        raise RuntimeError("the direct fused Adam step differs from Adam.step")
    out = torch.tensor([-1.0, 0.0, 2.0, 3.0], device=device).relu()
    grad = torch.full_like(out, 5.0)
    res = _relu_backward_(grad, out)
    if res.data_ptr() != grad.data_ptr() or not torch.equal(grad, (out > 0).to(grad.dtype) * 5.0):
        raise RuntimeError("threshold_backward.grad_input is not an in-place ReLU backward")


# ---------------------------------------------------------------------------- kernels and buffers
def _adam_step(opt: torch.optim.Adam, cache: dict) -> None:
    """``opt.step()``, calling the fused kernel directly once the state exists.

    Optimizer.step's python (hooks, grouping by device, state look-ups) costs ~70 us a call on CPU,
    several % of a gradient step here; the kernel and its arguments are exactly Adam's own
    (``torch.optim.adam._fused_adam``).  ``cache`` holds the state lists; clear it when the
    optimiser's state is replaced (load_state_dict).
    """
    lists = cache.get("lists")
    if lists is None:
        group = opt.param_groups[0]
        direct = (len(opt.param_groups) == 1 and group.get("fused") and not group["amsgrad"]
                  and not group["maximize"] and not group.get("decoupled_weight_decay")
                  and not isinstance(group["lr"], torch.Tensor)
                  and all("exp_avg" in opt.state.get(p, {}) for p in group["params"]))
        if not direct:  # the first step creates the state; unusual settings keep the slow path
            opt.step()
            return
        st = [opt.state[p] for p in group["params"]]
        lists = cache["lists"] = (group, group["params"], [s["exp_avg"] for s in st],
                                  [s["exp_avg_sq"] for s in st], [s["step"] for s in st])
    group, params, exp_avgs, exp_avg_sqs, steps = lists
    torch._foreach_add_(steps, 1)
    torch._fused_adam_(params, [p.grad for p in params], exp_avgs, exp_avg_sqs, [], steps,
                       amsgrad=False, lr=group["lr"], beta1=group["betas"][0], beta2=group["betas"][1],
                       weight_decay=group["weight_decay"], eps=group["eps"], maximize=False,
                       grad_scale=None, found_inf=None)


def _relu_backward_(grad: torch.Tensor, out: torch.Tensor) -> torch.Tensor:
    """grad *= (out > 0), in place (out = relu(x), so out > 0 <=> x > 0)."""
    return torch.ops.aten.threshold_backward.grad_input(grad, out, 0.0, grad_input=grad)


class _CriticViews:
    """Views of a TwinQ's parameters used by the manual path, made once (python attribute and
    ParameterList look-ups cost ~1.5 us each).  Views stay valid: every update (Adam, Polyak,
    load_state_dict) writes the parameters in place."""

    def __init__(self, qf: TwinQ):
        self.W, self.b = list(qf.weights), list(qf.biases)
        self.W0 = [self.W[0][i] for i in range(qf.n)]              # (in, H) per critic
        self.b0 = [self.b[0][i] for i in range(qf.n)]              # (1, H) per critic
        self.WT = [w.transpose(1, 2) for w in self.W]              # (n, out, in)
        self.WaT = [self.W[0][i, qf.obs_dim:, :].t() for i in range(qf.n)]  # (H, act_dim): reads the action


class _Workspace:
    """Activation/gradient buffers of the manual update for one batch size."""

    def __init__(self, B: int, obs_dim: int, act_dim: int, hidden: int, layers: int, n: int,
                 device: torch.device, dtype: torch.dtype):
        def e(*shape):
            return torch.empty(*shape, device=device, dtype=dtype)
        self.z = e(B, obs_dim + act_dim)                        # critic input cat(s, a)
        self.ch = [e(n, B, hidden) for _ in range(layers)]      # critic hidden activations
        self.q = e(n, B, 1)
        self.cdh = [e(n, B, hidden) for _ in range(2)]          # critic gradient ping-pong
        self.dq = e(n, B, 1)
        self.ax = e(2 * B, obs_dim)                             # actor input cat(s', s) along rows
        self.ah = [e(2 * B, hidden) for _ in range(layers)]     # actor hidden activations
        self.aout = e(2 * B, 2 * act_dim)                       # actor output (mean, raw log-std)
        self.adh = [e(B, hidden) for _ in range(2)]             # actor gradient ping-pong
        self.dout = e(B, 2 * act_dim)
        self.da = e(B, act_dim)
        self.gather = [e(B, hidden) for _ in range(3)]          # one critic's rows (ManualUpdate._action_grad_of_min)


# ---------------------------------------------------------------------------------- manual update
class ManualUpdate:
    """SAC's gradient step on ``sac``'s networks and optimisers, backward pass written by hand.

    Holds views of the parameters, the gradient buffers (attached as ``.grad``), one
    :class:`_Workspace` and the direct-Adam caches; ``sac`` keeps the networks, optimisers,
    temperature, noise generator and hyperparameters.
    """

    def __init__(self, sac: SAC):
        self.sac, self.actor, self.qf = sac, sac.actor, sac.qf
        actor_linears = [m for m in sac.actor.net if isinstance(m, nn.Linear)]
        self._aW = [m.weight for m in actor_linears]
        self._ab = [m.bias for m in actor_linears]
        self._aWT = [w.t() for w in self._aW]
        self._qv, self._qv_target = _CriticViews(sac.qf), _CriticViews(sac.qf_target)
        # gradient buffers, written in place with out= and attached as .grad
        self._qW_grad = [torch.zeros_like(w) for w in sac.qf.weights]
        self._qb_grad = [torch.zeros_like(b) for b in sac.qf.biases]
        self._aW_grad = [torch.zeros_like(w) for w in self._aW]
        self._ab_grad = [torch.zeros_like(b) for b in self._ab]
        self._workspaces: dict[int, _Workspace] = {}
        self.adam_cache: dict[str, dict] = {"critic": {}, "actor": {}, "alpha": {}}
        # actor step: backpropagate each row through its min critic only (half the work; data-dependent
        # row counts, so not on CUDA, where a host sync per step and CUDA graphs forbid them)
        self.split_min = sac.device.type == "cpu"

    def optimizer_state_replaced(self) -> None:
        """Forget the cached Adam state lists (after the optimisers' load_state_dict)."""
        for cache in self.adam_cache.values():
            cache.clear()

    def _workspace(self, B: int, like: torch.Tensor) -> _Workspace:
        ws = self._workspaces.get(B)
        if ws is None:
            s = self.sac
            ws = _Workspace(B, s.obs_dim, s.act_dim, s.hidden, s.layers, self.qf.n, s.device, like.dtype)
            self._workspaces = {B: ws}  # keep one: a learner uses one batch size
        return ws

    def _actor_forward(self, ws: _Workspace, rows: int, eps: torch.Tensor):
        """Actor MLP on ws.ax[:rows] into ws.ah / ws.aout, then the squashed sample (as Actor.sample).

        The actor's weights do not change before the actor step, so a' ~ pi(.|s') for the target
        and a~ ~ pi(.|s) for the actor loss come from ONE forward pass over cat(s', s).
        """
        x = ws.ax[:rows]
        for b, wT, h in zip(self._ab[:-1], self._aWT[:-1], ws.ah):
            h = h[:rows]
            torch.addmm(b, x, wT, out=h)
            h.relu_()
            x = h
        out = ws.aout[:rows]
        torch.addmm(self._ab[-1], x, self._aWT[-1], out=out)
        A = self.sac.act_dim
        # contiguous halves: transcendental ops on strided views are ~8x slower on CPU
        mean, raw = out[:, :A].contiguous(), out[:, A:].contiguous()
        t = torch.tanh(raw)
        log_std = _LOG_STD_K * t + _LOG_STD_C
        a = self.actor
        action, log_prob, eps, y, std = squash_sample(
            mean, log_std, a.action_scale, a.action_bias, a.log_scale_sum, eps=eps)
        return action, log_prob, (t, eps, y, std)

    def _actor_backward(self, ws: _Workspace, B: int, d_action: torch.Tensor, d_log_prob: torch.Tensor,
                        saved) -> None:
        """Actor weight gradients into their buffers, given dL/da and dL/dlog_prob of rows ws.ax[B:2B].

        With u = mean + std*eps, a = tanh(u)*scale + bias, log_std = K*tanh(raw) + C:
        dlogp/du = 2 tanh(u), dlogp/dlog_std = -1 (per dimension), da/du = scale * (1 - tanh(u)^2).
        """
        t, eps, y, std = saved
        A = self.sac.act_dim
        dlp = d_log_prob.unsqueeze(-1)  # (B, 1)
        du = d_action * self.actor.action_scale * (1.0 - y.square()) + dlp * 2.0 * y
        torch.mul(du * std * eps - dlp, _LOG_STD_K * (1.0 - t.square()), out=ws.dout[:, A:])
        ws.dout[:, :A].copy_(du)
        g = ws.dout
        for k in range(len(self._aW) - 1, -1, -1):
            x = ws.ax[B:2 * B] if k == 0 else ws.ah[k - 1][B:2 * B]
            torch.mm(g.t(), x, out=self._aW_grad[k])
            torch.sum(g, dim=0, out=self._ab_grad[k])
            if k > 0:
                dh = ws.adh[k % 2]
                torch.mm(g, self._aW[k], out=dh)
                g = _relu_backward_(dh, x)

    def _critic_forward(self, ws: _Workspace, qv: _CriticViews, z: torch.Tensor) -> torch.Tensor:
        """Both critics on z = cat(s, a) into ws.ch / ws.q; returns ws.q (n, B, 1)."""
        h0 = ws.ch[0]
        for i, (w0, b0) in enumerate(zip(qv.W0, qv.b0)):  # shared input: one matmul per critic
            torch.addmm(b0, z, w0, out=h0[i])
        h0.relu_()
        for k in range(1, len(qv.W) - 1):
            torch.baddbmm(qv.b[k], ws.ch[k - 1], qv.W[k], out=ws.ch[k])  # both critics at once
            ws.ch[k].relu_()
        torch.baddbmm(qv.b[-1], ws.ch[-1], qv.W[-1], out=ws.q)
        return ws.q

    def _critic_backward(self, ws: _Workspace, z: torch.Tensor, dq: torch.Tensor, weight_grads: bool):
        """Backprop dq (n, B, 1) through the last _critic_forward.

        weight_grads=True: critic weight/bias gradients into their buffers (critic step).
        weight_grads=False: only dL/d(action), returned as ws.da (actor step; critic frozen).
        """
        WT = self._qv.WT
        L = len(WT) - 1
        if weight_grads:
            torch.bmm(ws.ch[L - 1].transpose(1, 2), dq, out=self._qW_grad[L])
            torch.sum(dq, dim=1, keepdim=True, out=self._qb_grad[L])
        g = ws.cdh[L % 2]
        torch.mul(dq, WT[L], out=g)  # (n,B,1) x (n,1,H): the last layer's outer product
        _relu_backward_(g, ws.ch[L - 1])
        for k in range(L - 1, 0, -1):
            if weight_grads:
                torch.bmm(ws.ch[k - 1].transpose(1, 2), g, out=self._qW_grad[k])
                torch.sum(g, dim=1, keepdim=True, out=self._qb_grad[k])
            g2 = ws.cdh[k % 2]
            torch.bmm(g, WT[k], out=g2)
            g = _relu_backward_(g2, ws.ch[k - 1])
        if weight_grads:
            zT = z.t()
            for i in range(self.qf.n):
                torch.mm(zT, g[i], out=self._qW_grad[0][i])
            torch.sum(g, dim=1, keepdim=True, out=self._qb_grad[0])
            return None
        WaT = self._qv.WaT  # only the rows of W_0 that read the action: d/d(action), not d/d(obs)
        torch.mm(g[0], WaT[0], out=ws.da)
        for i in range(1, self.qf.n):
            ws.da.addmm_(g[i], WaT[i])
        return ws.da

    def _action_grad_of_min(self, ws: _Workspace, argmin: torch.Tensor, dq: float) -> torch.Tensor:
        """dL/d(action) for L = dq * sum_b min_i Q_i(s_b, a_b), critic frozen, into ws.da (B, act_dim).

        Row b's gradient flows through critic argmin_b only, so each critic backpropagates just
        its own rows (gathered): half the matmul work of backpropagating a zero-padded dq through
        both (``_critic_backward(weight_grads=False)``, the same numbers).  Row counts depend on
        the data (a host sync), so this runs where that is free: on the CPU.
        """
        qv, L, H = self._qv, len(self._qv.W) - 1, self.sac.hidden
        for i in range(self.qf.n):
            rows = torch.nonzero(argmin == i).view(-1)
            m = rows.numel()
            if m == 0:
                continue
            h, g, g2 = ws.gather[0][:m], ws.gather[1][:m], ws.gather[2][:m]
            torch.index_select(ws.ch[L - 1][i], 0, rows, out=h)
            torch.mul(qv.WT[L][i].expand(m, H), dq, out=g)   # d(dq * q)/dh_{L-1}, before the ReLU mask
            _relu_backward_(g, h)
            for k in range(L - 1, 0, -1):
                torch.mm(g, qv.WT[k][i], out=g2)
                torch.index_select(ws.ch[k - 1][i], 0, rows, out=h)
                g, g2 = _relu_backward_(g2, h), g
            ws.da.index_copy_(0, rows, torch.mm(g, qv.WaT[i]))
        return ws.da

    @torch.no_grad()
    def update(self, obs, action, reward, next_obs, terminated, do_actor: bool) -> LazyMetrics:
        """The step of ``SAC._update_autograd`` with the backward pass written out (module doc)."""
        rows = 2 * obs.shape[0] if do_actor else obs.shape[0]
        return LazyMetrics(*self.step(obs, action, reward, next_obs, terminated, do_actor,
                                      self.sac._noise(rows, obs)))

    @torch.no_grad()
    def step(self, obs, action, reward, next_obs, terminated, do_actor: bool, eps: torch.Tensor):
        """The update with the policy noise given (rows [:B] for s', [B:] for s): (keys, values)."""
        sac = self.sac
        B, O = obs.shape[0], sac.obs_dim
        ws = self._workspace(B, obs)
        alpha = sac.log_alpha.detach().exp()

        # ---- the actor on s' (target) and, if the actor is updated this step, on s (actor loss)
        rows = 2 * B if do_actor else B
        ws.ax[:B].copy_(next_obs)
        if do_actor:
            ws.ax[B:].copy_(obs)
        acts, log_probs, saved = self._actor_forward(ws, rows, eps)

        # ---- critic target (no gradients)
        ws.z[:, :O].copy_(next_obs)
        ws.z[:, O:].copy_(acts[:B])
        next_q = self._critic_forward(ws, self._qv_target, ws.z).amin(dim=0).squeeze(-1)
        y = critic_target(reward, terminated, next_q, log_probs[:B], alpha, sac.gamma)

        # ---- critic step: L = sum_i mean_b (q_ib - y_b)^2, dL/dq_ib = 2 (q_ib - y_b) / B
        ws.z[:, :O].copy_(obs)
        ws.z[:, O:].copy_(action)
        q = self._critic_forward(ws, self._qv, ws.z)
        diff = q.squeeze(-1) - y
        critic_loss = diff.square().sum() / B
        torch.mul(diff.unsqueeze(-1), 2.0 / B, out=ws.dq)
        q1, q2 = q[0].mean(), q[1].mean()  # before q's buffer is reused
        self._critic_backward(ws, ws.z, ws.dq, weight_grads=True)
        for p, g in zip(self._qv.W, self._qW_grad):
            p.grad = g
        for p, g in zip(self._qv.b, self._qb_grad):
            p.grad = g
        _adam_step(sac.critic_optimizer, self.adam_cache["critic"])
        keys = ["critic_loss", "q1", "q2", "target_q", "alpha"]
        vals = [critic_loss, q1, q2, y.mean(), alpha]

        if do_actor:
            # ---- actor step: L = mean_b (alpha * logp_b - min_i Q_i(s_b, a_b)), critic frozen
            pi_action, log_prob = acts[B:], log_probs[B:]
            ws.z[:, O:].copy_(pi_action)  # ws.z[:, :O] still holds obs
            q_pi = self._critic_forward(ws, self._qv, ws.z)  # the critic as just updated
            q_min, argmin = q_pi.min(dim=0, keepdim=True)  # (1, B, 1): gradient goes to the argmin
            actor_loss = (alpha * log_prob - q_min.view(-1)).mean()
            if self.split_min:
                d_action = self._action_grad_of_min(ws, argmin.view(-1), -1.0 / B)
            else:
                ws.dq.zero_().scatter_(0, argmin, -1.0 / B)
                d_action = self._critic_backward(ws, ws.z, ws.dq, weight_grads=False)
            d_log_prob = (alpha / B).expand(B)
            self._actor_backward(ws, B, d_action, d_log_prob, [x[B:] for x in saved])
            for p, g in zip(self._aW + self._ab, self._aW_grad + self._ab_grad):
                p.grad = g
            _adam_step(sac.actor_optimizer, self.adam_cache["actor"])

            # ---- temperature: L = -log_alpha * mean(logp + target_entropy)
            m = (log_prob + sac.target_entropy).mean()
            alpha_loss = -sac.log_alpha.detach() * m
            sac.log_alpha.grad = -m
            _adam_step(sac.alpha_optimizer, self.adam_cache["alpha"])
            keys += ["actor_loss", "alpha_loss", "log_prob"]
            vals += [actor_loss, alpha_loss, log_prob.mean()]
        return keys, vals


# ------------------------------------------------------------------------------------ CUDA graphs
class GraphedUpdate:
    """The manual update on CUDA, captured as CUDA graphs and replayed (``SAC(cuda_graphs=True)``).

    SAC at batch 512 on a GPU is launch-bound (~150 small kernels a step), so the whole step —
    both critic passes, the actor step, the three fused Adam steps and, where due, the Polyak
    update — is captured once per batch size and kind of step ((actor step?, Polyak?), at most
    four graphs) and replayed on static input buffers.  The policy noise is drawn outside the
    graph from ``sac.generator`` into a static buffer, so the noise stream is the eager one.

    Start-up check, on the first update of a batch size: from a snapshot of every parameter,
    optimiser state, counter and the generator, ``checks`` graph steps and ``checks`` reference
    (autograd) steps on that batch must agree (metrics rel 1e-3 / abs 1e-4; parameter changes
    within 5% of their norm); the snapshot is then restored, so the run's numbers do not see the
    check.  A capture error or a mismatch logs one warning and ``update`` returns None: SAC then
    runs the eager fast path.  Not verified on a GPU when written (2026-12-15: no GPU was
    available); ``bench/gpu.sh`` exercises it.
    """

    def __init__(self, sac: SAC, manual: ManualUpdate, checks: int = 4):
        self.sac, self.manual, self.checks = sac, manual, checks
        self.B: int | None = None
        self.graphs: dict[tuple[bool, bool], tuple[torch.cuda.CUDAGraph, list[str], torch.Tensor]] = {}
        self.failed: str | None = None

    def invalidate(self) -> None:
        """Drop the graphs (the optimisers' state tensors were replaced): re-capture on next use."""
        self.graphs, self.B = {}, None

    # -------------------------------------------------------------------------- state snapshot
    def _state_tensors(self) -> list[tuple[torch.Tensor, torch.Tensor | None]]:
        s = self.sac
        out = [(p, p.detach().clone()) for p in
               [*s.actor.parameters(), *s.qf.parameters(), *s.qf_target.parameters(), s.log_alpha]]
        for opt in (s.actor_optimizer, s.critic_optimizer, s.alpha_optimizer):
            for p in opt.param_groups[0]["params"]:
                for v in opt.state.get(p, {}).values():
                    if isinstance(v, torch.Tensor):
                        out.append((v, v.clone()))
        return out

    def _snapshot(self):
        s = self.sac
        return self._state_tensors(), s.updates, s.generator.get_state()

    @torch.no_grad()
    def _restore(self, snap) -> None:
        tensors, updates, gen = snap
        kept = {id(t) for t, _ in tensors}
        for t, v in tensors:
            t.copy_(v)
        s = self.sac
        for opt in (s.actor_optimizer, s.critic_optimizer, s.alpha_optimizer):  # state created since:
            for p in opt.param_groups[0]["params"]:                        # zeros = a fresh Adam state
                for v in opt.state.get(p, {}).values():
                    if isinstance(v, torch.Tensor) and id(v) not in kept:
                        v.zero_()
        s.updates = updates
        s.generator.set_state(gen)

    # ------------------------------------------------------------------------------- capture
    def _kinds(self) -> list[tuple[bool, bool]]:
        s = self.sac
        return sorted({(u % s.actor_update_every == 0, (u + 1) % s.target_update_every == 0)
                       for u in range(s.actor_update_every * s.target_update_every)})

    def _capture(self, B: int, like: torch.Tensor) -> None:
        s = self.sac
        e = functools.partial(torch.empty, device=s.device, dtype=like.dtype)
        self.inputs = [e(B, s.obs_dim), e(B, s.act_dim), e(B), e(B, s.obs_dim), e(B)]
        self.eps = e(2 * B, s.act_dim)
        for t in self.inputs + [self.eps]:
            t.zero_()

        def body(do_actor: bool, do_target: bool):
            rows = 2 * B if do_actor else B
            keys, vals = self.manual.step(*self.inputs, do_actor, self.eps[:rows])
            out = torch.stack([v.reshape(()).float() for v in vals])
            if do_target:
                torch._foreach_lerp_(s._q_target_params, s._q_params, s.tau)
            return keys, out

        side = torch.cuda.Stream(device=s.device)
        side.wait_stream(torch.cuda.current_stream(s.device))
        with torch.cuda.stream(side):  # warm-up: workspace, Adam state, cuBLAS handles
            for kind in self._kinds():
                body(*kind)
        torch.cuda.current_stream(s.device).wait_stream(side)
        graphs = {}
        for kind in self._kinds():
            g = torch.cuda.CUDAGraph()
            with torch.cuda.graph(g):
                keys, out = body(*kind)
            graphs[kind] = (g, keys, out)
        self.graphs, self.B = graphs, B

    def _replay(self, batch, do_actor: bool, do_target: bool) -> LazyMetrics:
        g, keys, out = self.graphs[(do_actor, do_target)]
        for dst, src in zip(self.inputs, batch):
            dst.copy_(src, non_blocking=True)
        rows = 2 * self.B if do_actor else self.B
        torch.randn(rows, self.sac.act_dim, generator=self.sac.generator, out=self.eps[:rows])
        g.replay()
        vals = out.clone()  # the next replay overwrites ``out``
        return LazyMetrics(keys, list(vals.unbind()))

    def _check(self, batch) -> str | None:
        """Graph steps vs reference steps from the same snapshot; None when they agree."""
        s = self.sac
        snap = self._snapshot()
        start = [p.detach().clone() for p in s.actor.parameters()] + [p.detach().clone() for p in s.qf.parameters()]
        runs = []
        for graphed in (True, False):
            self._restore(snap)
            metrics = []
            for _ in range(self.checks):
                do_actor = s.updates % s.actor_update_every == 0
                do_target = (s.updates + 1) % s.target_update_every == 0
                if graphed:
                    m = self._replay(batch, do_actor, do_target)
                else:
                    m = s._update_autograd(*batch, do_actor)
                    if do_target:
                        s.update_target()
                s.updates += 1
                metrics.append(dict(m))
            params = [p.detach().clone() for p in s.actor.parameters()] + [p.detach().clone() for p in s.qf.parameters()]
            runs.append((metrics, params))
        self._restore(snap)
        (mg, pg), (mr, pr) = runs
        for i, (a, b) in enumerate(zip(mg, mr)):
            for k in b:
                if not abs(a[k] - b[k]) <= 1e-4 + 1e-3 * abs(b[k]):
                    return f"step {i + 1}: {k} = {a[k]:.6g} (graph) vs {b[k]:.6g} (reference)"
        for j, (a, b, p0) in enumerate(zip(pg, pr, start)):
            moved = float((b - p0).norm())
            if float((a - b).norm()) > 0.05 * moved + 1e-7:
                return f"parameter {j}: graph and reference moved it differently (|diff| {float((a - b).norm()):.3g}, " \
                       f"|reference move| {moved:.3g})"
        return None

    def update(self, obs, action, reward, next_obs, terminated, do_actor: bool,
               do_target: bool) -> LazyMetrics | None:
        """One graphed step (Polyak included when ``do_target``); None where graphs are unusable."""
        if self.failed is not None:
            return None
        B = obs.shape[0]
        batch = (obs, action, reward, next_obs, terminated)
        if B != self.B:
            snap = self._snapshot()  # the warm-up steps of the capture move the weights: undone below
            try:
                self._capture(B, obs)
                self._restore(snap)
                problem = self._check(batch)
            except Exception as e:  # noqa: BLE001 — any failure means: run eagerly
                problem = f"{type(e).__name__}: {e}"
                self._restore(snap)
            if problem is not None:
                self.failed = problem
                self.graphs, self.B = {}, None
                log.warning("SAC CUDA graphs disabled (%s); using the eager fast path", problem)
                return None
        return self._replay(batch, do_actor, do_target)
