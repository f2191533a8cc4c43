"""How well r_ψ learns to order progress, offline: the trainer's label rounds replayed on stored exploration.

A live run mixes everything (the policy, SAC, the schedule, the labels). This isolates r_ψ: one
exploration of a task (uniform random actions, the initial exploration a run starts with, optionally
every n-th episode from a noisy scripted expert) is simulated once without rendering, keeping each
step's MuJoCo state and truth. Then label rounds are replayed as the trainer runs them — round k at
env step b_k = initial + k·K, M pairs drawn uniformly from the frames seen so far, labelled by the
oracle (a = 1 unless told), 𝓓 growing — and r_ψ is trained after each round with the regimen under
test (common/algo/preference.py ``fit_preferences``, the trainer's own code). Only the frames a round
samples are rendered (a state is set and drawn), so a 30,000-step schedule costs ~1,000 renders.

After each round r_ψ is scored on held-out expert trajectories (``common.algo.phi_quality``: ρ against
time, its ceiling), and on the round's new pairs before training on them (``new_pairs_accuracy``),
and its saturation is measured (median |f| on the held-out images, the share of them with Φ within
0.01 of 0 or λ, and the share of held-out steps where Φ changes by less than 1e-3; common.algo.phi_quality
``saturation``).

With ``potential.demo_episodes`` set, a share of every round's frames comes from the trainer's demo pool
(ours, docs/fidelity.md), mixed as the live trainer mixes them: a live run without its policy's frames.

    python -m experiments.phi_offline --task button-press --seeds 0 1 2 --set potential.regimen=fixed
    python -m experiments.phi_offline --task window-open --steps 12000 --set potential.augment_shift=4
    python -m experiments.phi_offline --task door-open --seeds 0 --set potential.demo_episodes=16

Prints one line per round and a final table; ``--out`` writes every row as CSV.
"""

from __future__ import annotations

import argparse
import csv
import sys
import time
from dataclasses import dataclass

import numpy as np
import torch

from common.algo.phi_quality import (
    FLAT_STEPS,
    HELDOUT_SEED_OFFSET,
    MEDIAN_ABS_F,
    SATURATED,
    SPEARMAN_APPROACH,
    SPEARMAN_OBJECT,
    TRUTH_AGREEMENT,
    TRUTH_SPEARMAN,
    DemoPool,
    PhiQuality,
    preference_scores,
    truth_agreement,
)
from common.algo.preference import build_preference_model, calibrate, fit_preferences, preference_accuracy
from common.algo.schedule import round_step
from common.config import Config, load_config
from common.labeling.oracle import object_decides, preference, truth_mapping


@dataclass
class Exploration:
    """Per env step of one exploration: the simulator state to draw it from and its truth. The objects'
    positions are not all in the state (Meta-World places them in the model at each reset), so each step
    also keeps the seed of its episode's reset, which the renderer replays before it sets the state."""
    reset_seed: np.ndarray
    qpos: np.ndarray
    qvel: np.ndarray
    mocap_pos: np.ndarray
    mocap_quat: np.ndarray
    truth: np.ndarray        # (n, 2) [obj_to_goal, grip_to_obj]


