"""The service cores without Zenoh: replay-ratio accounting, bounded lag, re-sends, duplicates,
policy cadence, the sync gate and label-round scheduling — each in milliseconds."""

import math
from dataclasses import dataclass, field

import numpy as np
import pytest

from common.algo.sac_nets import cpu_has_bf16
from common.algo.schedule import round_step
from common.config import load_config
from common.cores.actor import ChunkWriter
from common.cores.evaluator import EvalSchedule, eval_steps, next_eval_step
from common.cores.learner import LearnerCore
from common.cores.potential import TrainerCore
from common.protocol.messages import LabelReply, TransitionChunk, decode


@dataclass
class FakeStep:
    obs: np.ndarray
    reward: float = 0.0
    dense_reward: float = 1.0           # within the task's declared range (Meta-World: [0, 10])
    terminated: bool = False
    truncated: bool = False
    success: bool = False
    image: np.ndarray | None = None
    truth: dict = field(default_factory=lambda: {"obj_to_goal": 0.5, "grip_to_obj": 0.2})


class Clock:
    def __init__(self):
        self.t = 0.0

    def __call__(self):
        return self.t


def _cfg(tmp_path, *overrides):
    return load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.name=core", *overrides])


def _writer(cfg, sent, clock=None, image_size=0, obs_dim=18, max_unacked=None):
    a = cfg.actors
    return ChunkWriter(cfg.run.name, "actor-0", "inc", a.chunk_steps, max_unacked or a.max_unacked_chunks,
                       a.resend_after_s, send=sent.append, clock=clock or Clock())


def _chunks(cfg, n_chunks, *, image_size=0, obs_dim=18, episode_steps=10_000, writer=None, sent=None):
    """``n_chunks`` chunks as an actor makes them (through a real ChunkWriter, or ``writer`` sending
    into ``sent``), decoded."""
    sent = [] if sent is None else sent
    w = writer or _writer(cfg, sent)
    img = np.zeros((image_size, image_size, 3), np.uint8) if image_size else None
    w.reset(img, {"obj_to_goal": 1.0, "grip_to_obj": 1.0})
    steps = 0
    while len(sent) < n_chunks:
        steps += 1
        step = FakeStep(np.full(obs_dim, steps % 10, np.float32), image=img,   # a state within the task's bound
                        truncated=steps % episode_steps == 0)
        if w.add(np.zeros(obs_dim, np.float32), np.zeros(4, np.float32), step):
            w.flush(policy_version=0)
        if step.truncated:
            w.reset(img, {"obj_to_goal": 1.0, "grip_to_obj": 1.0})
    return [decode(p, TransitionChunk) for p in sent]


