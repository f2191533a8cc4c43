"""A run never lies, whole-system: a failing service fails the run, a killed launcher leaves
nothing behind, a lost router is reported, every malformed message is counted, and `make down`
stops exactly what it is asked to."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from common.bus.transport import zenoh_config
from common.config import ZenohSettings
from common.protocol import keys
from common.protocol.messages import (
    Control,
    Credit,
    LabelRequest,
    MessageRejected,
    Metrics,
    TransitionChunk,
    Weights,
    decode,
    encode,
)
from common.runtime import EXIT_ROUTER_LOST
from services.down import alive as _alive
from tests import fuzz
from tests.conftest import free_port
from tests.conftest import metric_values as _metric
from tests.conftest import run_pids as _pids
from tests.conftest import wait_for as _wait_for


def _wait(pred, timeout):
    return _wait_for(pred, timeout, every=0.25)

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.system
ENV = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))


def _up(tmp_path, run, *overrides, env=None, profile="smoke", endpoint=None, own_router=True):
    endpoint = endpoint or f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "services.up", "--profile", profile, f"run.name={run}", f"run.runs_dir={tmp_path}",
           f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]", f"labeler.name={run}",
           f"zenoh.start_router={str(own_router).lower()}", *overrides]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env or ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    return proc, endpoint


def _finish(proc, timeout):
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
        pytest.fail(f"launcher still running after {timeout}s:\n{out[-3000:]}")
    return out


# ----------------------------------------------------------------------------- fail fast
@pytest.mark.parametrize("fault,method,service", [
    ("potential_trainer:start", "vlm-pbrs", "potential_trainer"),     # at start-up, restarts exhausted
    ("learner:loop", "dense", "learner"),                             # inside its loop
    ("evaluator:start:config", "dense", "evaluator"),                 # a config error: no restart at all
])
def test_a_failing_service_fails_the_run_within_seconds(tmp_path, fault, method, service):
    t0 = time.monotonic()
    proc, _ = _up(tmp_path, "fail", f"run.method={method}", "run.steps=100000", env=dict(ENV, PBRS_FAULT=fault))
    out = _finish(proc, 240)
    took = time.monotonic() - t0
    assert proc.returncode == 1, out[-3000:]
    s = json.loads((tmp_path / "fail" / "summary.json").read_text())
    assert s["status"] == "failed" and service in s["reason"] and "injected" in s["reason"], s
    assert "last lines of" in out and "FATAL" in out               # the service's log tail was printed
    if fault.endswith(":config"):
        assert s["restarts"] == {} and "cannot run with this config" in s["reason"]
    else:
        assert s["restarts"] == {service: 3}
    print(f"{fault}: launcher exit {proc.returncode} after {took:.1f}s; reason: {s['reason']}")


# ----------------------------------------------------------------------------- no orphans
def _cpu_burners(n: int) -> list[subprocess.Popen]:
    """``n`` processes that each keep a core busy, at the run's own priority (a loaded shared machine)."""
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def test_launcher_killed_leaves_no_service_and_no_step_past_the_budget(tmp_path):
    # Killed when the learner's own credit (watched live here) says 200 steps are left: its
    # services step on for the seconds until they notice, past the budget if nothing held it.
    # The kill lands on a machine loaded to twice its cores (burners started just before it, as a
    # shared machine can be at any moment): every service must still be gone within grace + 10 s.
    budget, grace = 1500, 3
    proc, endpoint = _up(tmp_path, "orphans", "run.method=dense", f"run.steps={budget}",
                         f"run.launcher_grace_s={grace}", "zenoh.auth=none")   # the test's own session watches the Credit
    run_dir = tmp_path / "orphans"
    session = zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint])))
    credited = []
    sub = session.declare_subscriber(keys.credit("orphans"),
                                     lambda s: credited.append(decode(s.payload.to_bytes(), Credit).env_steps))
    burners: list[subprocess.Popen] = []
    try:
        assert _wait(lambda: credited and credited[-1] >= budget - 300, 240), credited[-3:]
        burners = _cpu_burners(2 * (os.cpu_count() or 1))
        assert _wait(lambda: credited[-1] >= budget - 200, 120), credited[-3:]
        pids = {k: v for k, v in _pids(run_dir).items() if k != "launcher"}
        assert len(pids) == 5, pids                     # router, learner, evaluator, 2 actors
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        t_kill = time.monotonic()
        assert _wait(lambda: not any(_alive(p) for p in pids.values()), grace + 10), \
            {k: p for k, p in pids.items() if _alive(p)}
        gone_after = time.monotonic() - t_kill
        load = os.getloadavg()[0]
    finally:
        for b in burners:
            b.kill()
            b.wait()
        del sub
        session.close()
        for p in _pids(run_dir).values():
            if _alive(p):
                os.kill(p, signal.SIGKILL)
    logs = {p.stem: p.read_text() for p in (run_dir / "logs").glob("*.log")}
    for name in ("learner", "evaluator", "actor-0", "actor-1"):
        assert "launcher gone" in logs[name], logs[name][-1500:]
    learner_steps = int(logs["learner"].rsplit("stopping: ", 1)[1].split(" env steps")[0])
    assert learner_steps <= budget                       # trained on nothing past the budget
    actor_steps = [int(logs[a].rsplit("stopping after ", 1)[1].split()[0]) for a in ("actor-0", "actor-1")]
    # what actors may step beyond the budget before they block: each its unacknowledged chunks
    # (actors × max_unacked_chunks × chunk_steps), plus the rest of the chunk that crossed it
    slack = 2 * 2 * 25 + 25
    assert sum(actor_steps) <= budget + slack, actor_steps
    assert max(_metric(run_dir / "metrics.csv", "learner", "learner/env_steps"), default=0) <= budget
    print(f"all {len(pids)} services gone {gone_after:.1f}s after SIGKILL of the launcher, with "
          f"{len(burners)} CPU burners (load {load:.1f}); learner stopped at "
          f"{learner_steps}/{budget} env steps, actors took {actor_steps}")


