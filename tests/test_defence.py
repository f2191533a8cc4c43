"""Defence in depth behind the access control (common/protocol/provenance.py): one test per attack of a
session on a shared network — each sends well-formed messages — and what the services now do with it.
The logic is tested on the pure cores with plain values; Zenoh (loopback routers started here, with
credentials where they matter) only where the transport's part is the point."""

import time

import numpy as np
import pytest

from common.bus.transport import Bus, LatestWeights
from common.config import load_config
from common.cores.launcher import BudgetClock, MetricsGate, Recorder
from common.cores.learner import LearnerCore
from common.cores.potential import TrainerCore
from common.envs import task_spec
from common.protocol import keys
from common.protocol.messages import (
    Control,
    Credit,
    LabelReply,
    LabelRequest,
    MessageRejected,
    Metrics,
    TransitionChunk,
    Weights,
    encode,
)
from common.protocol.provenance import Pins, chunk_on_its_key, chunk_problem
from services.up import Launcher
from tests.conftest import wait_for

# Waits on Zenoh and timeouts more than it computes: `make test-fast` runs these modules on a worker of their
# own (xdist group "net"), beside the workers that compute, so the waits overlap the work.
pytestmark = pytest.mark.xdist_group("net")

RUN = "r1"


def _cfg(tmp_path, *overrides):
    return load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", f"run.name={RUN}", *overrides])


def _chunk(core: LearnerCore, seq=0, actor="actor-0", incarnation="genuine", n=5, **over) -> TransitionChunk:
    """A chunk as an actor of this run makes it: zero states, no reward, no images (dense/sparse)."""
    obs_dim, act_dim = core.buffer.obs.shape[1], core.buffer.action.shape[1]
    size = core.buffer.image_shape
    start = np.zeros(n, bool)
    start[0] = True
    fields = dict(run=RUN, actor=actor, incarnation=incarnation, seq=seq, policy_version=0,
                  obs=np.zeros((n, obs_dim), np.float32), action=np.zeros((n, act_dim), np.float32),
                  reward=np.zeros(n, np.float32), dense_reward=np.ones(n, np.float32),
                  next_obs=np.zeros((n, obs_dim), np.float32), terminated=np.zeros(n, bool),
                  truncated=np.zeros(n, bool), success=np.zeros(n, bool), episode=np.zeros(n, np.int64),
                  episode_start=start, next_image=np.zeros((n, *size), np.uint8),
                  start_images=np.zeros((1, *size), np.uint8), next_truth=np.full((n, 2), 0.5, np.float32),
                  start_truth=np.full((1, 2), 0.5, np.float32))
    fields.update(over)
    return TransitionChunk(**fields)


# ------------------------------------------------------------------ Control(stop) on the run's control key
def test_a_stop_from_anyone_but_the_launcher_stops_nothing(secure_router):
    """With credentials only the launcher's role may put on the control key: a stop from any other role
    (here the potential trainer's, the most plausible stray) is refused by the router; the launcher's arrives."""
    learner = Bus(secure_router, RUN, "learner")
    trainer = Bus(secure_router, RUN, "potential_trainer")
    launcher = Bus(secure_router, RUN, "launcher")
    try:
        time.sleep(0.3)
        for _ in range(4):                              # the 4th such message aborted the run
            trainer.session.put(keys.control(RUN), encode(Control(command="stop", reason="forged")))
        time.sleep(0.5)
        assert not learner.stop.is_set()
        launcher.publish(keys.control(RUN), Control(command="stop", reason="budget", incarnation=launcher.incarnation))
        assert wait_for(learner.stop.is_set, timeout=3)
    finally:
        for b in (learner, trainer, launcher):
            b.close()


def test_without_credentials_a_stop_is_obeyed_only_from_a_launcher_whose_token_is_up(zenoh_router):
    """No access control: anyone may put on the control key. A stop names the launcher that sends it,
    and a launcher's liveliness token names its incarnation: a stop from a session that holds no such
    token — whatever incarnation it claims — is refused and counted."""
    learner, launcher = Bus(zenoh_router, RUN, "learner"), Bus(zenoh_router, RUN, "launcher")
    outsider = Bus(zenoh_router, "elsewhere", "launcher")      # a launcher, but of another run: no token here
    try:
        assert wait_for(lambda: learner._launchers, timeout=3)
        for claimed in ("", "made-up", outsider.incarnation):
            outsider.publish(keys.control(RUN), Control(command="stop", reason="forged", incarnation=claimed))
        assert wait_for(lambda: learner.rejected == 3, timeout=3), learner.rejected
        assert not learner.stop.is_set() and not launcher.stop.is_set()
        launcher.publish(keys.control(RUN), Control(command="stop", reason="budget", incarnation=launcher.incarnation))
        assert wait_for(lambda: learner.stop.is_set() and launcher.stop.is_set(), timeout=3)   # (it hears its own)
    finally:
        for b in (learner, launcher, outsider):
            b.close()


