"""A run never lies, at unit scale: decode rejects everything malformed (fuzzed), weights are
checked before they are adopted, the learner holds the budget, the launcher counts restarts
by cause, config errors are found before start, and a service's exit code says why it ended."""

import os
import subprocess
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common.algo.preference import build_preference_model
from common.bus.transport import Bus, LatestWeights
from common.config import ConfigError, load_config, preference_model_problem
from common.protocol import keys
from common.protocol.messages import MESSAGE_TYPES, MessageRejected, Weights, decode, encode
from common.protocol.weights import weights_template
from common.runtime import EXIT_CONFIG, EXIT_CRASH, EXIT_OK, EXIT_ORPHANED, EXIT_ROUTER_LOST
from tests import fuzz
from tests.conftest import free_port, wait_for

# Waits on Zenoh and timeouts more than it computes: `make test-fast` runs these modules on a worker of their
# own (xdist group "net"), beside the workers that compute, so the waits overlap the work.
pytestmark = pytest.mark.xdist_group("net")

ROOT = Path(__file__).resolve().parent.parent


# ----------------------------------------------------------------------------- decode
def test_unhashable_dtype_is_a_rejection_not_a_type_error():
    body = msgpack.unpackb(encode(fuzz.valid_examples()[Weights]), raw=False)
    body["tensors"]["w"]["dtype"] = ["float32"]        # was: TypeError out of decode
    with pytest.raises(MessageRejected):
        decode(msgpack.packb(body, use_bin_type=True), Weights)


def test_a_rejection_keeps_no_caller_frame_alive():
    """A rejected payload must not leave a reference cycle through the caller's frame: it kept
    rejected Zenoh queries (held by the labeler's callback frame) unanswered until a GC pass."""
    import gc
    import weakref

    from common.protocol.messages import LabelRequest

    class Query:
        pass

    def on_query(query, payload):
        try:
            decode(payload, LabelRequest)
        except MessageRejected:
            pass

    body = msgpack.unpackb(encode(fuzz.valid_examples()[LabelRequest]), raw=False)
    body["truth0"] = [1, 2]                            # a validator's ValueError: the case that leaked
    gc.disable()
    try:
        q = Query()
        ref = weakref.ref(q)
        on_query(q, msgpack.packb(body, use_bin_type=True))
        del q
        assert ref() is None
    finally:
        gc.enable()


wire_values = st.recursive(
    st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats() | st.text(max_size=20)
    | st.binary(max_size=32),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
    max_leaves=12)


@pytest.mark.parametrize("kind", MESSAGE_TYPES, ids=lambda k: k.TAG)
@settings(deadline=None, suppress_health_check=[HealthCheck.too_slow])   # examples: the profile (conftest)
@given(data=st.data())
def test_decode_raises_only_message_rejected(kind, data):
    """Any value in any field (nested, unhashable, huge): a message or MessageRejected, nothing else."""
    base = msgpack.unpackb(encode(fuzz.valid_examples()[kind]), raw=False)
    fields = [f for f in base if f not in ("t", "v")]
    replaced = data.draw(st.dictionaries(st.sampled_from(fields), wire_values, min_size=1))
    payload = msgpack.packb({**base, **replaced}, use_bin_type=True)
    try:
        msg = decode(payload, kind)
    except MessageRejected:
        return
    assert isinstance(msg, kind)


@pytest.mark.parametrize("kind", MESSAGE_TYPES, ids=lambda k: k.TAG)
def test_seeded_generator_payloads_are_all_handled(kind):
    rejected = 0
    for p in fuzz.payloads(kind, 400, seed=7):
        try:
            decode(p, kind)
        except MessageRejected:
            rejected += 1
    assert rejected >= 300            # the generator makes mostly invalid payloads (and decode says so)


# ----------------------------------------------------------------------------- weights
def _policy(version, incarnation="genuine", **over):
    t = {"w": np.ones((2, 3), np.float32), "b": np.zeros(3, np.float32), "s": np.full((), 0.5, np.float32)}
    t.update(over.pop("tensors", {}))
    return Weights(kind=over.pop("kind", "policy"), version=version, incarnation=incarnation, tensors=t)