# ----------------------------------------------------------------------------- router loss
@pytest.mark.long
def test_a_run_that_loses_its_router_says_so_and_exits(tmp_path):
    """Run B on run A's router (warned at start); A ends, B's services and launcher fail 'router lost'."""
    a, endpoint = _up(tmp_path, "owner", "run.method=dense", "run.steps=700", "zenoh.auth=none")
    assert _wait(lambda: (tmp_path / "owner" / "metrics.csv").exists(), 120)
    b, _ = _up(tmp_path, "dependent", "run.method=dense", "run.steps=100000", "zenoh.router_timeout_s=4",
               "zenoh.auth=none", endpoint=endpoint, own_router=False)
    out_a = _finish(a, 240)
    assert a.returncode == 0, out_a[-3000:]
    t_end = time.monotonic()
    out_b = _finish(b, 120)
    took = time.monotonic() - t_end
    assert b.returncode == 1, out_b[-3000:]
    assert "uses the router of run owner" in out_b
    assert "ROUTER LOST" in out_b                        # the progress line showed it
    s = json.loads((tmp_path / "dependent" / "summary.json").read_text())
    assert s["status"] == "failed" and "router lost" in s["reason"], s
    logs = {p.stem: p.read_text() for p in (tmp_path / "dependent" / "logs").glob("*.log")}
    for name in ("learner", "evaluator", "actor-0", "actor-1"):   # lost it, or never reached it (A ended first)
        assert "lost the Zenoh router" in logs[name] or "no Zenoh router at" in logs[name], logs[name][-1500:]
        # each said so itself, or stopped when its launcher (which lost the router too) asked: none was killed
        assert s["exit_codes"][name] in (EXIT_ROUTER_LOST, 0), s["exit_codes"]
    assert took < 60
    print(f"run B stopped {took:.1f}s after run A ended; reason: {s['reason']}; exit codes {s['exit_codes']}")


# ----------------------------------------------------------------------------- fuzz
# Who takes what on each key in a smoke vlm-pbrs run with two actors: each invalid payload is
# rejected (and counted) once by every receiver (credit: both actors, the trainer, the launcher).
RECEIVERS = {"transitions": 2, "credit": 4, "policy": 2, "eval": 1, "potential": 1, "metrics": 1, "control": 6}