# ----------------------------------------------------------------------------- actor: ChunkWriter
def test_chunks_carry_episodes_and_start_images():
    cfg = _cfg(None)
    chunks = _chunks(cfg, 3, image_size=4, episode_steps=30)
    n = cfg.actors.chunk_steps                                    # 25
    assert [c.seq for c in chunks] == [0, 1, 2] and all(c.steps == n for c in chunks)
    episodes = np.concatenate([c.episode for c in chunks])
    assert (episodes == np.arange(3 * n) // 30).all()            # a new episode after each truncation
    starts = np.concatenate([c.episode_start for c in chunks])
    assert np.flatnonzero(starts).tolist() == [0, 30, 60]
    assert sum(len(c.start_images) for c in chunks) == 3         # one reset image per episode opened
    assert chunks[1].first_unacked == 0                          # nothing acknowledged yet


def test_bounded_lag_blocks_until_credit():
    cfg = _cfg(None)
    sent: list[bytes] = []
    w = _writer(cfg, sent, max_unacked=2)
    step = FakeStep(np.zeros(18, np.float32))
    with pytest.raises(ValueError, match="reset"):
        w.add(step.obs, np.zeros(4, np.float32), step)
    w.reset(None, step.truth)
    for _ in range(2 * cfg.actors.chunk_steps):
        if w.add(step.obs, np.zeros(4, np.float32), step):
            w.flush(0)
    assert len(sent) == 2 and w.blocked
    w.acked(0)                                   # the learner trained on chunk 0
    assert not w.blocked and list(w.outbox) == [1]
    w.acked(-1)                                  # an older Credit arriving late changes nothing
    assert list(w.outbox) == [1]


def test_resend_after_a_lost_ack_is_byte_for_byte():
    cfg = _cfg(None)
    sent: list[bytes] = []
    clock = Clock()
    w = _writer(cfg, sent, clock=clock)
    _chunks(cfg, 2, writer=w, sent=sent)
    assert len(sent) == 2 and w.due_for_resend() == []
    clock.t = cfg.actors.resend_after_s + 0.1          # no Credit came: both are stale
    w.acked(0)                                         # ... but chunk 0's arrives now
    assert w.resend_overdue() == [1] and sent[2] == sent[1] and w.resent == 1
    assert w.due_for_resend() == []                    # re-sent just now: not due again yet
    clock.t += cfg.actors.resend_after_s + 0.1
    assert w.resend_overdue() == [1]


# ----------------------------------------------------------------------------- learner core
def test_replay_ratio_is_updates_per_step_after_initial_exploration(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense",             # 0.5 updates per env step after 400 steps
               "eval.every_steps=1000")                  # (no evaluation step to stop at on the way)
    core = LearnerCore(cfg, "test")
    for c in _chunks(cfg, 24):                            # 600 env steps
        assert core.ingest(c) is None
    assert core.env_steps == 600
    assert core.updates_owed == pytest.approx((600 - 400) * 0.5)
    updates = 0
    while core.can_update():
        core.update()
        updates += 1
    assert updates == 100 and core.sac.updates == 100
    credit = core.credit()
    assert credit.acked == {"actor-0/inc": 23} and credit.env_steps == 600 and credit.updates == 100


def test_the_runs_writes_are_estimated_from_what_it_saves(tmp_path):
    """Preflight's estimate of the run's writes (common/cores/launcher.py expected_writes): its checkpoints
    are the size the learner's really is (three times: the one kept before it, and it while a new one
    replaces it), r_ψ's the parameters the trainer builds, and the label rounds grow with the images they hold."""
    from common.cores.launcher import _parameters, expected_writes

    cfg = _cfg(tmp_path, "run.method=dense", "eval.every_steps=1000")
    core = LearnerCore(cfg, "test")
    for c in _chunks(cfg, 24):
        core.ingest(c)
    while core.can_update():
        core.update()
    core.checkpoint()                                     # Adam's moments exist once it has stepped
    actual, estimate = core.ckpt.stat().st_size, expected_writes(cfg)["checkpoints"] / 3
    assert 0.8 < actual / estimate < 1.25, (actual, estimate)
    assert "label rounds" not in expected_writes(cfg)     # dense asks for none
    labelled = _cfg(tmp_path, "run.method=vlm-pbrs", "run.steps=20000")
    assert _parameters(labelled) == sum(t.numel() for t in TrainerCore(labelled, "test").model.parameters())
    small, big = (expected_writes(_cfg(tmp_path, "run.method=vlm-pbrs", "run.steps=20000", f"env.image_size={n}"))
                  for n in (64, 128))
    assert 3.5 < big["label rounds"] / small["label rounds"] < 4.1           # two images a pair, 3·n² bytes each
    assert expected_writes(labelled)["metrics and logs"] == 10 * expected_writes(_cfg(
        tmp_path, "run.method=vlm-pbrs", "run.steps=2000"))["metrics and logs"]


def test_a_folder_too_small_for_the_runs_writes_is_refused_before_start(tmp_path, monkeypatch):
    from common.cores import launcher
    from common.durable import size_text

    assert [size_text(n) for n in (850, 12_345_678, 2_160_000_000, 250e9)] == ["1 kB", "12.3 MB", "2.16 GB", "250 GB"]
    cfg = _cfg(tmp_path, "run.method=vlm-pbrs", "run.steps=20000")
    need = sum(launcher.expected_writes(cfg).values())
    monkeypatch.setattr(launcher, "free_bytes", lambda path: need // 2)
    [problem] = [p for p in launcher.preflight(cfg) if "will write" in p]
    assert problem.startswith(f"this run will write about {size_text(need)} in {cfg.files.root} (")
    assert "label rounds" in problem and "checkpoints" in problem and f"{size_text(need // 2)} are free" in problem
    monkeypatch.setattr(launcher, "free_bytes", lambda path: need + 1)
    assert not [p for p in launcher.preflight(cfg) if "will write" in p]


@pytest.mark.skipif(not cpu_has_bf16(), reason="this CPU has no bfloat16 matmul units")
def test_learner_runs_sac_at_the_configured_matmul_precision(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense", "run.device=cpu", "sac.initial_exploration_steps=50", "sac.batch_size=8",
               "sac.matmul_precision=reduced")
    core = LearnerCore(cfg, "test")
    assert core.sac.matmul_precision == "reduced"
    for c in _chunks(cfg, 3):
        assert core.ingest(c) is None
    assert core.can_update()
    metrics = core.update()
    assert math.isfinite(metrics["critic_loss"]) and core.sac.updates == 1


@pytest.mark.slow
def test_credit_waits_for_the_chunks_updates(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense", "sac.initial_exploration_steps=50", "sac.batch_size=8")
    core = LearnerCore(cfg, "test")
    for c in _chunks(cfg, 3):                    # 75 env steps: chunk 2 brings 25 × 0.5 = 12.5 updates owed
        core.ingest(c)
    assert core.credit().acked == {"actor-0/inc": 1}     # chunks 0, 1 (exploration) owe nothing: acked at once
    for _ in range(5):
        core.update()
    assert core.credit() is None                 # chunk 2 needs its 12 updates first: no news
    assert core.credit(force=True).acked == {"actor-0/inc": 1}
    while core.can_update():
        core.update()
    assert core.sac.updates == 12 and core.credit().acked == {"actor-0/inc": 2}


def test_duplicates_are_dropped_but_acknowledged_again(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense")
    core = LearnerCore(cfg, "test")
    c0, c1 = _chunks(cfg, 2)
    for c in (c0, c1, c0, c1):
        assert core.ingest(c) is None
    assert core.env_steps == 50 and core.buffer.size == 50 and core.admission.duplicates == 2
    assert core.credit(force=True).acked == {"actor-0/inc": 1}


def test_malformed_chunk_is_a_rejection_not_a_crash(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense")
    core = LearnerCore(cfg, "test")
    bad = _chunks(cfg, 1, obs_dim=39)[0]                 # the full 39-d observation on an 18-d run
    assert "do not match" in core.ingest(bad) and core.env_steps == 0


def test_policy_cadence(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense", "sac.initial_exploration_steps=0", "sac.batch_size=8",
               "sac.updates_per_step=1", "sac.policy_publish_every=10")
    core = LearnerCore(cfg, "test")
    for c in _chunks(cfg, 4):
        core.ingest(c)
    assert not core.policy_due()                         # no update yet: nothing to publish
    versions = []
    while core.can_update():
        core.update()
        if core.policy_due():
            versions.append((core.sac.updates, core.policy().version))
    assert versions == [(1, 1), (10, 2), (20, 3), (30, 4), (40, 5), (50, 6), (60, 7), (70, 8), (80, 9),
                        (90, 10), (100, 11)]
    assert not core.policy_due()                         # published at 100 already
    assert core.policy_msg.kind == "policy" and core.policy_msg.incarnation == "test"
    again = LearnerCore(cfg, "test2")                    # a restart resumes from the first policy's checkpoint
    assert again.resumed and again.policy_due() and again.policy().version == 2


def test_an_empty_learner_checkpoint_resumes_from_the_one_before_it_and_says_so(tmp_path):
    """Each checkpoint keeps the one it replaces (learner.prev.pt). A resume that finds learner.pt emptied by a
    fault outside the run takes SAC's state from that one, names both files in its reason and reports it; the
    replay's commit still gives the counters, and the updates since the older state are owed again. With both
    unreadable it fails naming both."""
    import torch

    from common.durable import UnreadableFile

    cfg = _cfg(tmp_path, "run.method=dense", "sac.initial_exploration_steps=0", "sac.batch_size=8",
               "sac.updates_per_step=1", "sac.replay_storage=disk")
    core = LearnerCore(cfg, "test")
    chunks = _chunks(cfg, 8)
    for c in chunks[:4]:
        core.ingest(c)
    while core.can_update():
        core.update()
    core.checkpoint()
    first = core.sac.updates
    assert not core.ckpt_previous.exists()               # nothing before the first
    for c in chunks[4:]:
        core.ingest(c)
    while core.can_update():
        core.update()
    core.checkpoint()
    assert core.sac.updates > first
    assert torch.load(core.ckpt_previous, weights_only=False)["sac"]["updates"] == first
    core.ckpt.write_bytes(b"")                           # what a disk fault outside the run leaves
    again = LearnerCore(cfg, "again")
    assert again.resumed and again.sac.updates == first
    assert f"{core.ckpt} is empty (0 bytes" in again.fell_back and str(core.ckpt_previous) in again.fell_back
    assert "move it away" not in again.fell_back
    assert again.env_steps == core.env_steps             # the replay's commit: nothing acknowledged is lost
    assert again.updates_owed == core.sac.updates - first
    assert again.report({}, 0.0)["learner/resumed_from_previous_checkpoint"] == 1.0
    assert LearnerCore(_cfg(tmp_path / "other", "run.method=dense"), "x").report(
        {}, 0.0)["learner/resumed_from_previous_checkpoint"] == 0.0
    core.ckpt_previous.write_bytes(b"junk")
    with pytest.raises(UnreadableFile, match=r"learner.pt is empty .*, and the previous the learner's checkpoint "
                                             r".*learner.prev.pt \(4 bytes\) cannot be read"):
        LearnerCore(cfg, "third")


def test_sync_gate_holds_collection_at_b_n_until_the_relabel(tmp_path):
    from common.cores.learner import preference_model
    from common.protocol.messages import Weights
    from common.protocol.weights import tensors_of

    cfg = _cfg(tmp_path, "potential.channels=[4,4,4,4]")
    clock = Clock()
    core = LearnerCore(cfg, "test", clock=clock)
    b0 = round_step(0, cfg.sac.initial_exploration_steps, cfg.potential.label_every_steps)
    for c in _chunks(cfg, 20, image_size=48):            # 500 env steps offered, b_0 = 400
        core.ingest(c)
    assert core.env_steps == b0 == 400 and len(core.held) == 4 and core.gate() == 400
    clock.t = 3.0                                        # waiting for Φ v1
    w = Weights(kind="potential", version=1, tensors=tensors_of(preference_model(cfg).state_dict()))
    core.on_potential(w)
    done = None
    while done is None:
        done = core.relabel_slice()
    step, metrics = done
    assert step == 400 and metrics["potential/relabelled_version"] == 1.0    # at b_0, before the release
    assert core.env_steps == 500 and not core.held and core.gate() == 700
    waits = core.report({}, 0.0)
    assert waits["learner/gate_wait_s"] == 3.0 and waits["learner/eval_wait_s"] == 0.0


def test_an_evaluation_step_holds_collection_only_for_the_updates_owed(tmp_path):
    cfg = _cfg(tmp_path, "run.method=dense", "eval.every_steps=60", "sac.initial_exploration_steps=0",
               "sac.batch_size=8")
    clock = Clock()
    core = LearnerCore(cfg, "test", clock=clock)
    for c in _chunks(cfg, 4):                            # 100 env steps offered: 60 taken, the rest held
        core.ingest(c)
    assert core.env_steps == 60 and len(core.held) == 2 and core.eval_snapshot() is None   # 30 updates owed
    clock.t = 2.0
    while core.can_update():
        core.update()
    w = core.eval_snapshot()
    assert (w.env_steps, w.meta["updates"], w.version) == (60, 30, 1) and w.incarnation == "test"
    assert core.env_steps == 100 and not core.held and core.eval_snapshot() is None and core.next_eval == 120
    waits = core.report({}, 0.0)
    assert waits["learner/eval_wait_s"] == 2.0 and waits["learner/gate_wait_s"] == 0.0


# ----------------------------------------------------------------------------- potential trainer core
@pytest.mark.slow
def test_label_rounds_at_b_n_on_the_learners_clock(tmp_path):
    from common.protocol.messages import Credit

    cfg = _cfg(tmp_path, "potential.channels=[4,4,4,4]", "potential.updates_per_round=2")
    core = TrainerCore(cfg, "test")
    for c in _chunks(cfg, 2, image_size=48):
        assert core.ingest(c) is None
    assert core.reservoir.seen == 51                       # 50 s'-images and the reset image
    for env_steps, due in ((0, False), (399, False), (400, True)):
        core.on_credit(Credit(acked={}, env_steps=env_steps, updates=0))
        assert core.due() is due, env_steps
    request = core.make_request()
    assert len(request.images0) == cfg.potential.queries_per_round
    assert request.env_step == 400                         # the run's clock: the labeler reports at it
    bad = LabelReply(request_id="other", labels=[0] * 10, backend="oracle")
    assert "expected" in core.reply_problem(request, bad)
    reply = LabelReply(request_id=request.request_id, labels=[0, 1] * 5, backend="oracle")
    assert core.reply_problem(request, reply) is None
    w = core.complete_round(request, reply)
    assert w.version == 1 == core.version and core.dataset.count == 10
    assert core.report()["labels/image1"] == 5.0
    assert not core.due()                                  # b_1 = 700
    core.on_credit(Credit(acked={}, env_steps=700, updates=0))
    assert core.due()
    again = TrainerCore(cfg, "test2")                      # a restart reloads 𝓓 and r_ψ
    assert again.version == 1 and again.dataset.count == 10 and again.weights.version == 1


def test_a_debiased_round_asks_half_the_pairs_and_the_budget_counts_calls(tmp_path):
    """labeler.order=both: M and N are VLM calls, each pair costs two (it is asked in both orders)."""
    from common.protocol.messages import Credit

    cfg = _cfg(tmp_path, "potential.channels=[4,4,4,4]", "labeler.order=both", "potential.queries_per_round=10",
               "potential.query_budget=25", "potential.updates_per_round=1")
    core = TrainerCore(cfg, "test")
    for c in _chunks(cfg, 2, image_size=48):
        core.ingest(c)
    sizes = []
    for step in range(400, 4000, 300):
        core.on_credit(Credit(acked={}, env_steps=step, updates=0))
        if core.due():
            request = core.make_request()
            assert request.order == "both"
            sizes.append(len(request.images0))
            core.complete_round(request, LabelReply(request_id=request.request_id, labels=[0] * sizes[-1],
                                                    backend="oracle"))
    assert sizes == [5, 5, 2]            # 10 calls, 10, then the 5 left of N = 25: 2 pairs; then none (26 > 25)
    assert core.dataset.count == 12


def test_no_round_at_or_past_the_budget(tmp_path):
    from common.protocol.messages import Credit

    cfg = _cfg(tmp_path, "potential.channels=[4,4,4,4]", "run.steps=400")
    core = TrainerCore(cfg, "test")
    for c in _chunks(cfg, 1, image_size=48):
        core.ingest(c)
    core.on_credit(Credit(acked={}, env_steps=400, updates=0))
    assert not core.due()                                  # b_0 = 400 = T: Algorithm 1 asks at b_n < T only


def test_eval_steps_are_the_multiples_and_the_budget():
    assert eval_steps(60, 310) == [60, 120, 180, 240, 300, 310]
    assert eval_steps(100, 300) == [100, 200, 300] and eval_steps(500, 400) == [400]
    assert [next_eval_step(x, 60, 310) for x in (0, 1, 60, 61, 300, 301, 310, 311)] == [60, 60, 60, 120, 300, 310,
                                                                                        310, None]
    s = EvalSchedule()
    assert s.due(60)
    s.done(60)
    assert s.count == 1 and not s.due(60) and s.due(120)          # a repeated snapshot is skipped


def _drive(core, chunks):
    """The learner shell's loop, with the potential trainer's part played at each sync gate: offer a
    chunk, relabel, update, take an evaluation snapshot — until nothing moves. The snapshots' (env
    step, gradient updates behind it)."""
    from common.cores.learner import preference_model
    from common.protocol.messages import Weights
    from common.protocol.weights import tensors_of

    snapshots, todo, idle = [], list(chunks), 0
    while idle < 3:
        before = (len(todo), core.env_steps, core.sac.updates, len(snapshots), core.buffer.version)
        if todo:
            assert core.ingest(todo.pop(0)) is None
        if core.gate() is not None and core.env_steps == core.gate() and not core.buffer.relabel_pending:
            version = core.buffer.version + 1          # the trainer's round at b_n: a new r_ψ version
            core.on_potential(Weights(kind="potential", version=version,
                                      tensors=tensors_of(preference_model(core.cfg).state_dict())))
        if core.buffer.relabel_pending:
            core.relabel_slice()
        if core.can_update():
            core.update()
        w = core.eval_snapshot()
        if w is not None:
            assert w.kind == "policy" and w.meta["eval"] == 1 and w.meta["updates"] == core.sac.updates
            snapshots.append((w.env_steps, w.meta["updates"]))
        after = (len(todo), core.env_steps, core.sac.updates, len(snapshots), core.buffer.version)
        idle = idle + 1 if after == before else 0
    return snapshots


@pytest.mark.slow
@pytest.mark.parametrize("method, extra", [
    ("sparse", ()), ("dense", ("sac.updates_per_step=3",)),
    # the sync gate at b_n = 60 + 60n: at every evaluation step too
    ("vlm-pbrs", ("sac.initial_exploration_steps=60", "potential.label_every_steps=60")),
    ("vlm-pbrs", ("potential.label_every_steps=45",)),
])
def test_eval_snapshots_at_exact_multiples_and_the_budget_after_the_owed_updates(tmp_path, method, extra):
    cfg = _cfg(tmp_path, f"run.method={method}", "run.steps=310", "eval.every_steps=60", "sac.batch_size=8",
               "sac.initial_exploration_steps=50", "potential.channels=[4,4,4,4]", *extra)
    core = LearnerCore(cfg, "test")
    image_size = cfg.env.image_size if cfg.uses_labels else 0
    snapshots = _drive(core, _chunks(cfg, 14, image_size=image_size))       # 350 env steps offered, in 25s
    assert [m for m, _ in snapshots] == [60, 120, 180, 240, 300, 310]
    initial, ups = cfg.sac.initial_exploration_steps, cfg.sac.updates_per_step
    for m, updates in snapshots:          # every whole update owed for the steps up to m, and none past them
        assert updates == int(max(0, m - initial) * ups), (m, updates)
    assert core.env_steps == 310 and not core.held and core.over_budget == 40
    if cfg.uses_labels:
        assert core.buffer.version >= 4                                   # the gates were passed too
    assert core.credit(force=True).acked == {"actor-0/inc": 12}     # chunk 12 holds step 310; 13 is past it


@pytest.mark.slow
def test_eval_snapshot_with_a_buffer_smaller_than_a_batch_does_not_wait(tmp_path):
    """Updates owed that cannot be done yet (𝓑 holds fewer transitions than a batch) do not hold
    the snapshot: they are owed on (and done by the next one), and collection goes on."""
    cfg = _cfg(tmp_path, "run.method=dense", "run.steps=200", "eval.every_steps=60", "sac.batch_size=100",
               "sac.initial_exploration_steps=0", "sac.updates_per_step=1")
    core = LearnerCore(cfg, "test")
    snapshots = _drive(core, _chunks(cfg, 8))
    assert snapshots == [(60, 0), (120, 120), (180, 180), (200, 200)]


def test_the_ack_ledger_acknowledges_each_streams_contiguous_trained_prefix_and_survives_a_commit():
    from common.protocol.delivery import AckLedger

    ledger = AckLedger()
    ledger.partial[("a/1", 2)] = 10                        # chunk 2 partly in 𝓑 …
    for seq, updates in ((0, 5), (2, 9), (1, 7)):          # … then wholly, out of order
        ledger.wait_for("a/1", seq, 0, updates)
    assert ledger.partial == {}
    assert ledger.settle(4, draining=False) is False and ledger.acked == {}
    assert ledger.settle(5, draining=False) and ledger.acked == {"a/1": 0}
    # FIFO: chunk 2 (9 updates) is ahead of chunk 1 (7), so 8 updates acknowledge nothing more
    assert ledger.settle(8, draining=False) is False and ledger.acked == {"a/1": 0}
    saved = ledger.state()
    again = AckLedger()
    taken = again.restore(saved)                            # what a replay commit gives back after a restart
    assert again.acked == {"a/1": 0} and [p[1] for p in again.pending] == [2, 1]
    assert taken["a/1"].low == 2                           # 𝓑 holds 0 (trained) and 1, 2 (pending)
    assert again.settle(0, draining=True) and again.acked == {"a/1": 2}   # no update possible: every one goes
