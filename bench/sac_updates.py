"""SAC gradient updates/s, side by side in one process.

    python bench/sac_updates.py [--threads 2] [--batch 512] [--seconds 20] [--rounds 10] [--device cuda]

Contenders, all at obs_dim 39, act_dim 4 (Meta-World), 3x256 ReLU networks, the same batch size
and the same torch thread count, on random transitions in a preallocated buffer:

  ours           common.algo.sac.SAC (impl="manual": batched twin critics, hand-written backward
                 pass into preallocated buffers, fused Adam)
  ours-autograd  common.algo.sac.SAC (impl="autograd": batched twin critics + frozen critic in the
                 actor step, fused Adam, plain autograd)
  plain          a straightforward torch SAC update, written below: two separate nn.Sequential
                 critics, autograd through the critics' weights in the actor step, default Adam,
                 Polyak with a python loop over parameters (CleanRL style)
  ours-masked    (CPU) ours with the actor step's d/d(action) backpropagated through both critics
                 with a zero-padded dq (ours up to 2026-12-14, and ours on CUDA) instead of each
                 row through its min critic only
  ours-eager     (CUDA only) common.algo.sac.SAC without CUDA graphs (``cuda_graphs=False``); on CUDA
                 ``ours`` replays the update as CUDA graphs
  sb3            Stable-Baselines3 SAC ``train(gradient_steps=...)`` at net_arch [256, 256, 256]
                 (its own replay-buffer sampling included), if stable_baselines3 is importable
  ours-reduced   ours with ``matmul_precision="reduced"`` (sac.matmul_precision): the device's fast
                 fp32 matmul, bfloat16 products on AMX / AVX512-BF16 CPUs, TF32 on CUDA; everything
                 else fp32
  sb3-reduced    sb3 with the same matmul setting around its train() (what SB3 would get from it)

The contenders alternate in ``--rounds`` short rounds (interleaved, so that machine noise falls
on all of them alike); each round runs one contender for ``--seconds / --rounds`` seconds.  The
report gives the median updates/s over rounds and the ratios ours / plain and ours / SB3, both
as a ratio of medians and as the median of the per-round ratios.  On CUDA every timed chunk
ends with a device synchronisation.  ``--clock cpu`` (with ``--threads 1``) times by the thread's
CPU time instead of the wall clock: on a shared machine, time the process is descheduled then
counts for no contender.
"""

from __future__ import annotations

import argparse
import copy
import os
import statistics
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from common.algo.sac import SAC  # noqa: E402
from common.algo.sac_nets import check_matmul_precision, matmul_precision  # noqa: E402

OBS_DIM, ACT_DIM, HIDDEN, LAYERS = 39, 4, 256, 3


# ------------------------------------------------------------------------------- plain torch SAC
def _mlp(i: int, o: int) -> nn.Sequential:
    mods: list[nn.Module] = []
    d = i
    for _ in range(LAYERS):
        mods += [nn.Linear(d, HIDDEN), nn.ReLU()]
        d = HIDDEN
    return nn.Sequential(*mods, nn.Linear(d, o))


class PlainActor(nn.Module):
    def __init__(self):
        super().__init__()
        self.net = _mlp(OBS_DIM, 2 * ACT_DIM)

    def forward(self, obs):
        mean, log_std = self.net(obs).chunk(2, dim=-1)
        log_std = -5.0 + 0.5 * (2.0 + 5.0) * (torch.tanh(log_std) + 1.0)
        normal = torch.distributions.Normal(mean, log_std.exp())
        u = normal.rsample()
        a = torch.tanh(u)
        log_prob = (normal.log_prob(u) - torch.log(1.0 - a.pow(2) + 1e-6)).sum(-1)
        return a, log_prob