def explore(task, steps: int, seed: int, expert_every: int = 0, expert_noise: float = 0.3) -> Exploration:
    """``steps`` env steps of uniform random actions (episodes of the task's length); with ``expert_every``
    = n, every n-th episode is the scripted expert's with Gaussian action noise ``expert_noise``."""
    from common.envs import TaskEnv

    rows: dict[str, list] = {"reset_seed": [], "qpos": [], "qvel": [], "mocap_pos": [], "mocap_quat": [], "truth": []}
    rng = np.random.default_rng(seed)
    with TaskEnv(task, image_size=1, seed=seed, render=False) as env:
        data = env._env.data

        def keep(truth: dict) -> None:
            rows["reset_seed"].append(reset_seed)
            for k, v in (("qpos", data.qpos), ("qvel", data.qvel), ("mocap_pos", data.mocap_pos),
                         ("mocap_quat", data.mocap_quat)):
                rows[k].append(np.array(v, np.float64))
            rows["truth"].append([truth["obj_to_goal"], truth["grip_to_obj"]])

        episode, t = 0, 0
        while len(rows["truth"]) < steps:
            reset_seed = seed * 1000 + episode
            obs, _, truth = env.reset(seed=reset_seed)
            expert = expert_every > 0 and episode % expert_every == expert_every - 1
            keep(truth)
            for _ in range(env.spec.episode_steps):
                if len(rows["truth"]) >= steps:
                    break
                if expert:
                    a = env.expert_action(obs) + rng.normal(0, expert_noise, env.act_dim)
                else:
                    a = rng.uniform(-1, 1, env.act_dim)
                step = env.step(np.clip(a, -1, 1).astype(np.float32))
                obs = step.obs
                keep(step.truth)
                t += 1
            episode += 1
    return Exploration(**{k: np.asarray(v) for k, v in rows.items()})


class StateRenderer:
    """Draws a stored simulator state as the actors draw it (TaskEnv's camera, markers hidden)."""

    def __init__(self, task, image_size: int, seed: int):
        from common.envs import TaskEnv

        self.env = TaskEnv(task, image_size=image_size, seed=seed, render=True)
        self.reset_seed: int | None = None
        self.cache: dict[int, np.ndarray] = {}

    def __call__(self, ex: Exploration, idx: np.ndarray) -> np.ndarray:
        import mujoco

        b = self.env._env
        for i in sorted(set(map(int, idx)) - set(self.cache), key=lambda i: (ex.reset_seed[i], i)):
            if ex.reset_seed[i] != self.reset_seed:     # the episode's objects where its reset put them
                self.reset_seed = int(ex.reset_seed[i])
                self.env.reset(seed=self.reset_seed)
            b.data.qpos[:], b.data.qvel[:] = ex.qpos[i], ex.qvel[i]
            b.data.mocap_pos[:], b.data.mocap_quat[:] = ex.mocap_pos[i], ex.mocap_quat[i]
            mujoco.mj_forward(b.model, b.data)
            self.cache[i] = self.env.render()
        return np.stack([self.cache[int(i)] for i in idx])

    def close(self) -> None:
        self.env.close()


POOL = 256      # exploration frames r_ψ is scored on in distribution (against the truth potential)