# ------------------------------------------------------------------ a zeroed policy / inverted potential, huge version
def _weights(kind, version, incarnation, value=1.0):
    return Weights(kind=kind, version=version, incarnation=incarnation,
                   tensors={"w": np.full((2, 2), value, np.float32)})


@pytest.mark.parametrize("kind,key,producer,receiver", [("policy", keys.policy, "learner", "actor"),
                                                        ("potential", keys.potential, "potential_trainer", "learner")])
def test_a_forged_weights_version_is_not_adopted_and_the_genuine_producer_is_followed(zenoh_router, kind, key, producer,
                                                                                      receiver):
    genuine, forger, sub = (Bus(zenoh_router, RUN, producer), Bus(zenoh_router, "elsewhere", producer),
                            Bus(zenoh_router, RUN, receiver, f"{receiver}-0"))
    successor = None
    try:
        source = LatestWeights(sub, key(RUN), kind, {"w": ((2, 2), "float32")}, producer=producer)
        time.sleep(0.3)
        genuine.publish(key(RUN), _weights(kind, 1, genuine.incarnation))
        assert wait_for(lambda: source.version == 0 and source.take_new() is not None)
        # without credentials anyone may put: a zeroed/inverted message with a huge version, under another
        # incarnation — and under the genuine one (a forger that read it)
        forger.publish(key(RUN), _weights(kind, 2**62, forger.incarnation, value=0.0))
        forger.publish(key(RUN), _weights(kind, 2**62, genuine.incarnation, value=0.0))
        assert wait_for(lambda: sub.rejected == 2), sub.rejected
        assert source.take_new() is None and source.pins.refused == 1
        genuine.publish(key(RUN), _weights(kind, 2, genuine.incarnation))       # the genuine next version is taken
        assert wait_for(lambda: (w := source.take_new()) is not None and w.version == 2 and w.tensors["w"][0, 0] == 1)
        # the producer restarts: its token goes, its successor (a new incarnation, any version) is followed
        genuine.close()
        genuine = None
        successor = Bus(zenoh_router, RUN, producer)
        time.sleep(0.3)
        successor.publish(key(RUN), _weights(kind, 1, successor.incarnation))
        assert wait_for(lambda: (w := source.take_new()) is not None and w.incarnation == successor.incarnation)
        assert source.pins.handovers == 1
    finally:
        for b in (genuine, forger, sub, successor):
            if b is not None:
                b.close()


def test_a_forged_policy_with_the_copied_incarnation_and_a_jump_no_learner_could_make_is_refused(zenoh_router):
    """Credentials off: a forger that copied the learner's incarnation off the bus publishes v1,037 while the
    actors hold v37 — more versions than the learner could have published in the seconds since."""
    now = [100.0]
    genuine, sub = Bus(zenoh_router, RUN, "learner"), Bus(zenoh_router, RUN, "actor", "actor-0")
    try:
        source = LatestWeights(sub, keys.policy(RUN), "policy", {"w": ((2, 2), "float32")}, producer="learner",
                               clock=lambda: now[0])
        time.sleep(0.3)
        genuine.publish(keys.policy(RUN), _weights("policy", 37, genuine.incarnation))
        assert wait_for(lambda: (w := source.take_new()) is not None and w.version == 37)
        now[0] += 2.0                             # 2 s later: at most 16 + 100 × 2 versions on
        genuine.publish(keys.policy(RUN), _weights("policy", 1037, genuine.incarnation, value=0.0))
        assert wait_for(lambda: sub.rejected == 1) and source.take_new() is None
        genuine.publish(keys.policy(RUN), _weights("policy", 38 + 200, genuine.incarnation))   # within the bound
        assert wait_for(lambda: (w := source.take_new()) is not None and w.version == 238)
        now[0] += 10.0                            # a receiver that was away 10 s: 1,016 more are possible
        genuine.publish(keys.policy(RUN), _weights("policy", 238 + 1000, genuine.incarnation))
        assert wait_for(lambda: (w := source.take_new()) is not None and w.version == 1238)
    finally:
        genuine.close()
        sub.close()