class PlainSAC:
    """The textbook update with no speed tricks (the baseline the design's target talks about)."""

    def __init__(self, gamma=0.99, tau=0.005, target_update_every=2, lr=3e-4, init_temperature=0.1, device="cpu"):
        self.actor = PlainActor().to(device)
        self.q1, self.q2 = _mlp(OBS_DIM + ACT_DIM, 1).to(device), _mlp(OBS_DIM + ACT_DIM, 1).to(device)
        self.q1_target, self.q2_target = copy.deepcopy(self.q1), copy.deepcopy(self.q2)
        self.q_optimizer = torch.optim.Adam(list(self.q1.parameters()) + list(self.q2.parameters()), lr=lr)
        self.actor_optimizer = torch.optim.Adam(self.actor.parameters(), lr=lr)
        self.log_alpha = torch.tensor(np.log(init_temperature), dtype=torch.float32, device=device,
                                      requires_grad=True)
        self.alpha_optimizer = torch.optim.Adam([self.log_alpha], lr=lr)
        self.gamma, self.tau, self.target_update_every = gamma, tau, target_update_every
        self.target_entropy = -float(ACT_DIM)
        self.updates = 0

    def update(self, obs, action, reward, next_obs, terminated):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            next_action, next_log_prob = self.actor(next_obs)
            x = torch.cat([next_obs, next_action], 1)
            next_q = torch.min(self.q1_target(x), self.q2_target(x)).view(-1) - alpha * next_log_prob
            y = reward + self.gamma * (1.0 - terminated) * next_q
        x = torch.cat([obs, action], 1)
        q_loss = F.mse_loss(self.q1(x).view(-1), y) + F.mse_loss(self.q2(x).view(-1), y)
        self.q_optimizer.zero_grad()
        q_loss.backward()
        self.q_optimizer.step()

        pi, log_prob = self.actor(obs)
        x = torch.cat([obs, pi], 1)
        actor_loss = (alpha * log_prob - torch.min(self.q1(x), self.q2(x)).view(-1)).mean()
        self.actor_optimizer.zero_grad()
        actor_loss.backward()
        self.actor_optimizer.step()

        alpha_loss = -(self.log_alpha * (log_prob.detach() + self.target_entropy)).mean()
        self.alpha_optimizer.zero_grad()
        alpha_loss.backward()
        self.alpha_optimizer.step()

        self.updates += 1
        if self.updates % self.target_update_every == 0:
            with torch.no_grad():
                for net, target in ((self.q1, self.q1_target), (self.q2, self.q2_target)):
                    for p, pt in zip(net.parameters(), target.parameters()):
                        pt.data.copy_(self.tau * p.data + (1.0 - self.tau) * pt.data)


# ---------------------------------------------------------------------------------- contenders
class Buffer:
    """Random transitions, preallocated; sample() draws a batch of indices like a replay buffer."""

    def __init__(self, size: int, seed: int = 0, device: str = "cpu"):
        g = torch.Generator().manual_seed(seed)
        self.size = size
        self.obs = torch.randn(size, OBS_DIM, generator=g)
        self.next_obs = torch.randn(size, OBS_DIM, generator=g)
        self.action = torch.rand(size, ACT_DIM, generator=g) * 2 - 1
        self.reward = torch.randn(size, generator=g)
        self.terminated = (torch.rand(size, generator=g) < 0.01).float()
        self.g = torch.Generator().manual_seed(seed + 1)
        self.device = torch.device(device)
        self.dev = [t.to(self.device) for t in (self.obs, self.action, self.reward, self.next_obs, self.terminated)]

    def sample(self, batch: int):
        idx = torch.randint(0, self.size, (batch,), generator=self.g).to(self.device)
        return tuple(t[idx] for t in self.dev)


def make_torch_contender(agent, buf: Buffer, batch: int):
    def run(n: int) -> None:
        for _ in range(n):
            agent.update(*buf.sample(batch))
    return run