@pytest.mark.long
def test_fuzzed_messages_on_every_key_are_all_counted_and_the_run_finishes_ok(tmp_path):
    run, budget = "fuzz", 6000
    proc, endpoint = _up(tmp_path, run, f"run.steps={budget}", "zenoh.auth=none")   # the fuzzer's raw session
    run_dir = tmp_path / run
    session = zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint])))
    block = zenoh.CongestionControl.BLOCK
    targets = [("transitions", keys.transitions(run, "fuzzer"), TransitionChunk),
               ("credit", keys.credit(run), Credit), ("policy", keys.policy(run), Weights),
               ("eval", keys.eval_policy(run), Weights),
               ("potential", keys.potential(run), Weights), ("metrics", keys.metrics(run, "fuzzer"), Metrics),
               ("control", keys.control(run), Control)]
    expected, sent, skipped = 0, 0, 0
    try:
        assert _wait(lambda: any(v >= 1 for v in _metric(run_dir / "metrics.csv", "learner", "potential/version")),
                     240), "the run made no progress before the fuzz"
        # well-formed weights with wrong shapes and a huge version: decoded, then refused by the receiver
        for name, key, kind in (("policy", keys.policy(run), "policy"), ("eval", keys.eval_policy(run), "policy"),
                                ("potential", keys.potential(run), "potential")):
            w = Weights(kind=kind, version=2**62, incarnation="intruder", tensors={"x": np.zeros(3, np.float32)})
            session.put(key, encode(w), congestion_control=block)
            expected += RECEIVERS[name]
            sent += 1
        # malformed label queries: the labeler answers each with an error reply
        errors = queries = 0
        for payload in fuzz.payloads(LabelRequest, 300, seed=99, run=run):
            try:
                decode(payload, LabelRequest)
                continue
            except MessageRejected:
                pass
            replies = list(session.get(keys.labeler_queries(run), payload=payload, timeout=5.0))
            errors += sum(r.ok is None for r in replies)
            expected += 1
            sent += 1
            queries += 1
        for i, (name, key, kind) in enumerate(targets):
            for payload in fuzz.payloads(kind, 1800, seed=100 + i, run=run):
                try:
                    decode(payload, kind)
                    skipped += 1                       # valid after all: not sent (a valid stop would stop the run)
                    continue
                except MessageRejected:
                    pass
                session.put(key, payload, congestion_control=block)
                expected += RECEIVERS[name]
                sent += 1
        steps = max(_metric(run_dir / "metrics.csv", "learner", "learner/env_steps"))
        assert proc.poll() is None and steps < budget, "the run ended before the fuzz was done: counts would be partial"
    finally:
        session.close()
    out = _finish(proc, 400)
    assert proc.returncode == 0, out[-3000:]
    s = json.loads((run_dir / "summary.json").read_text())
    assert sent >= 10_000, sent
    assert errors == queries, (errors, queries)
    logs = {p.stem: p.read_text() for p in (run_dir / "logs").glob("*.log")}
    tracebacks = {k: v.count("Traceback") for k, v in logs.items() if "Traceback" in v}
    assert tracebacks == {}, tracebacks
    assert s["status"] == "ok" and s["restarts"] == {}, s
    assert s["messages_rejected"] == expected, (s["messages_rejected"], expected)
    # the genuine policy is followed again after the intruder's huge version
    assert max(_metric(run_dir / "metrics.csv", "actor-0", "actors/policy_version")[-1:]) < 2**62
    print(f"fuzz: {sent} invalid payloads sent ({skipped} generated ones were valid and not sent), "
          f"{expected} rejections expected, {s['messages_rejected']:.0f} counted, {errors} error replies")