# ------------------------------------------------------------------ a TransitionChunk as actor-0 with reward 1e9
@pytest.mark.slow
def test_a_forged_chunk_with_a_huge_reward_is_refused_whole_and_counted(tmp_path):
    core = LearnerCore(_cfg(tmp_path, "run.method=dense"), "test")
    assert core.ingest(_chunk(core, seq=0)) is None
    forged = _chunk(core, seq=1, reward=np.full(5, 1e9, np.float32))
    problem = core.ingest(forged)
    assert "sparse reward 1e+09" in problem and core.admission.refused["bounds"] == 1
    assert core.env_steps == 5 and core.buffer.size == 5                 # nothing of it in 𝓑
    # a well-formed chunk under actor-0's name from another process, while actor-0 is up: refused
    problem = core.ingest(_chunk(core, seq=0, incarnation="impostor"))
    assert "still up" in problem and core.admission.refused["impostor"] == 1 and core.env_steps == 5
    core.streams.left("actor-0")              # actor-0's token went away: its restart is taken
    assert core.ingest(_chunk(core, seq=0, incarnation="restarted")) is None and core.env_steps == 10
    assert core.report({}, 0.0)["learner/refused_out_of_bounds"] == 1


@pytest.mark.slow
def test_chunks_far_ahead_on_a_genuine_stream_are_refused_and_its_real_chunks_all_trained_on(tmp_path):
    """A leaked actor credential: chunks 1,000 numbers ahead on actor-0's own stream (its incarnation read off
    the bus). They are refused and counted and never become the stream's floor, so every genuine chunk that
    follows is new, not a duplicate."""
    core = LearnerCore(_cfg(tmp_path, "run.method=dense"), "test")
    assert core.ingest(_chunk(core, seq=0)) is None                       # the stream is anchored
    for k in range(10):
        forged = _chunk(core, seq=1000 + k, first_unacked=1000 + k)
        assert "outside its window" in core.ingest(forged)
    assert "outside its window" in core.ingest(_chunk(core, seq=1, first_unacked=500))   # a floor past what was taken
    assert core.admission.refused["window"] == 11 and core.env_steps == 5
    for seq in range(1, 40):                                              # actor-0 goes on, acknowledged as it goes
        assert core.ingest(_chunk(core, seq=seq, first_unacked=seq)) is None
    assert core.admission.duplicates == 0 and core.env_steps == 5 * 40
    assert core.report({}, 0.0)["learner/refused_outside_window"] == 11
    # a new stream (another actor, or a learner restarted without its replay) anchors wherever it starts
    assert core.ingest(_chunk(core, actor="actor-1", incarnation="a1", seq=950, first_unacked=950)) is None


def test_a_chunk_must_name_the_actor_of_its_key(secure_router, tmp_path):
    """With credentials any actor may put on any actor's key (one role): the learner's subscription
    refuses a chunk whose ``actor`` is not its key's, and counts it."""
    learner, impostor = Bus(secure_router, RUN, "learner"), Bus(secure_router, RUN, "actor", "actor-1")
    try:
        core = LearnerCore(_cfg(tmp_path, "run.method=dense"), "test")
        chunks = learner.subscribe_queue(keys.all_transitions(RUN), TransitionChunk, 8, check=chunk_on_its_key)
        time.sleep(0.3)

        impostor.put(keys.transitions(RUN, "actor-1"), encode(_chunk(core, actor="actor-0")))   # actor-0's, on actor-1's key
        impostor.put(keys.transitions(RUN, "actor-1"), encode(_chunk(core, actor="actor-1")))
        assert wait_for(lambda: chunks.qsize() == 1 and learner.rejected == 1, timeout=3)
        assert chunks.get().actor == "actor-1"
    finally:
        learner.close()
        impostor.close()