def make_sb3_contender(buf: Buffer, batch: int, device: str = "cpu"):
    """SB3 SAC with the paper's settings, its replay buffer filled from the same random data."""
    import gymnasium as gym
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.logger import configure

    class _Env(gym.Env):
        observation_space = gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32)
        action_space = gym.spaces.Box(-1.0, 1.0, (ACT_DIM,), np.float32)

        def reset(self, *, seed=None, options=None):
            return np.zeros(OBS_DIM, np.float32), {}

        def step(self, action):
            return np.zeros(OBS_DIM, np.float32), 0.0, False, False, {}

    model = SB3SAC("MlpPolicy", _Env(), learning_rate=3e-4, buffer_size=buf.size, learning_starts=0,
                   batch_size=batch, tau=0.005, gamma=0.99, ent_coef="auto_0.1", target_update_interval=2,
                   policy_kwargs=dict(net_arch=[HIDDEN] * LAYERS), device=device, seed=0, verbose=0)
    model.set_logger(configure(None, []))
    rb = model.replay_buffer
    rb.observations[:, 0] = buf.obs.numpy()
    rb.next_observations[:, 0] = buf.next_obs.numpy()
    rb.actions[:, 0] = buf.action.numpy()
    rb.rewards[:, 0] = buf.reward.numpy()
    rb.dones[:, 0] = buf.terminated.numpy()
    rb.full, rb.pos = True, 0

    def run(n: int) -> None:
        model.train(gradient_steps=n, batch_size=batch)
    return run


def with_matmul(run, device: torch.device, precision: str):
    """``run`` with fp32 matmuls at torch's ``precision`` ('bf16', 'tf32') on ``device``."""
    def reduced(n: int) -> None:
        with matmul_precision(device, precision):
            run(n)
    return reduced