def mix_demos(demos: DemoPool, p, ex: Exploration, render: StateRenderer, a: np.ndarray, b: np.ndarray,
              rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The pairs (a, b) of exploration frames with the demo pool mixed in as ``DemoPool.mix`` and ``mix_pairs``
    mix it (the same draws of ``rng``, in the same order), rendering only the frames no demo frame replaces."""
    take0, k0 = demos.choose(len(a), p.demo_share, rng)
    take1, k1 = demos.choose(len(b), p.demo_share, rng)
    pairs = demos.choose_pairs(len(a), p.demo_pair_share, rng, p.demo_pair_window) if p.demo_pair_share > 0 else None
    sides = []
    for idx, take, k, side in ((a, take0, k0, 1), (b, take1, k1, 2)):
        drawn = ~take if pairs is None else ~take & ~pairs[0]
        images = np.zeros((len(idx), *demos.images.shape[1:]), demos.images.dtype)
        if drawn.any():
            images[drawn] = render(ex, idx[drawn])
        images, truth = demos.put(images, ex.truth[idx], take, k)
        if pairs is not None:
            images, truth = demos.put(images, truth, pairs[0], pairs[side])
        sides += [images, truth]
    return tuple(sides)


def replay_rounds(cfg: Config, ex: Exploration, render: StateRenderer, heldout: list[PhiQuality], seed: int,
                  log=print) -> list[dict[str, float]]:
    """The trainer's rounds over ``ex`` with ``cfg.potential``'s regimen; one row of figures per round.

    Beside the held-out expert's figures, r_ψ is scored in distribution: on ``POOL`` frames drawn once from
    the whole exploration, its pair agreement with the oracle's rule and its ρ with the truth potential p(s)
    (``explore_agreement``, ``explore_rho``; the live trainer's ``labels/…`` on 𝓘). High there and low on the
    expert says r_ψ learned the labelled frames' order and it does not carry over to states exploration never
    reached; low on both says r_ψ does not learn the order at all."""
    from common.envs import measure_truth_scale

    p = cfg.potential
    scale = p.truth_scale or measure_truth_scale(cfg.task_spec())
    pool = np.sort(np.random.default_rng(seed + 31).choice(len(ex.truth), size=min(POOL, len(ex.truth)),
                                                            replace=False))
    pool_images = render(ex, pool)
    # potential.demo_episodes (ours): the live trainer's fixed pool of noisy expert episodes, seeded as a run
    # with run.seed = seed seeds it
    demos = DemoPool.from_config(cfg.model_copy(update={"run": cfg.run.model_copy(update={"seed": seed})})) \
        if p.demo_episodes else None
    torch.manual_seed(seed)
    model = build_preference_model(cfg.env.image_size, p.kernels, p.channels, p.strides, p.model, p.head, p.ensemble,
                                   p.standardize)
    optimizer = torch.optim.Adam(model.parameters(), lr=p.lr)
    rng = np.random.default_rng(seed + 29)
    pairs = np.random.default_rng(seed + 17)
    initial, k_every, m = cfg.sac.initial_exploration_steps, p.label_every_steps, p.queries_per_round
    tol = cfg.labeler.same_state
    i0s, i1s, ys = [], [], []
    rows = []
    version = 0
    while True:
        at = round_step(version, initial, k_every)
        if at >= min(cfg.run.steps, len(ex.truth)):
            break
        a, b = pairs.integers(0, at, size=(2, m))              # uniform over every frame seen by b_k
        if demos is None:
            im0, im1, t0s, t1s = render(ex, a), render(ex, b), ex.truth[a], ex.truth[b]
        else:   # as the live trainer mixes them (common/cores/potential.py), same draws in the same order
            im0, t0s, im1, t1s = mix_demos(demos, p, ex, render, a, b, rng)
        y = np.array([preference(truth_mapping(u), truth_mapping(v), same_state_tol=tol) for u, v in zip(t0s, t1s)],
                     np.int8)
        row = {"seed": seed, "round": version + 1, "env_step": at, "labels": (version + 1) * m,
               # the share of this round's pairs the object decides (it moved between the two frames)
               "object_decided_share": float(np.mean(object_decides(t0s[:, 0], t1s[:, 0], tol)))}
        keep = y >= 0
        if version > 0 and keep.any():      # on the round's new pairs, before training on them
            s0 = torch.from_numpy(preference_scores(model, im0[keep]))
            s1 = torch.from_numpy(preference_scores(model, im1[keep]))
            row["new_pairs_accuracy"] = preference_accuracy(s0, s1, torch.from_numpy(y[keep].astype(np.int64)))
        i0s.append(im0)
        i1s.append(im1)
        ys.append(y)
        t0 = time.perf_counter()
        stats = fit_preferences(model, optimizer, np.concatenate(i0s), np.concatenate(i1s), np.concatenate(ys),
                                regimen=p.regimen, batch_size=p.batch_size, updates=p.updates_per_round,
                                max_epochs=p.max_epochs, stop_accuracy=p.stop_accuracy, loss=p.loss, rng=rng,
                                shift=p.augment_shift, loss_on=p.loss_on)
        if p.standardize:       # μ, s over frames seen so far (the trainer's reservoir holds them)
            calibrate(model, render(ex, np.random.default_rng(seed + version).integers(0, at, size=256)))
        row["train_s"] = time.perf_counter() - t0
        row.update({k.split("/", 1)[1]: v for k, v in stats.items()})
        heldout_scores = [preference_scores(model, q.images) for q in heldout]
        scored = [q.metrics(sc) for q, sc in zip(heldout, heldout_scores)]
        for name, key in (("rho_approach", SPEARMAN_APPROACH), ("rho_object", SPEARMAN_OBJECT)):
            vals = [met[key] for met in scored if np.isfinite(met[key])]
            row[name] = float(np.mean(vals)) if vals else float("nan")
        inside = truth_agreement(preference_scores(model, pool_images), ex.truth[pool], same_state_tol=tol,
                                 scale=scale, seed=seed)
        row["explore_agreement"] = inside.get(TRUTH_AGREEMENT, float("nan"))
        row["explore_rho"] = inside.get(TRUTH_SPEARMAN, float("nan"))
        for name, key in (("rho", "potential/progress_spearman"), ("heldout_accuracy", "potential/heldout_accuracy"),
                          ("median_abs_f", MEDIAN_ABS_F), ("saturated_share", SATURATED),
                          ("flat_step_share", FLAT_STEPS)):
            row[name] = float(np.nanmean([met[key] for met in scored]))
        row["rho_ceiling"] = float(np.mean([q.ceiling for q in heldout]))
        rows.append(row)
        version += 1
        log(f"seed {seed} round {version:2d} (step {at:6d}, {row['labels']:4d} labels): ρ {row['rho']:+.3f} "
            f"(ceiling {row['rho_ceiling']:.2f}), held-out acc {row['heldout_accuracy']:.3f}, new-pairs acc "
            f"{row.get('new_pairs_accuracy', float('nan')):.3f}, train acc {row.get('train_accuracy', float('nan')):.3f}, "
            f"epochs {row.get('epochs', float('nan')):.0f}, |f| {row['median_abs_f']:.2f}, flat "
            f"{row['flat_step_share']:.2f}; approach ρ {row['rho_approach']:+.2f}, object ρ {row['rho_object']:+.2f}; "
            f"in exploration: agreement {row['explore_agreement']:.3f}, ρ(p) {row['explore_rho']:+.3f}; "
            f"object-decided {row['object_decided_share']:.2f}, {row['train_s']:.1f}s")
    return rows


def heldout_trajectories(cfg: Config, count: int) -> list[PhiQuality]:
    return [PhiQuality.from_expert(cfg.task_spec(), cfg.env.image_size, cfg.run.seed + HELDOUT_SEED_OFFSET + k,
                                   same_state_tol=cfg.labeler.same_state, lam=cfg.potential.lam)
            for k in range(count)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.phi_offline", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="button-press")
    ap.add_argument("--profile", default="cpu")
    ap.add_argument("--steps", type=int, default=30_000, help="the schedule's budget (env steps explored)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--heldout", type=int, default=8, help="held-out expert trajectories")
    ap.add_argument("--expert-every", type=int, default=0, help="every n-th episode a noisy expert's (0: none)")
    ap.add_argument("--set", nargs="*", default=[], help="config overrides, e.g. potential.regimen=fixed")
    ap.add_argument("--out", help="write every round's figures here (CSV)")
    args = ap.parse_args(argv)
    cfg = load_config(args.profile, overrides=[f"env.task={args.task}", f"run.steps={args.steps}", *args.set])
    heldout = heldout_trajectories(cfg, args.heldout)
    rows = []
    for seed in args.seeds:
        t0 = time.perf_counter()
        ex = explore(cfg.task_spec(), args.steps, seed, args.expert_every)
        render = StateRenderer(cfg.task_spec(), cfg.env.image_size, seed)
        try:
            rows += replay_rounds(cfg, ex, render, heldout, seed)
        finally:
            render.close()
        print(f"seed {seed}: {time.perf_counter() - t0:.0f}s, {len(render.cache)} frames rendered", flush=True)
    last = [r for r in rows if r["round"] == max(x["round"] for x in rows)]
    print(f"final round, {args.task}, {' '.join(args.set) or 'defaults'}: ρ per seed "
          + ", ".join(f"{r['rho']:+.3f}" for r in last) + f"; mean {np.mean([r['rho'] for r in last]):+.3f} "
          f"(ceiling {last[0]['rho_ceiling']:.2f})")
    if args.out:
        keys = sorted({k for r in rows for k in r})
        with open(args.out, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=keys)
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