# ----------------------------------------------------------------------------- make down
def _fake_service(cwd: Path, port: int) -> subprocess.Popen:
    """A real service process (a standalone router) with the given working directory."""
    return subprocess.Popen([sys.executable, "-m", "services.router", "--profile", "smoke",
                             "--listen", f"tcp/127.0.0.1:{port}"], cwd=cwd, env=dict(ENV, PYTHONPATH=str(ROOT)),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def test_make_down_stops_one_run_and_never_another_checkout(tmp_path):
    """Two "checkouts" (working directories): `down` in one never touches the other's processes."""
    here, other = tmp_path / "here", tmp_path / "other"
    runs = here / "runs"
    for d in (here, other):
        d.mkdir()
    procs = {"a": _fake_service(here, free_port()), "b": _fake_service(here, free_port()),
             "other": _fake_service(other, free_port())}

    def down(*args):
        return subprocess.run([sys.executable, "-m", "services.down", *args], cwd=here, capture_output=True,
                              text=True, timeout=60, env=dict(ENV, PYTHONPATH=str(ROOT)))
    try:
        time.sleep(1.0)
        for run in ("a", "b"):
            (runs / run).mkdir(parents=True)
            # run b's file also lists the other checkout's process: it must be left alone
            extra = f"router-x {procs['other'].pid}\n" if run == "b" else ""
            (runs / run / "pids").write_text(f"router {procs[run].pid}\n{extra}")
        res = down("--run", "a")
        assert res.returncode == 0, res.stdout + res.stderr
        assert f"pid {procs['a'].pid}" in res.stdout and "stopped 1 of 1" in res.stdout, res.stdout
        assert procs["a"].wait(10) is not None
        assert procs["b"].poll() is None and procs["other"].poll() is None
        res = down()                                   # every run of this checkout
        assert f"pid {procs['b'].pid}" in res.stdout and str(procs["other"].pid) not in res.stdout, res.stdout
        assert procs["b"].wait(10) is not None and procs["other"].poll() is None
        res = down("--run", "nope")
        assert res.returncode == 1 and "no run 'nope'" in res.stdout
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
            p.wait()


# ----------------------------------------------------------------------------- secure by default
def test_a_default_run_refuses_a_session_without_credentials(tmp_path):
    """No credentials option: the run makes the checkout's own (runs_dir/.credentials, private) and its router
    admits only their users — a raw session of another process on this machine cannot join at all, so it can
    neither read transitions nor publish a policy."""
    proc, endpoint = _up(tmp_path, "closed", "run.method=dense", "run.steps=100000")
    run_dir = tmp_path / "closed"
    try:
        assert _wait(lambda: len(_pids(run_dir)) >= 6, 120), _pids(run_dir)
        folder = tmp_path / ".credentials"
        assert (folder / "actor-0.json").exists() and oct(folder.stat().st_mode & 0o777) == "0o700"
        assert oct((folder / "learner.json").stat().st_mode & 0o777) == "0o600"
        conf = zenoh_config(ZenohSettings(connect=[endpoint], start_router=False))
        conf.insert_json5("connect/timeout_ms", "5000")
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(conf)
        config = (run_dir / "config.yaml").read_text()
        assert f"credentials: {folder.resolve()}" in config        # the services log in with them
    finally:
        proc.send_signal(signal.SIGTERM)
        out = _finish(proc, 60)
    assert proc.returncode == 130, out[-2000:]
    assert "zenoh.auth=none" not in out and f"credentials {folder.resolve()} + access control" in out


# ----------------------------------------------------------------------------- stop signals, a full disk
def _services_gone(pids: dict[str, int], timeout: float) -> dict[str, int]:
    """The run's processes still alive after ``timeout`` seconds (killed then, so nothing outlives a test)."""
    _wait(lambda: not any(_alive(p) for p in pids.values()), timeout)
    left = {k: p for k, p in pids.items() if _alive(p)}
    for p in left.values():
        os.kill(p, signal.SIGKILL)
    return left


@pytest.mark.parametrize("signals", [1, 2])
def test_sigterm_to_the_launcher_always_ends_the_run_with_its_summary(tmp_path, signals):
    """Once: a clean stop (status interrupted, exit 130) within the services' grace; twice in a row: the
    second kills the services at once. Both: summary.json written, no process of the run left."""
    from services.up import SERVICE_GRACE_S

    proc, _ = _up(tmp_path, "term", "run.method=vlm-pbrs", "run.steps=100000", "run.report_every_s=1")
    run_dir = tmp_path / "term"
    assert _wait(lambda: len(_pids(run_dir)) >= 7, 120), _pids(run_dir)   # launcher, router, 5 services
    pids = _pids(run_dir)
    time.sleep(np.random.default_rng(signals).uniform(1.0, 4.0))          # a moment of _watch
    t0 = time.monotonic()
    for i in range(signals):
        proc.send_signal(signal.SIGTERM)
        if i + 1 < signals:
            time.sleep(0.3)        # two at once are one pending signal to the kernel
    out = _finish(proc, SERVICE_GRACE_S + 30)
    took = time.monotonic() - t0
    assert proc.returncode == 130, out[-3000:]
    assert took < SERVICE_GRACE_S + 15, took
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["status"] == "interrupted", s
    assert _services_gone(pids, 10) == {}
    if signals == 2:
        assert "second SIGTERM: killing the services now" in out
    print(f"{signals} SIGTERM: launcher exit {proc.returncode} {took:.1f}s after the signal")


@pytest.fixture
def small_disk(tmp_path):
    """A 48 MiB tmpfs mounted for the test (root only; skipped where mounting is impossible)."""
    where = tmp_path / "disk"
    where.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=48m", "tmpfs", str(where)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({r.stderr.strip() or r.returncode}): the full-disk test needs root")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


