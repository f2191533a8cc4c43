"""Tests of common/algo/sac.py: networks, squashing, target, Polyak, frozen critic, learning, checkpoints.

Small networks throughout (the maths does not depend on the width); no timing assertions.
"""

from __future__ import annotations

import io
import logging
import math

import numpy as np
import pytest
import torch
import torch.nn as nn

from common.algo import sac_fast, sac_nets
from common.algo.sac import SAC
from common.algo.sac_nets import (
    LOG_STD_MAX,
    LOG_STD_MIN,
    Actor,
    LazyMetrics,
    TwinQ,
    critic_target,
    mlp,
)

IMPLS = ["manual", "autograd"]
OBS, ACT = 5, 3
LOW = np.array([-2.0, 0.0, -1.0], np.float32)  # non-unit, asymmetric bounds: scale and bias matter
HIGH = np.array([1.0, 3.0, 1.0], np.float32)


@pytest.fixture(autouse=True)
def _threads():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def make_sac(impl="manual", seed=0, **kw) -> SAC:
    kw.setdefault("hidden", 32)
    kw.setdefault("layers", 3)
    return SAC(OBS, ACT, LOW, HIGH, impl=impl, seed=seed, **kw)


def batch(B=64, seed=0, terminated_frac=0.3):
    g = torch.Generator().manual_seed(seed)
    low, high = torch.as_tensor(LOW), torch.as_tensor(HIGH)
    return (torch.randn(B, OBS, generator=g),
            low + (high - low) * torch.rand(B, ACT, generator=g),
            torch.randn(B, generator=g),
            torch.randn(B, OBS, generator=g),
            (torch.rand(B, generator=g) < terminated_frac).float())


def snapshot(params):
    return [p.detach().clone() for p in params]


# ------------------------------------------------------------------------------------- networks
def test_twin_critic_matches_two_separate_mlps():
    torch.manual_seed(0)
    nets = [mlp(OBS + ACT, 1, hidden=16, layers=3) for _ in range(2)]
    twin = TwinQ(OBS, ACT, hidden=16, layers=3)
    twin.load_from_sequentials(nets)
    obs, act = torch.randn(50, OBS), torch.randn(50, ACT)
    q = twin(obs, act)
    assert q.shape == (2, 50)
    for i, net in enumerate(nets):
        expected = net(torch.cat([obs, act], 1)).squeeze(-1)
        torch.testing.assert_close(q[i], expected, rtol=1e-5, atol=1e-6)
    # the two critics really are different functions (the test is not vacuous)
    assert (q[0] - q[1]).abs().max() > 1e-3
    # the frozen forward gives the same values
    torch.testing.assert_close(twin(obs, act, detach_params=True), q)


def test_frozen_critic_forward_gives_action_gradient_only():
    twin = TwinQ(OBS, ACT, hidden=16, layers=2)
    obs, act = torch.randn(8, OBS), torch.randn(8, ACT, requires_grad=True)
    twin(obs, act, detach_params=True).min(0).values.sum().backward()
    assert act.grad is not None and act.grad.abs().sum() > 0
    assert all(p.grad is None for p in twin.parameters())


# --------------------------------------------------------------------------------------- actor
def _actor_with_constant_output(mean: np.ndarray, log_std: np.ndarray) -> Actor:
    """An actor whose output layer ignores the observation: (mean, log_std) for every obs."""
    actor = Actor(OBS, ACT, LOW, HIGH, hidden=16, layers=2)
    last = [m for m in actor.net if isinstance(m, nn.Linear)][-1]
    k = 0.5 * (LOG_STD_MAX - LOG_STD_MIN)
    raw = np.arctanh((log_std - (LOG_STD_MIN + k)) / k)
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.as_tensor(np.concatenate([mean, raw]), dtype=torch.float32))
    return actor


def test_actions_within_bounds():
    actor = Actor(OBS, ACT, LOW, HIGH, hidden=16, layers=2)
    with torch.no_grad():  # large outputs: push the squash into saturation on both sides
        for m in actor.net:
            if isinstance(m, nn.Linear):
                m.weight.mul_(30.0)
    obs = torch.randn(2000, OBS) * 10
    with torch.no_grad():
        a, logp, det = actor.sample(obs)
    low, high = torch.as_tensor(LOW), torch.as_tensor(HIGH)
    for x in (a, det):
        assert bool(((x >= low) & (x <= high)).all())
    assert logp.shape == (2000,)
    # both ends are reached (saturation), so the bound check above is meaningful
    assert bool((a.min(0).values < low + 0.05).all()) and bool((a.max(0).values > high - 0.05).all())
    batch_np = actor.act(obs.numpy(), deterministic=False)
    assert batch_np.shape == (2000, ACT) and batch_np.dtype == np.float32
    assert ((batch_np >= LOW) & (batch_np <= HIGH)).all()