# ------------------------------------------------------------------ out-of-bounds observations, actions, images
@pytest.mark.parametrize("field,value,says", [
    ("obs", 50.0, "observation 50"), ("next_obs", -11.0, "next observation -11"), ("action", 1.5, "action 1.5"),
    ("dense_reward", 10.5, "dense reward 10.5"), ("next_truth", -1.0, "truth -1"),
])
def test_values_outside_the_tasks_declared_bounds_are_refused(tmp_path, field, value, says):
    core = LearnerCore(_cfg(tmp_path, "run.method=dense"), "test")
    chunk = _chunk(core)
    bad = getattr(chunk, field).copy()
    bad.reshape(-1)[3] = value
    problem = core.ingest(chunk.model_copy(update={field: bad}))
    assert problem is not None and says in problem, problem
    assert core.env_steps == 0 and core.admission.refused["bounds"] == 1


def test_the_sparse_reward_is_zero_or_one_and_says_success_and_images_are_uint8(tmp_path):
    core = LearnerCore(_cfg(tmp_path, "run.method=dense"), "test")
    spec = task_spec(core.cfg.env.task)
    assert "0 or 1" in chunk_problem(_chunk(core, reward=np.full(5, 0.5, np.float32)), spec)
    assert "success" in chunk_problem(_chunk(core, reward=np.ones(5, np.float32)), spec)
    assert chunk_problem(_chunk(core, reward=np.ones(5, np.float32), success=np.ones(5, bool)), spec) is None
    assert "uint8" in chunk_problem(_chunk(core).model_copy(
        update={"start_images": np.zeros((1, *core.buffer.image_shape), np.float32)}), spec)
    kitchen = task_spec("microwave")        # Kitchen's dense reward is −distances: ≤ 0
    assert kitchen.dense_reward_range[1] == 0.0 and kitchen.obs_bound > spec.obs_bound


# ------------------------------------------------------------------ a second labeler answering with inverted labels
def test_inverted_labels_show_in_the_trainers_own_truth_agreement(tmp_path):
    cfg = _cfg(tmp_path)
    core = TrainerCore(cfg, "test")
    m = 8
    truth0 = np.column_stack([np.linspace(0.1, 0.8, m), np.full(m, 0.3)]).astype(np.float32)
    truth1 = truth0[::-1].copy()                       # σ⁰ closer to the goal in the first half: y = 0 there
    request = LabelRequest(run=RUN, request_id="q", task=cfg.env.task, goal=core.goal,
                           images0=np.zeros((m, 8, 8, 3), np.uint8), images1=np.zeros((m, 8, 8, 3), np.uint8),
                           truth0=truth0, truth1=truth1)
    truth = [0] * 4 + [1] * 4
    core.count_truth_agreement(request, LabelReply(request_id="q", labels=truth, backend="oracle"))
    assert core.report()["labels/truth_agreement"] == 1.0
    inverted = [1 - y for y in truth]                  # the second labeler's answer to the next round
    core.count_truth_agreement(request, LabelReply(request_id="q", labels=inverted, backend="oracle"))
    assert core.report()["labels/truth_agreement"] == 0.5
    # no-preference and unparsed answers are not counted
    core.count_truth_agreement(request, LabelReply(request_id="q", labels=[-1] * m, backend="x"))
    core.count_truth_agreement(request, LabelReply(request_id="q", labels=inverted, backend="x", parsed=[False] * m))
    assert core.truth_decisive == 2 * m
    # every pair's object distance differs (0.1 … 0.8 against its reverse): the object decides all of them
    assert core.report()["labels/object_decided_share"] == 1.0
    still = request.model_copy(update={"truth1": np.column_stack([truth0[:, 0], np.full(m, 0.2)]).astype(np.float32)})
    core.count_truth_agreement(still, LabelReply(request_id="q", labels=[0] * m, backend="oracle"))
    assert core.report()["labels/object_decided_share"] == pytest.approx(4 * m / (5 * m))