def test_weights_checked_against_the_model_and_followed_across_incarnations(zenoh_router):
    pub, sub = Bus(zenoh_router, "w", "learner"), Bus(zenoh_router, "w", "actor")
    try:
        template = {"w": ((2, 3), "float32"), "b": ((3,), "float32"), "s": ((), "float32")}
        source = LatestWeights(sub, keys.policy("w"), "policy", template)
        time.sleep(0.3)
        pub.publish(keys.policy("w"), _policy(1))
        assert wait_for(lambda: source.take_new() is not None)
        bad = [_policy(2**62, tensors={"w": np.ones((3, 2), np.float32)}),          # wrong shape
               _policy(2**62, tensors={"extra": np.ones(1, np.float32)}),           # wrong names
               _policy(2**62, tensors={"b": np.zeros(3, np.float64)}),              # wrong dtype
               _policy(2**62, tensors={"b": np.full(3, np.nan, np.float32)}),       # not finite
               _policy(2**62, kind="potential")]                                     # wrong kind
        for w in bad:
            pub.publish(keys.policy("w"), w)
        assert wait_for(lambda: sub.rejected == len(bad)), sub.rejected
        assert source.take_new() is None and sub.failure is None        # none adopted, nothing broke
        # a well-formed bogus version from another publisher is adopted once, not forever:
        pub.publish(keys.policy("w"), _policy(2**62, incarnation="bogus"))
        assert wait_for(lambda: source._latest.version == 2**62)
        pub.publish(keys.policy("w"), _policy(2))                         # the genuine learner's next
        assert wait_for(lambda: source._latest.version == 2)
        assert source.take_new().incarnation == "genuine"
        pub.publish(keys.policy("w"), _policy(1))                         # older, same incarnation: ignored
        time.sleep(0.3)
        assert source.take_new() is None
    finally:
        pub.close()
        sub.close()


def test_weights_template_matches_what_the_learner_publishes():
    from common.algo.sac import SAC
    from common.algo.sac_nets import Actor

    low, high = -np.ones(4, np.float32), np.ones(4, np.float32)
    sac = SAC(39, 4, low, high, hidden=8, layers=2, device="cpu")
    msg = Weights(kind="policy", version=1, tensors={k: v.numpy() for k, v in sac.policy_state_dict().items()})
    back = decode(encode(msg), Weights)
    from common.protocol.weights import check_weights

    assert check_weights(back, "policy", weights_template(Actor(39, 4, low, high, 8, 2).state_dict())) is None


# ----------------------------------------------------------------------------- learner budget
def test_learner_never_takes_a_step_past_the_budget(tmp_path):
    from common.cores.learner import LearnerCore
    from tests.test_messages import chunk

    cfg = load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.steps=70", "run.method=dense"])
    learner = LearnerCore(cfg, "test")
    obs_dim, act_dim = learner.buffer.obs.shape[1], learner.buffer.action.shape[1]
    for seq in range(4):                                  # 4 chunks of 25 steps against a budget of 70
        c = chunk(n=25, k=1, size=8)
        c = c.model_copy(update={"seq": seq, "obs": np.zeros((25, obs_dim), np.float32),
                                 "next_obs": np.zeros((25, obs_dim), np.float32),
                                 "action": np.zeros((25, act_dim), np.float32),
                                 "next_image": np.zeros((25, 0, 0, 3), np.uint8),
                                 "start_images": np.zeros((1, 0, 0, 3), np.uint8)})
        assert learner.ingest(c) is None
    assert learner.env_steps == 70 and learner.buffer.size == 70
    assert learner.over_budget == 30                        # the 3rd chunk's last 5 rows and the 4th chunk
    assert [p[1] for p in learner.ledger.pending] == [0, 1, 2]     # the 4th never acknowledged: actors wait


# ----------------------------------------------------------------------------- launcher supervision
def _child(tmp_path, code):
    from services.up import Child

    kid = Child("svc", [sys.executable, "-c", f"import sys; print('x FATAL crashed: Boom: bad'); sys.exit({code})"],
                tmp_path / "svc.log")
    kid.start({})
    kid.proc.wait()
    return kid


def test_restarts_are_counted_by_cause(tmp_path):
    from services.up import MAX_RESTARTS, _supervise

    kid = _child(tmp_path, EXIT_OK)                     # exit 0 after a stop request: not a crash
    assert _supervise(kid, {}, own_router=True) is None and kid.restarts == 0 and kid.clean_exits == 1
    kid.proc.wait()
    config = _supervise(_child(tmp_path, EXIT_CONFIG), {}, own_router=True)     # never restarted
    assert config.status == "failed" and "cannot run with this config" in config.reason
    lost = _supervise(_child(tmp_path, EXIT_ROUTER_LOST), {}, own_router=False)
    assert lost.status == "failed" and lost.reason.startswith("router lost")
    kid = _child(tmp_path, EXIT_CRASH)
    for i in range(MAX_RESTARTS):
        assert _supervise(kid, {}, own_router=True) is None and kid.restarts == i + 1
        kid.proc.wait()
    last = _supervise(kid, {}, own_router=True)
    assert last.child is kid and last.reason == "svc failed 4 times (crashed), last: crashed: Boom: bad"