def test_deterministic_act_is_repeatable_and_shaped():
    actor = Actor(OBS, ACT, LOW, HIGH, hidden=16, layers=2)
    obs = np.random.default_rng(0).normal(size=(4, OBS)).astype(np.float32)
    a1, a2 = actor.act(obs, deterministic=True), actor.act(obs, deterministic=True)
    np.testing.assert_array_equal(a1, a2)
    single = actor.act(obs[0], deterministic=True)
    assert single.shape == (ACT,)
    np.testing.assert_allclose(single, a1[0], rtol=1e-6, atol=1e-6)
    # deterministic = squashed mean
    mean, _ = actor(torch.as_tensor(obs))
    expected = np.tanh(mean.detach().numpy()) * (HIGH - LOW) / 2 + (HIGH + LOW) / 2
    np.testing.assert_allclose(a1, expected, rtol=1e-5, atol=1e-6)
    # stochastic actions differ from call to call
    assert not np.array_equal(actor.act(obs, deterministic=False), actor.act(obs, deterministic=False))


def test_log_prob_matches_hand_computed_tanh_correction():
    mean = np.array([0.3, -0.8, 1.1])
    log_std = np.log(np.array([0.5, 0.2, 0.9]))
    actor = _actor_with_constant_output(mean, log_std)
    with torch.no_grad():
        a, logp, det = actor.sample(torch.randn(256, OBS), torch.Generator().manual_seed(1))
    a, logp = a.double().numpy(), logp.double().numpy()
    scale, bias = (HIGH - LOW) / 2.0, (HIGH + LOW) / 2.0
    y = (a - bias) / scale
    keep = np.all(np.abs(y) < 0.999, axis=1)  # atanh is ill-conditioned at the edges
    assert keep.mean() > 0.9
    u = np.arctanh(y[keep])
    std = np.exp(log_std)
    gauss = -0.5 * ((u - mean) / std) ** 2 - log_std - 0.5 * math.log(2 * math.pi)
    correction = np.log(scale * (1.0 - np.tanh(u) ** 2))  # d a / d u = scale * (1 - tanh(u)^2)
    expected = (gauss - correction).sum(1)
    np.testing.assert_allclose(logp[keep], expected, rtol=1e-3, atol=2e-3)
    # and against torch.distributions' own tanh + affine transform, on the same actions
    dist = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(torch.tensor(mean), torch.tensor(np.exp(log_std))),
        [torch.distributions.TanhTransform(), torch.distributions.AffineTransform(
            torch.tensor(bias, dtype=torch.float64), torch.tensor(scale, dtype=torch.float64))])
    ref = dist.log_prob(torch.tensor(a[keep])).sum(-1).numpy()
    np.testing.assert_allclose(logp[keep], ref, rtol=1e-3, atol=2e-3)
    np.testing.assert_allclose(det[0].numpy(), np.tanh(mean) * scale + bias, rtol=1e-5)


# ------------------------------------------------------------------------------- critic target
def test_critic_target_terminated_is_reward_exactly():
    r = torch.tensor([0.25, -1.5, 3.0, 7.125])
    next_q = torch.tensor([10.0, -4.0, 2.5, 100.0])
    next_logp = torch.tensor([0.3, -2.0, 1.0, 5.0])
    y = critic_target(r, torch.ones(4), next_q, next_logp, alpha=0.2, gamma=0.99)
    assert torch.equal(y, r)
    y0 = critic_target(r, torch.zeros(4), next_q, next_logp, alpha=0.2, gamma=0.99)
    torch.testing.assert_close(y0, r + 0.99 * (next_q - 0.2 * next_logp))
    mixed = critic_target(r, torch.tensor([1.0, 0.0, 1.0, 0.0]), next_q, next_logp, 0.2, 0.99)
    torch.testing.assert_close(mixed, torch.where(torch.tensor([True, False, True, False]), r, y0))