def _until_the_disk_fails(proc, run_dir: Path, fail, ready) -> tuple[str, dict[str, int], float]:
    """Once the run has a potential version (and ``ready()``), ``fail()`` its disk; the launcher's output, the
    run's processes as they were, and the seconds the launcher took to end after it."""
    try:
        ok = _wait(lambda: proc.poll() is not None or (run_dir / "metrics.csv").exists() and
              _metric(run_dir / "metrics.csv", "potential_trainer", "potential/version") and ready(), 240)
        if proc.poll() is not None:          # it ended before its disk failed: say how, at once
            pytest.fail(f"the launcher exited {proc.returncode} before the disk failed:\n{_finish(proc, 5)[-3000:]}")
        assert ok, "no potential version within 240 s"
        pids = _pids(run_dir)
        fail()
        t0 = time.monotonic()
        out = _finish(proc, 60)
    finally:
        if proc.poll() is None:
            proc.kill()
    return out, pids, time.monotonic() - t0


def _summary_or_its_fallback(run_dir: Path, out: str) -> dict:
    summary = run_dir / "summary.json"
    if not summary.exists() or not summary.read_text():         # then a fallback it names
        assert "summary.json could not be written in " in out, out[-3000:]
        summary = Path(out.split("summary.json could not be written in ")[1].split(": written to ")[1].split()[0])
    return json.loads(summary.read_text())


@pytest.mark.long          # ~30 s each, with the read-only disk and the second labeler: make test-long
@pytest.mark.parametrize("replay", ["memory", "disk"])
def test_a_full_disk_fails_the_run_within_a_minute_with_its_summary(tmp_path, small_disk, replay):
    """With the replay on disk its memory-mapped files are sparse: the learner meets the full disk as a SIGBUS,
    which must read as "disk full" with the store's path, never as a crash to restart. 20k steps: the preflight
    refuses a run that would write more than the 48 MiB (100k: 119–137 MB), so this one fits and the filler
    fills the disk under it."""
    proc, _ = _up(small_disk, "full", "run.method=vlm-pbrs", "run.steps=20000", f"sac.replay_storage={replay}",
                  *(["run.report_every_s=1"] if replay == "memory" else ["run.report_every_s=20"]))
    run_dir = small_disk / "full"

    def fill() -> None:
        with open(small_disk / "filler", "wb") as f:        # the disk fills up
            try:
                while True:
                    f.write(b"\0" * 2**20)
            except OSError:
                pass
    out, pids, took = _until_the_disk_fails(proc, run_dir, fill, lambda: True)
    assert proc.returncode == 5, out[-3000:]                  # EXIT_DISK
    assert "disk full" in out and str(run_dir) in out, out[-3000:]
    s = _summary_or_its_fallback(run_dir, out)
    assert s["status"] == "failed" and "disk full" in s["reason"], s
    assert _services_gone(pids, 10) == {}
    assert s["restarts"] == {}                                  # no restart loop on a full disk
    print(f"disk full: launcher exit {proc.returncode} {took:.1f}s after the disk filled; reason: {s['reason']}")