# ---------------------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2, help="torch intra-op threads for every contender")
    ap.add_argument("--batch", type=int, default=512)
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per contender, all rounds")
    ap.add_argument("--rounds", type=int, default=10)
    ap.add_argument("--buffer", type=int, default=100_000, help="transitions in the random buffer")
    ap.add_argument("--contenders", default=None,
                    help="comma-separated subset of ours,ours-masked,ours-eager,ours-autograd,plain,sb3,ours-reduced,"
                         "sb3-reduced (default: all but ours-masked and ours-eager on the CPU, all but "
                         "ours-masked on CUDA; the -reduced ones where the device has fast fp32 matmuls)")
    ap.add_argument("--device", default="cpu", help="cpu or cuda (every contender on it)")
    ap.add_argument("--clock", default="wall", choices=["wall", "cpu"],
                    help="wall clock, or this thread's CPU time (only with --threads 1 on the CPU)")
    args = ap.parse_args(argv)
    cuda = torch.device(args.device).type == "cuda"
    if cuda and not torch.cuda.is_available():
        ap.error("--device cuda: torch sees no CUDA device")
    if args.clock == "cpu" and (cuda or args.threads != 1):
        ap.error("--clock cpu measures one CPU thread: use it with --threads 1 on the CPU")
    clock = time.thread_time if args.clock == "cpu" else time.perf_counter
    sync = torch.cuda.synchronize if cuda else (lambda: None)

    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    buf = Buffer(args.buffer, device=args.device)
    low, high = -np.ones(ACT_DIM, np.float32), np.ones(ACT_DIM, np.float32)
    default = "ours,ours-eager,ours-autograd,plain,sb3" if cuda else "ours,ours-autograd,plain,sb3"
    try:
        reduced = check_matmul_precision("reduced", torch.device(args.device))
        default += ",ours-reduced,sb3-reduced"
    except ValueError as e:
        reduced = None
        print(f"-reduced contenders: skipped ({e})")
    wanted = [c.strip() for c in (args.contenders or default).split(",") if c.strip()]
    ours_kw = dict(hidden=HIDDEN, layers=LAYERS, device=args.device)
    runs, agents = {}, {}
    for name in wanted:
        if name.endswith("-reduced") and reduced is None:
            continue                                # said above why
        if name == "ours":
            agents[name] = SAC(OBS_DIM, ACT_DIM, low, high, **ours_kw)
            runs[name] = make_torch_contender(agents[name], buf, args.batch)
        elif name == "ours-masked":
            agents[name] = SAC(OBS_DIM, ACT_DIM, low, high, **ours_kw)
            if agents[name]._manual is not None:
                agents[name]._manual.split_min = False
            runs[name] = make_torch_contender(agents[name], buf, args.batch)
        elif name == "ours-eager":
            runs[name] = make_torch_contender(SAC(OBS_DIM, ACT_DIM, low, high, cuda_graphs=False, **ours_kw),
                                              buf, args.batch)
        elif name == "ours-autograd":
            runs[name] = make_torch_contender(SAC(OBS_DIM, ACT_DIM, low, high, impl="autograd", **ours_kw),
                                              buf, args.batch)
        elif name == "plain":
            runs[name] = make_torch_contender(PlainSAC(device=args.device), buf, args.batch)
        elif name == "ours-reduced":
            agents[name] = SAC(OBS_DIM, ACT_DIM, low, high, matmul_precision="reduced", **ours_kw)
            runs[name] = make_torch_contender(agents[name], buf, args.batch)
        elif name in ("sb3", "sb3-reduced"):
            try:
                import stable_baselines3  # noqa: F401
            except ImportError:
                print(f"{name}: skipped, stable_baselines3 is not importable (pip install stable-baselines3)")
                continue
            runs[name] = make_sb3_contender(buf, args.batch, args.device)
            if name == "sb3-reduced":
                runs[name] = with_matmul(runs[name], torch.device(args.device), reduced)
        else:
            ap.error(f"unknown contender {name!r}")

    where = torch.cuda.get_device_name() if cuda else f"CPU, threads {args.threads}"
    print(f"torch {torch.__version__}, {where}, batch {args.batch}, "
          f"fp32 matmuls ieee (-reduced: {reduced or 'n/a'}), {args.clock} clock, "
          f"obs {OBS_DIM}, act {ACT_DIM}, nets {LAYERS}x{HIDDEN}, {args.rounds} rounds x "
          f"{args.seconds / args.rounds:.1f} s per contender")
    chunk = {}
    for name, run in runs.items():  # warm up, and size a chunk to ~0.2 s so timing overhead is nil
        torch.set_num_threads(args.threads)
        run(5)
        sync()
        t = clock()
        run(5)
        sync()
        per = (clock() - t) / 5
        chunk[name] = max(1, int(0.2 / max(per, 1e-6)))
    if cuda and "ours" in runs:
        g = agents["ours"]._graphed
        print("ours: CUDA graphs " + ("on (start-up check passed)" if g is not None and g.graphs else
                                     "OFF, eager fallback (see the warning above)"))
    rates: dict[str, list[float]] = {name: [] for name in runs}
    per_round = args.seconds / args.rounds
    for r in range(args.rounds):
        order = list(runs) if r % 2 == 0 else list(reversed(list(runs)))
        for name in order:
            torch.set_num_threads(args.threads)  # SB3 or anything else must not change it
            sync()
            n, t0 = 0, clock()
            while True:
                runs[name](chunk[name])
                sync()
                n += chunk[name]
                dt = clock() - t0
                if dt >= per_round:
                    break
            rates[name].append(n / dt)

    print(f"{'contender':<15}{'median upd/s':>13}{'best':>8}   rounds")
    for name, v in rates.items():
        print(f"{name:<15}{statistics.median(v):>13.1f}{max(v):>8.1f}   " + " ".join(f"{x:.1f}" for x in v))
    pairs = [("ours", o) for o in ("plain", "sb3", "ours-masked", "ours-eager", "ours-autograd")]
    pairs += [("ours-reduced", "sb3"), ("ours-reduced", "sb3-reduced"), ("ours-reduced", "ours")]
    for mine, other in pairs:
        if mine in rates and other in rates:
            ratio_of_medians = statistics.median(rates[mine]) / statistics.median(rates[other])
            paired = statistics.median(a / b for a, b in zip(rates[mine], rates[other]))
            print(f"{mine} / {other}: {ratio_of_medians:.2f} (ratio of medians), "
                  f"{paired:.2f} (median of per-round ratios)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