@pytest.mark.parametrize("impl", IMPLS)
def test_update_bootstraps_only_through_non_terminated(impl):
    sac = make_sac(impl)
    obs, act, r, nobs, _ = batch()
    m = sac.update(obs, act, r, nobs, torch.ones_like(r))
    assert m["target_q"] == pytest.approx(float(r.mean()), abs=1e-6)
    m = sac.update(obs, act, r, nobs, torch.zeros_like(r))
    assert abs(m["target_q"] - float(r.mean())) > 1e-4  # bootstrapped now
    m = sac.update(obs, act, r, nobs, torch.ones_like(r, dtype=torch.bool))  # a bool done flag works too
    assert m["target_q"] == pytest.approx(float(r.mean()), abs=1e-6)


# ---------------------------------------------------------------------------------------- Polyak
@pytest.mark.parametrize("impl", IMPLS)
def test_polyak_every_target_update_every_steps(impl):
    tau = 0.1
    sac = make_sac(impl, tau=tau, target_update_every=2)
    # make online != target so the blend is visible
    with torch.no_grad():
        for p in sac.qf_target.parameters():
            p.add_(0.5)
    old = snapshot(sac.qf_target.parameters())
    sac.update(*batch(seed=1))
    assert sac.updates == 1
    for t, o in zip(sac.qf_target.parameters(), old):
        assert torch.equal(t, o)  # step 1: no target update
    sac.update(*batch(seed=2))
    assert sac.updates == 2
    for t, o, p in zip(sac.qf_target.parameters(), old, sac.qf.parameters()):
        torch.testing.assert_close(t, tau * p + (1 - tau) * o, rtol=0, atol=1e-6)
    after2 = snapshot(sac.qf_target.parameters())
    sac.update(*batch(seed=3))
    for t, o in zip(sac.qf_target.parameters(), after2):
        assert torch.equal(t, o)  # step 3: none again


# --------------------------------------------------------------------------------- frozen critic
@pytest.mark.parametrize("impl", IMPLS)
def test_actor_step_leaves_critic_weights_and_grads_unchanged(impl, monkeypatch):
    sac = make_sac(impl, target_update_every=1000)
    sac.update(*batch(seed=0))
    critic_params = list(sac.qf.parameters())
    after_critic = {}
    fused_adam = torch._fused_adam_

    def adam_and_snapshot(params, *a, **k):  # both impls step Adam through this kernel
        out = fused_adam(params, *a, **k)
        if params[0] is critic_params[0]:  # the critic's step has just been applied
            after_critic["params"] = snapshot(critic_params)
            after_critic["grads"] = [p.grad.detach().clone() for p in critic_params]
        return out

    monkeypatch.setattr(torch, "_fused_adam_", adam_and_snapshot)
    actor_before = snapshot(sac.actor.parameters())
    m = sac.update(*batch(seed=1))
    assert "params" in after_critic
    assert "actor_loss" in m  # the actor step did run ...
    assert any(not torch.equal(a, b) for a, b in zip(sac.actor.parameters(), actor_before))  # ... and moved
    for p, s, g in zip(critic_params, after_critic["params"], after_critic["grads"]):
        assert torch.equal(p.detach(), s)
        assert p.grad is not None and torch.equal(p.grad, g)
    assert any(g.abs().sum() > 0 for g in after_critic["grads"])


# ------------------------------------------------------------------------- manual == autograd
def test_manual_backward_matches_autograd():
    a, b = make_sac("manual", seed=3), make_sac("autograd", seed=3)
    data = batch(seed=5)
    ma, mb = dict(a.update(*data)), dict(b.update(*data))
    assert ma.keys() == mb.keys()
    for k in ma:
        assert ma[k] == pytest.approx(mb[k], rel=1e-5, abs=1e-6), k
    for net_a, net_b in ((a.actor, b.actor), (a.qf, b.qf)):
        for (name, pa), pb in zip(net_a.named_parameters(), net_b.parameters()):
            assert pa.grad is not None and pb.grad is not None, name
            torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-4, atol=1e-7, msg=name)
    torch.testing.assert_close(a.log_alpha.grad, b.log_alpha.grad)
    # and a few more steps stay together
    for s in range(3):
        ma, mb = dict(a.update(*batch(seed=10 + s))), dict(b.update(*batch(seed=10 + s)))
        for k in ma:
            assert ma[k] == pytest.approx(mb[k], rel=1e-3, abs=1e-4), k