def test_check_outcome_fails_a_labelled_run_without_labels():
    from common.cores.launcher import check_outcome

    cfg = load_config("smoke")
    good = {"env_steps": 2000, "updates": 800, "policy_version": 5, "labels": 60, "potential_version": 6,
            "relabelled_version": 6, "evaluations": 3}
    assert check_outcome(cfg, good) == []
    problems = check_outcome(cfg, {**good, "labels": 0, "potential_version": 0, "relabelled_version": 0})
    assert any("no labels" in p for p in problems) and any("no potential" in p for p in problems)
    assert check_outcome(cfg, {**good, "relabelled_version": 0}) == [
        "the learner never adopted a potential: its rewards were never shaped"]
    assert any("no evaluation" in p for p in check_outcome(cfg, {**good, "evaluations": 0}))
    assert check_outcome(load_config("smoke", overrides=["run.method=dense"]),
                         {**good, "labels": 0, "potential_version": 0, "relabelled_version": 0}) == []


# ----------------------------------------------------------------------------- service exit codes
# the labeler: every service's exit path is service_main's, and the (oracle) labeler starts in a fraction
# of the time of one that imports torch and builds a simulator
@pytest.mark.parametrize("fault,code", [("labeler:start", EXIT_CRASH), ("labeler:start:config", EXIT_CONFIG)])
def test_a_service_that_raises_exits_non_zero_with_a_fatal_line(fault, code, tmp_path):
    env = dict(os.environ, PBRS_FAULT=fault, MUJOCO_GL="egl")
    proc = subprocess.run([sys.executable, "-m", "services.labeler", "--profile", "smoke",
                           f"run.runs_dir={tmp_path}"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == code, proc.stderr[-2000:]
    assert "FATAL" in proc.stderr and "injected" in proc.stderr


@pytest.mark.slow
def test_a_service_whose_launcher_never_appears_exits_orphaned(zenoh_router, tmp_path):
    """A service started by hand for a run that has no launcher stops by itself (the labeler: the same
    Bus watch as every service's, without torch and a simulator to start)."""
    proc = subprocess.run([sys.executable, "-m", "services.labeler", "--profile", "smoke", "run.name=nobody",
                           f"run.runs_dir={tmp_path}", f"zenoh.connect={zenoh_router.connect}",
                           "run.launcher_grace_s=1"], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, MUJOCO_GL="egl"))
    assert proc.returncode == EXIT_ORPHANED, proc.stderr[-2000:]
    assert "launcher gone" in proc.stderr


# ----------------------------------------------------------------------------- config before start
def test_preference_model_arithmetic_agrees_with_torch():
    p = load_config("paper").potential
    for size in range(16, 80):
        try:
            build_preference_model(size, p.kernels, p.channels, p.strides, "cnn")
            built = True
        except ValueError:
            built = False
        assert built == (preference_model_problem(size, p) is None), size
    torch.manual_seed(0)


@pytest.mark.parametrize("override,expect", [
    ("run.stepz=100", "did you mean 'steps'"),
    ("sacc.batch_size=4", "unknown section 'sacc'; did you mean 'sac'"),
    ("env.image_size=32", "too small for the preference CNN"),
    ("sac.batch_size=5000", "sac.batch_size 5000 > sac.replay_capacity 1500"),
])
def test_config_errors_are_found_before_any_service_starts(override, expect, tmp_path, capsys):
    from services import up

    with pytest.raises(ConfigError, match=expect):
        load_config("smoke", overrides=[override])
    with pytest.raises(SystemExit) as exit_:
        up.main(["--profile", "smoke", "run.name=bad", f"run.runs_dir={tmp_path}", override])
    assert exit_.value.code == EXIT_CONFIG and expect in capsys.readouterr().err
    assert not (tmp_path / "bad").exists()                 # nothing started, nothing written


def test_the_launcher_command_exits_with_the_config_error_code(tmp_path):
    """The same through the real command line, once (the cases above run in this process)."""
    proc = subprocess.run([sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=bad",
                           f"run.runs_dir={tmp_path}", "run.stepz=100"], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == EXIT_CONFIG and "did you mean 'steps'" in proc.stderr, proc.stderr
    assert not (tmp_path / "bad").exists()


@pytest.mark.slow
def test_a_run_whose_router_cannot_start_says_why_at_once(tmp_path):
    """The router ends with a config error before it listens: the launcher says so, naming the router's
    own reason, and exits with the config code — not a traceback after waiting for it."""
    env = dict(os.environ, PBRS_FAULT="router:start:config", MUJOCO_GL="egl")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=norouter",
                           f"run.runs_dir={tmp_path}", f"zenoh.router_listen=[tcp/127.0.0.1:{free_port()}]"],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == EXIT_CONFIG, proc.stderr[-2000:]
    assert "the run's Zenoh router exited (code 2) before it listened" in proc.stderr
    assert "injected config error" in proc.stderr and "Traceback" not in proc.stderr
    assert time.monotonic() - t0 < 25           # not the 30 s wait for a router that is gone


def test_dry_run_prints_config_and_services_and_starts_nothing(tmp_path, capsys):
    from services import up

    assert up.main(["--profile", "smoke", "run.name=dry", f"run.runs_dir={tmp_path}", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "image_size: 48" in out
    for service in ("router", "labeler", "potential_trainer", "learner", "evaluator", "actor-0", "actor-1"):
        assert f"#   {service} " in out
    assert not (tmp_path / "dry").exists()


# ----------------------------------------------------------------------------- at-least-once chunks
def test_a_chunk_arriving_after_a_later_one_is_taken_not_dropped():
    """Chunk 0 sent before the learner subscribed arrives again after chunk 1: it was once dropped
    as a duplicate (and acknowledged with chunk 1), so 25 acknowledged steps were lost."""
    from common.protocol.delivery import FirstDelivery, SeqSet
    from tests.test_messages import chunk

    d = FirstDelivery()
    c0, c1 = chunk(), chunk().model_copy(update={"seq": 5})
    c0 = c0.model_copy(update={"seq": 4, "first_unacked": 4})
    c1 = c1.model_copy(update={"first_unacked": 4})
    assert d.is_new(c1) and d.is_new(c0) and not d.is_new(c0) and d.duplicates == 1
    acked = SeqSet()
    assert acked.add(1) and acked.low == -1          # 0 not trained yet: nothing acknowledged
    assert acked.add(0) and acked.low == 1
    restarted = SeqSet()                               # a receiver that starts mid-stream
    assert restarted.add(7, floor=7) and restarted.low == 7
    assert not restarted.add(3, floor=7)               # below the sender's floor: taken long ago


def test_chunk_rows_split_keeps_each_episode_start_image_with_its_row():
    from tests.test_messages import chunk

    c = chunk(n=6, k=1, size=8)
    c = c.model_copy(update={"episode_start": np.array([1, 0, 0, 1, 0, 0], bool),
                             "start_images": np.stack([np.zeros((8, 8, 3), np.uint8), np.ones((8, 8, 3), np.uint8)]),
                             "start_truth": np.array([[0, 0], [1, 1]], np.float32)})
    head, tail = c.rows(0, 3), c.rows(3)
    assert head.steps == 3 and tail.steps == 3 and c.rows(0, 99) is c
    assert head.start_images.shape[0] == 1 and head.start_images.max() == 0
    assert tail.start_images.shape[0] == 1 and tail.start_images.min() == 1 and tail.start_truth[0, 0] == 1
    assert decode(encode(tail), type(c)).steps == 3          # still a valid message


def test_label_noise_follows_the_run_seed_unless_set():
    assert load_config("smoke", overrides=["run.seed=3"]).labeler.seed == 3
    assert load_config("smoke", overrides=["run.seed=3", "labeler.seed=9"]).labeler.seed == 9


def test_a_trainer_whose_labeler_refuses_its_requests_fails_instead_of_waiting_forever():
    import threading

    from common.runtime import EXIT_CONFIG, ServiceFailure
    from services.potential_trainer import MAX_REFUSED, query_labels

    class RefusingBus:
        stop = threading.Event()
        last_error = None
        asked = 0

        def should_stop(self):
            return False

        def request(self, *a, **k):
            self.asked += 1
            self.last_error = "label_request: env_step: Extra inputs are not permitted (1 errors)"
            return None

        def reject(self, *a):
            pass

    bus = RefusingBus()
    bus.stop.wait = lambda s: None                       # no back-off sleeps in the test
    cfg = load_config("smoke")
    with pytest.raises(ServiceFailure, match="refuses this run's label requests") as e:
        query_labels(bus, cfg, None, labelers={"x"})
    assert e.value.code == EXIT_CONFIG and bus.asked == MAX_REFUSED