@pytest.fixture
def ext4_disk(tmp_path):
    """A 160 MiB ext4 on a loop device, mounted errors=remount-ro, and how to make it fail as a disk does:
    ``fail()`` writes to ext4's ``trigger_fs_error``, which aborts the journal and turns the filesystem
    read-only under every open file (root only; skipped where loop mounts or that switch are missing)."""
    image, where = tmp_path / "ext4.img", tmp_path / "disk"
    where.mkdir()
    with open(image, "wb") as f:
        f.truncate(160 * 2**20)
    steps = [["mkfs.ext4", "-q", "-F", str(image)], ["mount", "-o", "loop,errors=remount-ro", str(image), str(where)]]
    for cmd in steps:
        try:
            r = subprocess.run(cmd, capture_output=True, text=True)
        except FileNotFoundError as e:
            pytest.skip(f"{cmd[0]} is missing ({e}): the read-only disk test needs it")
        if r.returncode != 0:
            pytest.skip(f"{' '.join(cmd[:2])} failed ({r.stderr.strip() or r.returncode}): the read-only disk test "
                        "needs root and loop devices")
    source = subprocess.run(["findmnt", "-n", "-o", "SOURCE", str(where)], capture_output=True, text=True).stdout
    switch = Path("/sys/fs/ext4") / Path(source.strip()).name / "trigger_fs_error"
    if not switch.exists():
        subprocess.run(["umount", "-l", str(where)], capture_output=True)
        pytest.skip(f"{switch} is missing: this kernel cannot be told to fail the filesystem")

    def fail() -> None:
        switch.write_text("the test's disk error\n")

    def remount() -> None:
        """Unmounted and mounted again (its journal replayed, as at the next boot): what is on the disk now,
        not in the page cache."""
        for cmd in (["umount", str(where)], ["mount", "-o", "loop", str(image), str(where)]):
            r = subprocess.run(cmd, capture_output=True, text=True)
            assert r.returncode == 0, f"{' '.join(cmd)}: {r.stderr}"

    try:
        yield where, fail, remount
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.mark.long
def test_a_disk_gone_read_only_fails_the_run_within_a_minute_and_keeps_what_was_saved(tmp_path, ext4_disk):
    """The disk errors mid-run and the kernel remounts it read-only (errors=remount-ro): the run exits non-zero
    within 60 s, saying read-only and naming the path, with its summary (or the fallback it names), no
    service left and no restart loop; what it saved before is whole once the disk is readable again."""
    disk, fail, remount = ext4_disk
    proc, _ = _up(disk, "ro", "run.method=vlm-pbrs", "run.steps=100000", "run.report_every_s=1",
                  "run.checkpoint_every_steps=400")
    run_dir = disk / "ro"
    out, pids, took = _until_the_disk_fails(proc, run_dir, fail,
                                            lambda: list((run_dir / "checkpoints").glob("learner*.pt")))
    assert proc.returncode != 0, out[-3000:]
    assert "read-only" in out and str(run_dir) in out, out[-3000:]
    s = _summary_or_its_fallback(run_dir, out)
    assert s["status"] == "failed" and "read-only" in s["reason"] and str(run_dir) in s["reason"], s
    assert "MiB free" not in s["reason"], s["reason"]           # the free space says nothing of a read-only disk
    assert _services_gone(pids, 10) == {}
    assert s["restarts"] == {}                                  # no restart loop on a read-only disk
    remount()
    import torch

    saved = [p for p in run_dir.rglob("*") if p.is_file() and p.suffix in (".pt", ".npz")]
    assert saved and not [p for p in saved if p.stat().st_size == 0], saved
    for p in saved:                  # whole: each loads (each was flushed before its rename)
        torch.load(p, weights_only=False) if p.suffix == ".pt" else np.load(p).close()
    print(f"read-only: launcher exit {proc.returncode} {took:.1f}s after the disk failed; reason: {s['reason']}")