@pytest.mark.parametrize("impl", IMPLS)
def test_actor_update_every(impl):
    sac = make_sac(impl, actor_update_every=2)
    keys = [set(sac.update(*batch(seed=i))) for i in range(4)]
    assert ["actor_loss" in k for k in keys] == [True, False, True, False]
    assert sac.updates == 4


# -------------------------------------------------------------------------------------- learning
@pytest.mark.slow
@pytest.mark.parametrize("impl", IMPLS)
def test_learns_one_step_bandit(impl):
    assert_learns_one_step_bandit(impl)


def assert_learns_one_step_bandit(impl):
    """reward = -(a - 0.5)^2, every transition terminal, actions from a uniform 'replay buffer'.

    The optimum is a = 0.5.  An untrained policy's deterministic action is tanh(~0) ~ 0, 0.5 away.
    The max-entropy objective pulls the mode towards the squash's centre by O(alpha * std^2),
    ~0.003 here (measured over 3 seeds: |a - 0.5| <= 0.003 after 300 updates), so 0.05 is a
    15x margin and 10x tighter than where training starts.
    """
    sac = SAC(1, 1, np.array([-1.0]), np.array([1.0]), hidden=64, layers=2, actor_lr=1e-3,
              critic_lr=1e-3, impl=impl, seed=0)
    g = torch.Generator().manual_seed(0)
    B = 128
    obs, term = torch.zeros(B, 1), torch.ones(B)
    start = float(sac.actor.act(np.zeros(1, np.float32), deterministic=True)[0])
    assert abs(start - 0.5) > 0.3
    for _ in range(300):
        a = torch.rand(B, 1, generator=g) * 2 - 1
        sac.update(obs, a, -(a[:, 0] - 0.5) ** 2, obs, term)
    final = float(sac.actor.act(np.zeros(1, np.float32), deterministic=True)[0])
    assert abs(final - 0.5) < 0.05
    return sac


# ----------------------------------------------------------------------- fast path and fallback
@pytest.fixture
def fresh_probe():
    """probe() caches its answer per device: start from none and leave none behind."""
    sac_fast.probe.cache_clear()
    yield
    sac_fast.probe.cache_clear()


def test_fast_path_runs_on_this_torch(fresh_probe):
    """The installed torch passes the probe, so the manual-vs-autograd tests compare two paths."""
    assert sac_fast.probe(torch.device("cpu")) is None
    sac = make_sac("manual")
    assert sac.impl == "manual" and isinstance(sac._manual, sac_fast.ManualUpdate)
    assert make_sac("autograd")._manual is None


def _missing_private_api(monkeypatch):  # as on a torch that renamed or dropped a private call
    monkeypatch.setattr(sac_fast, "PRIVATE_API", sac_fast.PRIVATE_API + ("torch._no_such_kernel_",))


def _wrong_relu_backward(monkeypatch):  # as on a torch where the call runs but means something else
    monkeypatch.setattr(sac_fast, "_relu_backward_", lambda grad, out: grad)


@pytest.mark.slow
@pytest.mark.parametrize("break_fast_path", [_missing_private_api, _wrong_relu_backward])
def test_failed_probe_falls_back_to_reference_update(break_fast_path, monkeypatch, caplog, fresh_probe):
    break_fast_path(monkeypatch)
    with caplog.at_level(logging.WARNING, logger=sac_fast.__name__):
        a, b = make_sac("manual", seed=3), make_sac("manual", seed=4)
    assert a.impl == b.impl == "autograd" and a._manual is None and b._manual is None
    warnings = [r for r in caplog.records if r.name == sac_fast.__name__]
    assert len(warnings) == 1 and warnings[0].levelno == logging.WARNING  # once, not per SAC
    assert "reference autograd update" in warnings[0].getMessage()
    ref = make_sac("autograd", seed=3)  # the fallback IS the reference: bit for bit the same steps
    for s in range(3):
        assert dict(a.update(*batch(seed=s))) == dict(ref.update(*batch(seed=s)))
    for pa, pr in zip(list(a.actor.parameters()) + list(a.qf.parameters()),
                      list(ref.actor.parameters()) + list(ref.qf.parameters())):
        assert torch.equal(pa, pr)
    sd = a.state_dict()  # checkpoints work without the fast path's caches
    a.load_state_dict(sd)
    assert assert_learns_one_step_bandit("manual").impl == "autograd"  # and it still trains