# ------------------------------------------------------------------ forged Metrics and a Credit with env_steps=1e9
def test_the_budget_counts_only_what_the_learners_acknowledged_chunks_can_hold():
    clock = BudgetClock(budget=1000, chunk_steps=50, max_unacked=2, streams=1)
    assert clock.offer(Credit(acked={}, env_steps=100, updates=0, incarnation="L1")) is None   # 2 in flight
    assert clock.offer(Credit(acked={"actor-0/a": 3}, env_steps=300, updates=9, incarnation="L1")) is None
    assert clock.env_steps == 300
    # an outside session's Credit: another learner while the learner is up
    assert "still up" in clock.offer(Credit(acked={}, env_steps=10**9, updates=0, incarnation="forged"))
    # under the learner's own incarnation, more env steps than its acknowledged chunks hold
    assert "hold at most" in clock.offer(Credit(acked={"actor-0/a": 4}, env_steps=10**9, updates=0, incarnation="L1"))
    assert clock.env_steps == 300 and clock.ignored == 2
    # the learner restarts (its token went): its successor resumes from its checkpoint, below what was reached
    clock.pins.left("learner")
    assert clock.offer(Credit(acked={}, env_steps=250, updates=5, incarnation="L2")) is None
    assert clock.env_steps == 300
    assert clock.offer(Credit(acked={"actor-0/b": 19}, env_steps=1200, updates=5, incarnation="L2")) is None
    assert clock.env_steps == 1000                         # capped at the budget
    # a whole run resumed by a new launcher: the learner restored 600 env steps whose streams are gone; its
    # first Credit is its starting point, and after it only what new acknowledgements hold
    clock = BudgetClock(budget=2000, chunk_steps=50, max_unacked=2, streams=1)
    assert clock.offer(Credit(acked={}, env_steps=600, updates=50, incarnation="L3")) is None
    assert clock.offer(Credit(acked={"actor-0/c": 1}, env_steps=700, updates=60, incarnation="L3")) is None
    assert clock.env_steps == 700
    assert "beyond the 500 it resumed with" in clock.offer(
        Credit(acked={"actor-0/c": 2}, env_steps=10**6, updates=60, incarnation="L3"))
    assert clock.env_steps == 700


def test_forged_metrics_never_reach_the_summary(tmp_path):
    cfg = _cfg(tmp_path, "run.steps=100")
    launcher = Launcher(cfg, cfg.run_dir())
    rec = Recorder(cfg.run_dir())
    gate = launcher.gate
    gate.token("evaluator", True)

    def offer(key_source, m):
        if gate.check(keys.metrics(RUN, key_source), m) is None:
            rec.offer(m)

    genuine = dict(source="evaluator", env_step=100, wall_time=1.0, incarnation="E1")
    offer("evaluator", Metrics(**genuine, values={"eval/success_rate": 0.25, "eval/return_discounted": 1.5}))
    # the forgeries: another source's key; the evaluator's key from another process
    offer("actor-0", Metrics(**{**genuine, "incarnation": "x"}, values={"eval/success_rate": 1.0}))
    offer("evaluator", Metrics(**{**genuine, "incarnation": "x"},
                               values={"eval/success_rate": 1.0, "eval/return_discounted": 123.0}))
    offer("potential_trainer", Metrics(source="potential_trainer", env_step=100, wall_time=1.0,
                                       values={"labels/truth_agreement": 0.44}))
    offer("labeler", Metrics(source="labeler", env_step=100, wall_time=1.0, values={"labeler/truth_agreement": 1.0}))
    rec.write()

    class NoBus:
        rejected = 0
    s = launcher._summary(rec, NoBus(), 1.0, "interrupted", "test")
    rec.close()
    assert s["eval_success_rate"] == 0.25 and s["eval_return_discounted"] == 1.5
    assert s["refused_metrics"] == 2
    assert s["labels_truth_agreement"] == 0.44          # the trainer's figure, not the labeler's own


def test_a_second_learner_sessions_credit_does_not_move_the_budget(secure_router, tmp_path):
    """With credentials an outsider cannot put a Credit at all, and an actor may not either (the router
    refuses); a second session with the learner's own credentials is refused by the launcher."""
    cfg = _cfg(tmp_path, "run.steps=1000")
    launcher_bus = Bus(secure_router, RUN, "launcher")
    learner, second, actor = (Bus(secure_router, RUN, "learner"), Bus(secure_router, RUN, "learner"),
                              Bus(secure_router, RUN, "actor", "actor-0"))
    try:
        launcher = Launcher(cfg, cfg.run_dir())
        launcher_bus.subscribe(keys.credit(RUN), Credit, launcher._on_credit)
        time.sleep(0.3)
        learner.publish(keys.credit(RUN), Credit(acked={"actor-0/a": 1}, env_steps=100, updates=1,
                                                 incarnation=learner.incarnation))
        assert wait_for(lambda: launcher.env_steps == 100, timeout=3)

        forged = Credit(acked={"actor-0/a": 10**7}, env_steps=10**9, updates=1, incarnation=second.incarnation)
        actor.session.put(keys.credit(RUN), encode(forged))             # refused by the router
        second.publish(keys.credit(RUN), forged)                        # refused by the launcher
        assert wait_for(lambda: launcher_bus.rejected == 1, timeout=3)
        time.sleep(0.3)
        assert launcher.env_steps == 100 and launcher.budget.ignored == 1
    finally:
        for b in (launcher_bus, learner, second, actor):
            b.close()