@pytest.mark.long
def test_a_second_labeler_under_the_runs_labeler_name_is_named_in_its_problems(tmp_path):
    proc, endpoint = _up(tmp_path, "twolab", "run.method=vlm-pbrs", "run.steps=1500", "run.report_every_s=1")
    run_dir = tmp_path / "twolab"
    second = None
    try:
        assert _wait(lambda: "labeler" in _pids(run_dir), 120)
        second = subprocess.Popen([sys.executable, "-m", "services.labeler", "--profile", "smoke",
                                   f"zenoh.connect=[{endpoint}]", "zenoh.start_router=false", "labeler.name=twolab",
                                   f"zenoh.credentials={tmp_path / '.credentials'}",    # the run's own labeler role
                                   "run.name=twolab", "run.follow_launcher=false"],
                                  cwd=ROOT, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        out = _finish(proc, 300)
    finally:
        if second is not None:
            second.kill()
            second.wait()
    assert proc.returncode == 1, out[-3000:]
    s = json.loads((run_dir / "summary.json").read_text())
    assert s["labelers_most"] == 2 and s["status"] == "failed", s
    assert any("2 labelers answered under the name 'twolab'" in p for p in s["problems"]), s["problems"]
    assert "2 LABELERS ANSWER UNDER ONE NAME" in out


@pytest.mark.long          # a run, then its resume: ~70 s each, with make test-long's killed and resumed runs
@pytest.mark.parametrize("which", ["learner", "potential"])
def test_a_resume_from_an_empty_checkpoint_goes_on_from_the_one_before_or_fails_naming_it(tmp_path, which):
    """A checkpoint emptied by a fault outside the run (saves are flushed before their rename, so a run never
    leaves one). The learner's keeps the one before it: the resume goes on from that one, says so in its resume
    line and ends ok. r_ψ's has none: resuming fails at once with exit 2, the launcher's output and summary name
    the file, and no service restarts it over and over. No EOFError traceback is what the user reads."""
    from common.run_dir import RunDir

    first, _ = _up(tmp_path, "cut", "run.method=vlm-pbrs", "run.steps=600", "run.checkpoint_every_steps=200")
    out = _finish(first, 300)
    assert first.returncode == 0, out[-3000:]
    ckpt = getattr(RunDir(tmp_path / "cut"), f"{which}_checkpoint")
    assert ckpt.stat().st_size > 0
    ckpt.write_bytes(b"")                                 # what a disk fault outside the run leaves
    again, _ = _up(tmp_path, "cut", "run.method=vlm-pbrs", "run.steps=1200", "run.checkpoint_every_steps=200")
    out = _finish(again, 300)
    assert "EOFError" not in out and "Traceback" not in out, out[-3000:]
    s = json.loads((tmp_path / "cut" / "summary.json").read_text())
    if which == "learner":
        assert again.returncode == 0 and s["status"] == "ok" and s["env_steps"] == 1200, out[-3000:]
        assert "SAC from the previous checkpoint, learner.pt was unreadable" in out, out[-3000:]
        log = RunDir(tmp_path / "cut").log("learner").read_text()
        assert f"{ckpt} is empty (0 bytes" in log and "learner.prev.pt" in log, log[-3000:]
        return
    assert again.returncode != 0, out[-3000:]
    assert f"{ckpt} is empty (0 bytes" in out, out[-3000:]
    assert s["status"] == "failed" and str(ckpt) in s["reason"], s
    assert s["restarts"] == {}, s                         # exit 2: a restart cannot help


def test_a_launcher_whose_output_loses_its_reader_still_runs_to_its_end(tmp_path):
    """``make up | head``: the pipe closes after a few lines. The launcher once raised on its next print,
    left its services running and waited for ever on Zenoh's threads (a SIGTERM then did nothing); now it
    goes quiet and the run ends as it would have, with its summary and no process left."""
    proc, _ = _up(tmp_path, "head", "run.method=dense", "run.steps=1000", "run.report_every_s=1")
    for _ in range(6):                                # what `head -6` reads, then its end of the pipe closes
        proc.stdout.readline()
    proc.stdout.close()
    pids = _pids(tmp_path / "head")                   # written before the first progress line
    assert pids, "no pids file"
    try:
        proc.wait(timeout=300)
    except subprocess.TimeoutExpired:
        proc.kill()
        pytest.fail("the launcher did not end after its output's reader went away")
    s = json.loads((tmp_path / "head" / "summary.json").read_text())
    assert proc.returncode == 0 and s["status"] == "ok" and s["env_steps"] >= 1000, s
    assert _services_gone(pids, 10) == {}