# ----------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("impl", IMPLS)
def test_state_dict_round_trip_reproduces_next_update(impl):
    a = make_sac(impl, seed=0)
    for i in range(3):
        a.update(*batch(seed=i))
    buf = io.BytesIO()
    torch.save(a.state_dict(), buf)
    buf.seek(0)
    b = make_sac(impl, seed=123)  # different init and noise stream: everything must come from the dict
    b.load_state_dict(torch.load(buf, weights_only=False))
    assert b.updates == a.updates
    nxt = batch(seed=99)
    ma, mb = dict(a.update(*nxt)), dict(b.update(*nxt))
    assert ma == mb
    for na, nb in ((a.actor, b.actor), (a.qf, b.qf), (a.qf_target, b.qf_target)):
        for pa, pb in zip(na.state_dict().values(), nb.state_dict().values()):
            assert torch.equal(pa, pb)
    assert torch.equal(a.log_alpha, b.log_alpha)


def test_policy_state_dict_loads_into_a_fresh_actor():
    sac = make_sac()
    sac.update(*batch())
    sd = sac.policy_state_dict()
    assert all(isinstance(v, torch.Tensor) and v.device.type == "cpu" for v in sd.values())
    actor = Actor(OBS, ACT, LOW, HIGH, hidden=32, layers=3)
    actor.load_state_dict(sd)
    obs = np.random.default_rng(0).normal(size=(7, OBS)).astype(np.float32)
    np.testing.assert_array_equal(actor.act(obs, True), sac.actor.act(obs, True))
    sd[next(iter(sd))].add_(1.0)  # a copy: editing it leaves the learner alone
    np.testing.assert_array_equal(actor.act(obs, True), sac.actor.act(obs, True))


def test_metrics_are_lazy_floats():
    m = make_sac().update(*batch())
    assert isinstance(m, LazyMetrics)
    d = dict(m)
    assert set(d) >= {"critic_loss", "q1", "q2", "target_q", "alpha", "actor_loss", "alpha_loss", "log_prob"}
    assert all(type(v) is float and math.isfinite(v) for v in d.values())
    assert d["alpha"] == pytest.approx(0.1)


def test_rejects_bad_arguments():
    with pytest.raises(ValueError):
        make_sac(impl="jax")
    with pytest.raises(ValueError):
        make_sac(target_update_every=0)
    with pytest.raises(ValueError):
        Actor(OBS, ACT, HIGH, LOW)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_manual_matches_autograd_on_cuda():
    a, b = make_sac("manual", seed=3, device="cuda"), make_sac("autograd", seed=3, device="cuda")
    data = [x.cuda() for x in batch(seed=5)]
    ma, mb = dict(a.update(*data)), dict(b.update(*data))
    for k in ma:
        assert ma[k] == pytest.approx(mb[k], rel=1e-4, abs=1e-5), k
    for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
        torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-3, atol=1e-6)
    assert a.actor.act(np.zeros(OBS, np.float32), True).shape == (ACT,)


def test_min_critic_split_backward_matches_masked_backward():
    """The actor step's d/d(action) through each row's min critic only (CPU) equals backpropagating
    the zero-padded dq through both critics (the CUDA path), with rows going to both critics."""
    a, b = make_sac("manual", seed=7), make_sac("manual", seed=7)
    assert a._manual.split_min  # on the CPU
    b._manual.split_min = False
    obs = batch(seed=20)[0]
    with torch.no_grad():  # shift critic 2 so that neither critic is the min on every row
        pi = a.actor.sample(obs)[0]
        q = a.qf(obs, pi)
        shift = (q[0] - q[1]).median()
        for sac in (a, b):
            sac.qf.biases[-1][1].add_(shift)
            sac.qf_target.biases[-1][1].add_(shift)
    counts = []
    split = a._manual._action_grad_of_min

    def counting(ws, argmin, dq):
        counts.append(int((argmin == 0).sum()))
        return split(ws, argmin, dq)

    a._manual._action_grad_of_min = counting
    for s in range(3):
        data = batch(seed=20 + s)
        ma, mb = dict(a.update(*data)), dict(b.update(*data))
        assert ma.keys() == mb.keys()
        for k in ma:
            assert ma[k] == pytest.approx(mb[k], rel=1e-5, abs=1e-6), k
        for pa, pb in zip(a.actor.parameters(), b.actor.parameters()):
            torch.testing.assert_close(pa.grad, pb.grad, rtol=1e-4, atol=1e-7)
    assert len(counts) == 3 and all(0 < c < 64 for c in counts), counts  # both critics got rows