def test_pins_follow_one_incarnation_per_name_until_it_leaves():
    now = [0.0]
    pins = Pins(clock=lambda: now[0])
    assert pins.admit("a", "1") is None and pins.admit("a", "1") is None and pins.admit("b", "9") is None
    assert pins.admit("a", "2") is not None and pins.refused == 1
    pins.left("a")
    assert pins.admit("a", "1") is None            # still on its way when its token went: a successor may come
    assert pins.admit("a", "2") is None and pins.admit("a", "1") is not None and pins.handovers == 1
    # the pinned one back after a while (it lost the router and reconnected): it keeps its name
    pins.left("a")
    now[0] = 10.0
    assert pins.admit("a", "2") is None
    assert pins.admit("a", "3") is not None and pins.handovers == 1
    with pytest.raises(MessageRejected):
        raise MessageRejected(pins.admit("a", "3"))


def test_counters_in_metrics_must_be_counts_and_a_restarted_process_keeps_its_predecessors_counts(tmp_path):
    from common.cores.launcher import Recorder

    gate, rec = MetricsGate(), Recorder(tmp_path)
    key = keys.metrics(RUN, "learner")

    def offer(value, incarnation="i1", **more):
        m = Metrics(source="learner", env_step=0, wall_time=0.0, incarnation=incarnation,
                    values={"messages/rejected": value, **more})
        problem = gate.check(key, m)
        if problem is None:
            rec.offer(m)
            rec.write()
        return problem

    assert offer(3.0) is None
    assert "is negative" in offer(-100000.0)                      # the forged figure of the issue
    assert "went down, 3 → 1" in offer(1.0)
    assert "is negative" in offer(float("nan"))
    assert offer(5.0, **{"learner/updates": 10.0}) is None
    assert "learner/updates went down" in offer(6.0, **{"learner/updates": 2.0})
    assert offer(4.0, incarnation="i2") is None                   # the restarted learner counts from 0 again
    assert gate.refused == 4 and rec.total("messages/rejected") == 5.0 + 4.0
    rec.close()


def test_one_admission_gate_for_the_learner_and_the_trainer(tmp_path):
    """The learner and the potential trainer refuse the same forged chunk for the same reason, through the one
    ChunkAdmission; the trainer checks only the image shape it stores, the learner every shape."""
    from common.cores.potential import TrainerCore
    from common.protocol.admission import ChunkAdmission

    cfg = _cfg(tmp_path, "run.method=vlm-pbrs")
    learner, trainer = LearnerCore(cfg, "test"), TrainerCore(cfg, "test")
    assert isinstance(learner.admission, ChunkAdmission) and isinstance(trainer.admission, ChunkAdmission)
    forged = _chunk(learner, seq=0, reward=np.full(5, 7.0, np.float32))
    a, b = learner.ingest(forged), trainer.ingest(forged)
    assert a == b and "sparse reward" in a
    assert learner.admission.refused["bounds"] == trainer.admission.refused["bounds"] == 1
    wrong = _chunk(learner, seq=1, next_image=np.zeros((5, 4, 4, 3), np.uint8),
                   start_images=np.zeros((1, 4, 4, 3), np.uint8))
    assert "do not match this run's" in learner.ingest(wrong) and "do not match this run's" in trainer.ingest(wrong)
    assert learner.admission.refused["shape"] == trainer.admission.refused["shape"] == 1
    genuine = _chunk(learner, seq=2)
    assert learner.ingest(genuine) is None and trainer.ingest(genuine) is None
    assert learner.ingest(genuine) is None and trainer.ingest(genuine) is None       # a re-send: taken once
    assert learner.admission.duplicates == trainer.admission.duplicates == 1
    assert trainer.report()["potential/refused_chunks"] == 2


def test_admission_names_the_fields_it_checks():
    from common.envs import task_spec
    from common.protocol.admission import ChunkAdmission

    with pytest.raises(ValueError, match="only obs, action, image"):
        ChunkAdmission(task_spec("button-press"), 1, {"reward": (1,)})