def test_graph_snapshot_restore_undoes_updates_bit_for_bit():
    """GraphedUpdate's snapshot/restore (device-agnostic, so testable here): steps taken after a
    snapshot — including the first, which creates Adam's state — are undone exactly, so the
    start-up check and the capture's warm-up leave the run's numbers alone."""
    ref, a = make_sac("manual", seed=2), make_sac("manual", seed=2)
    assert a._graphed is None  # CUDA only
    g = sac_fast.GraphedUpdate(a, a._manual)
    assert g._kinds() == [(True, False), (True, True)]  # actor every step, Polyak every 2nd
    snap = g._snapshot()
    for s in range(3):
        a.update(*batch(seed=40 + s))
    g._restore(snap)
    assert a.updates == 0
    for s in range(3):
        assert dict(a.update(*batch(seed=50 + s))) == dict(ref.update(*batch(seed=50 + s)))
    for pa, pr in zip([*a.actor.parameters(), *a.qf.parameters(), *a.qf_target.parameters()],
                      [*ref.actor.parameters(), *ref.qf.parameters(), *ref.qf_target.parameters()]):
        assert torch.equal(pa, pr)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_graphs_match_eager_fast_path():
    a = make_sac("manual", seed=3, device="cuda")
    b = make_sac("manual", seed=3, device="cuda", cuda_graphs=False)
    assert a._graphed is not None and b._graphed is None
    for s in range(6):
        data = [x.cuda() for x in batch(seed=60 + s)]
        ma, mb = dict(a.update(*data)), dict(b.update(*data))
        assert a._graphed is not None and a._graphed.failed is None  # captured and checked
        for k in mb:
            assert ma[k] == pytest.approx(mb[k], rel=1e-4, abs=1e-5), k
    for pa, pb in zip([*a.actor.parameters(), *a.qf_target.parameters()],
                      [*b.actor.parameters(), *b.qf_target.parameters()]):
        torch.testing.assert_close(pa, pb, rtol=1e-3, atol=1e-5)


def test_graph_start_up_check_accepts_the_same_step_and_rejects_a_wrong_one():
    """GraphedUpdate._check (the CUDA graphs' start-up check) with the replay stood in for by the
    eager fast path (the graph's contents) on the CPU: it agrees with the reference and leaves the
    state as it found it; a step that forgets the Polyak update or the actor's Adam step is caught."""
    sac = make_sac("manual", seed=4, tau=0.5)
    g = sac_fast.GraphedUpdate(sac, sac._manual)
    data = batch(seed=70)

    def eager_replay(b, do_actor, do_target, forget=None):
        rows = 2 * len(b[0]) if do_actor else len(b[0])
        eps = torch.randn(rows, sac.act_dim, generator=sac.generator)
        if forget == "actor":
            saved = [p.detach().clone() for p in sac.actor.parameters()]
        m = LazyMetrics(*sac._manual.step(*b, do_actor, eps))
        if forget == "actor":
            with torch.no_grad():
                for p, s in zip(sac.actor.parameters(), saved):
                    p.copy_(s)
        if do_target and forget != "polyak":
            sac.update_target()
        return m

    before = snapshot([*sac.actor.parameters(), *sac.qf.parameters(), *sac.qf_target.parameters()])
    g._replay = eager_replay
    assert g._check(data) is None
    after = snapshot([*sac.actor.parameters(), *sac.qf.parameters(), *sac.qf_target.parameters()])
    assert all(torch.equal(a, b) for a, b in zip(before, after)) and sac.updates == 0
    for forget in ("actor", "polyak"):  # caught by a metric (target_q of later steps) or a parameter
        g._replay = lambda b, da, dt, forget=forget: eager_replay(b, da, dt, forget=forget)
        problem = g._check(data)
        assert problem is not None and ("step" in problem or "parameter" in problem), forget
    assert all(torch.equal(a, b) for a, b in zip(before, snapshot(
        [*sac.actor.parameters(), *sac.qf.parameters(), *sac.qf_target.parameters()])))


# ------------------------------------------------------------------------ reduced matmul precision
needs_bf16 = pytest.mark.skipif(not sac_nets.cpu_has_bf16(), reason="this CPU has no bfloat16 matmul units")


@needs_bf16
@pytest.mark.parametrize("impl", IMPLS)
def test_reduced_precision_changes_only_the_last_digits_of_an_update(impl):
    """matmul_precision='reduced' runs bf16 products (the weights differ from exact fp32 after a step)
    but stays within bf16's ~3 digits of the exact update, step after step."""
    exact, fast = make_sac(impl, seed=4, hidden=128), make_sac(impl, seed=4, hidden=128, matmul_precision="reduced")
    for s in range(5):
        data = batch(B=256, seed=20 + s)
        me, mf = dict(exact.update(*data)), dict(fast.update(*data))
        for k in me:
            assert mf[k] == pytest.approx(me[k], rel=3e-2, abs=3e-3), (s, k)
    we = torch.cat([p.detach().flatten() for p in exact.qf.parameters()])
    wf = torch.cat([p.detach().flatten() for p in fast.qf.parameters()])
    assert not torch.equal(we, wf)                      # the reduced products did run
    w0 = torch.cat([p.detach().flatten() for p in make_sac(impl, seed=4, hidden=128).qf.parameters()])
    moved = (we - w0).norm()
    # ... and changed a small part of what the steps did (Adam's per-weight normalisation turns a small
    # gradient's rounding into up to a whole lr-sized step, so not a tiny part: 0.13 here)
    assert (wf - we).norm() < 0.25 * moved


@needs_bf16
def test_reduced_precision_manual_still_matches_its_autograd_reference():
    a = make_sac("manual", seed=3, hidden=128, matmul_precision="reduced")
    b = make_sac("autograd", seed=3, hidden=128, matmul_precision="reduced")
    for s in range(3):
        ma, mb = dict(a.update(*batch(B=256, seed=30 + s))), dict(b.update(*batch(B=256, seed=30 + s)))
        for k in ma:
            assert ma[k] == pytest.approx(mb[k], rel=3e-2, abs=3e-3), (s, k)


@needs_bf16
def test_reduced_precision_is_scoped_to_the_update():
    before = torch.backends.mkldnn.matmul.fp32_precision
    sac = make_sac(hidden=128, matmul_precision="reduced")
    sac.update(*batch(B=256))
    assert torch.backends.mkldnn.matmul.fp32_precision == before
    g = torch.Generator().manual_seed(0)
    x, w = torch.randn(256, 256, generator=g), torch.randn(256, 256, generator=g)
    exact = (x.double() @ w.double()).float()
    torch.testing.assert_close(x @ w, exact, rtol=1e-5, atol=1e-4)   # a matmul after it is exact fp32 again
    with sac_nets.matmul_precision(torch.device("cpu"), "bf16"):
        assert not torch.allclose(x @ w, exact, rtol=1e-5, atol=1e-4)  # (and this check can tell)


def test_matmul_precision_refusals(monkeypatch):
    with pytest.raises(ValueError, match="'ieee' or 'reduced'"):
        make_sac(matmul_precision="bf16")
    monkeypatch.setattr(sac_nets, "cpu_has_bf16", lambda: False)
    with pytest.raises(ValueError, match="AVX512-BF16"):
        make_sac(matmul_precision="reduced")
    assert make_sac(matmul_precision="ieee").matmul_precision == "ieee"


def test_launcher_refuses_reduced_precision_where_the_learner_cannot_run_it(monkeypatch):
    from common.config import load_config
    from common.cores.launcher import preflight

    cfg = load_config("smoke", overrides=["sac.matmul_precision=reduced", "run.device=cpu"])
    assert cfg.sac.matmul_precision == "reduced"
    monkeypatch.setattr(sac_nets, "cpu_has_bf16", lambda: False)
    assert any(p.startswith("sac.matmul_precision:") and "AVX512-BF16" in p for p in preflight(cfg))
    monkeypatch.setattr(sac_nets, "cpu_has_bf16", lambda: True)
    assert not any("matmul_precision" in p for p in preflight(cfg))
    with pytest.raises(Exception, match="matmul_precision"):
        load_config("smoke", overrides=["sac.matmul_precision=bf16"])
