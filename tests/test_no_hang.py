"""Nothing hangs and nothing is lost to a fault (issue #25): stop signals that cannot deadlock and
escalate, files written so that a full or failed disk leaves the old one whole, an unreadable file
named instead of an EOFError, a full disk told from other errors, an absent VLM server found before
the run starts, a labeler that stays silent failing the round, the router's endpoints kept in step."""

import errno
import os
import random
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common.config import ConfigError, load_config, router_mismatch
from common.durable import UnreadableFile, disk_problem, read_checked, save_atomic, write_atomic
from common.runtime import EXIT_CONFIG, EXIT_DISK, EXIT_INTERRUPTED, EXIT_SILENT, ServiceFailure, exit_code_for
from tests.conftest import free_port

ROOT = Path(__file__).resolve().parent.parent

# A main thread that spins in stop.wait(0): the launcher's pattern at its tightest. With the old handler
# (stop.set() in the handler itself) a SIGTERM hung it 7 times in 10 (the handler took the event's lock
# that the interrupted wait held).
SPIN = """
import sys
sys.path.insert(0, {root!r})
from common.runtime import stop_event
stop = stop_event({repeat})
print("ready", flush=True)
while not stop.wait(0):
    pass
print("stopped", flush=True)
{after}
"""


def _spin(repeat: str = "", after: str = "") -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-c", SPIN.format(root=str(ROOT), repeat=repeat, after=after)],
                            stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "ready"
    return proc


@pytest.mark.slow
def test_a_stop_signal_at_any_moment_of_a_spinning_wait_stops_the_loop():
    rng = random.Random(0)
    for i in range(20):
        proc = _spin()
        time.sleep(rng.uniform(0.0, 0.2))
        proc.send_signal(rng.choice([signal.SIGTERM, signal.SIGINT]))
        try:
            out, _ = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            pytest.fail(f"try {i}: the loop did not stop within 10 s of the signal (deadlocked)")
        assert proc.returncode == 0 and "stopped" in out, (i, proc.returncode, out)


def test_a_second_stop_signal_escalates():
    # the first stops the loop; the process then ignores the event (a slow shutdown): the second ends it
    proc = _spin(after="import time\nwhile True:\n    time.sleep(0.05)")
    proc.send_signal(signal.SIGTERM)
    assert proc.stdout.readline().strip() == "stopped"
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=10)
    assert proc.returncode == EXIT_INTERRUPTED
    # the launcher's own escalation is a callback (it kills its services at once)
    proc = _spin(repeat="on_repeat=lambda s: print('hurry', s, flush=True)", after="import time\ntime.sleep(30)")
    proc.send_signal(signal.SIGINT)
    assert proc.stdout.readline().strip() == "stopped"
    proc.send_signal(signal.SIGINT)
    assert proc.stdout.readline().split() == ["hurry", str(int(signal.SIGINT))]
    proc.kill()
    proc.wait()


# ----------------------------------------------------------------------------- durable files
def test_write_atomic_replaces_whole_files_and_a_failed_write_keeps_the_old_one(tmp_path):
    path = tmp_path / "sub" / "summary.json"
    write_atomic(path, "first")
    assert path.read_text() == "first"
    write_atomic(path, b"second")
    assert path.read_bytes() == b"second"

    def half(f):
        f.write(b"half of a new fi")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(OSError):
        write_atomic(path, half)
    assert path.read_text() == "second"                            # the old file, whole
    assert sorted(p.name for p in path.parent.iterdir()) == ["summary.json"]   # no temporary left behind
    secret = tmp_path / "secret.json"
    old = os.umask(0)
    try:
        write_atomic(secret, "{}", mode=0o600)
    finally:
        os.umask(old)
    assert stat.S_IMODE(secret.stat().st_mode) == 0o600


def test_an_empty_or_corrupt_checkpoint_is_named_never_an_eoferror(tmp_path):
    ckpt = tmp_path / "learner.pt"
    save_atomic({"env_steps": 950}, ckpt)
    load = lambda p: torch.load(p, weights_only=False)            # noqa: E731
    assert read_checked(ckpt, load, "the learner's checkpoint") == {"env_steps": 950}
    ckpt.write_bytes(b"")
    with pytest.raises(UnreadableFile, match=r"the learner's checkpoint .*learner.pt is empty \(0 bytes"):
        read_checked(ckpt, load, "the learner's checkpoint")
    ckpt.write_bytes(b"PK\x03\x04 not a zip at all")
    with pytest.raises(UnreadableFile, match=r"learner.pt \(21 bytes\) cannot be read"):
        read_checked(ckpt, load, "the learner's checkpoint")
    try:
        read_checked(ckpt, load)
    except UnreadableFile as e:
        assert exit_code_for(e) == EXIT_CONFIG                   # a restart cannot help: the run fails naming it


@pytest.mark.parametrize("links", [True, False])
def test_a_checkpoint_keeps_the_one_it_replaced_for_a_resume_to_fall_back_to(tmp_path, monkeypatch, links):
    """``save_atomic(previous=…)`` keeps the file it replaces (a hard link; a copy where the filesystem has
    none), and ``read_checked_or_previous`` reads it when the newest is emptied, saying why."""
    from common.durable import read_checked_or_previous

    if not links:
        def no_link(*_):
            raise PermissionError(1, "Operation not permitted")
        monkeypatch.setattr(os, "link", no_link)
    ckpt, prev = tmp_path / "learner.pt", tmp_path / "learner.prev.pt"
    load = lambda p: torch.load(p, weights_only=False)            # noqa: E731
    save_atomic({"env_steps": 100}, ckpt, previous=prev)
    assert not prev.exists()
    save_atomic({"env_steps": 200}, ckpt, previous=prev)
    assert read_checked_or_previous(ckpt, prev, load) == ({"env_steps": 200}, None)
    assert load(prev) == {"env_steps": 100}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["learner.prev.pt", "learner.pt"]   # no temporary left
    ckpt.write_bytes(b"")
    state, why = read_checked_or_previous(ckpt, prev, load, "the learner's checkpoint")
    assert state == {"env_steps": 100} and "learner.pt is empty" in str(why)


def test_a_truncated_label_round_is_named_when_the_trainer_resumes(tmp_path):
    from common.data.preferences import PreferenceDataset

    d = PreferenceDataset(tmp_path)
    img = np.zeros((2, 8, 8, 3), np.uint8)
    truth = np.zeros((2, 2), np.float32)
    d.add(img, img, np.array([0, 1], np.int8), truth, truth, ["1", "2"], [True, True])
    d.add(img, img, np.array([1, 1], np.int8), truth, truth, ["2", "2"], [True, True])
    assert PreferenceDataset(tmp_path).count == 4                  # reopened whole
    (tmp_path / "round-000001.npz").write_bytes(b"")
    with pytest.raises(UnreadableFile, match="label round .*round-000001.npz is empty"):
        PreferenceDataset(tmp_path)


def test_a_full_or_read_only_disk_is_told_from_other_errors(tmp_path):
    full = OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "metrics.csv"))
    text = disk_problem(full)
    assert text.startswith(f"disk full writing {tmp_path / 'metrics.csv'} (") and "MiB free there" in text
    assert disk_problem(OSError(errno.EROFS, "Read-only file system"), tmp_path).startswith(
        f"read-only filesystem writing {tmp_path}")
    try:                                  # wrapped in another error: still found through its cause
        try:
            raise full
        except OSError as e:
            raise RuntimeError("saving the checkpoint failed") from e
    except RuntimeError as e:
        assert disk_problem(e) is not None and exit_code_for(e) == EXIT_DISK
    assert disk_problem(OSError(errno.ENOENT, "No such file")) is None
    assert exit_code_for(ValueError("x")) != EXIT_DISK


def test_metrics_csv_gets_its_header_even_over_an_empty_file(tmp_path):
    from common.cores.launcher import Recorder

    (tmp_path / "metrics.csv").write_bytes(b"")          # what a full disk left behind
    rec = Recorder(tmp_path)
    rec.close()
    assert (tmp_path / "metrics.csv").read_text().splitlines() == ["wall_time,env_step,source,metric,value"]


# ----------------------------------------------------------------------------- config and preflight
def test_openai_needs_a_base_url_and_the_router_endpoints_follow_each_other():
    with pytest.raises(ConfigError, match="labeler.backend=openai needs labeler.base_url"):
        load_config("smoke", overrides=["labeler.backend=openai"])
    port = free_port()
    cfg = load_config("smoke", overrides=[f"zenoh.router_listen=[tcp/0.0.0.0:{port}]"])
    assert cfg.zenoh.connect == [f"tcp/127.0.0.1:{port}"]             # follows the run's own router
    assert router_mismatch(cfg.zenoh) is None
    bad = load_config("smoke", overrides=[f"zenoh.router_listen=[tcp/127.0.0.1:{port}]",
                                          "zenoh.connect=[tcp/127.0.0.1:7447]"])
    assert "reaches none of the run's own router's endpoints" in router_mismatch(bad.zenoh)
    other = load_config("smoke", overrides=["zenoh.start_router=false", "zenoh.connect=[tcp/10.0.0.1:7000]"])
    assert router_mismatch(other.zenoh) is None                       # another router: the user's choice


@pytest.mark.slow
def test_make_up_with_an_absent_vlm_server_exits_2_before_any_service_starts(tmp_path):
    url = f"http://127.0.0.1:{free_port()}/v1"                        # nothing listens there
    proc = subprocess.run([sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=novlm",
                           f"run.runs_dir={tmp_path}", "labeler.backend=openai", f"labeler.base_url={url}",
                           f"zenoh.router_listen=[tcp/127.0.0.1:{free_port()}]"],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.returncode == EXIT_CONFIG, proc.stderr[-2000:]
    assert f"no VLM server answers at {url}/models" in proc.stderr
    assert not (tmp_path / "novlm" / "logs").exists()                  # nothing started
    assert not (tmp_path / ".credentials").exists()                    # nor the checkout's credentials made


def test_the_preflight_probe_accepts_a_live_server_and_names_a_refused_key(monkeypatch):
    from common.labeling.vlm.openai_backend import probe
    from testing.stub_server import StubChatServer

    with StubChatServer() as srv:
        cfg = load_config("smoke", overrides=["labeler.backend=openai", f"labeler.base_url={srv.url}"])
        assert probe(cfg.labeler) is None
    # a server that refuses the key
    import http.server

    class Refuse(http.server.BaseHTTPRequestHandler):
        def do_GET(self):  # noqa: N802
            self.send_response(401)
            self.send_header("Content-Length", "0")
            self.end_headers()

        def log_message(self, *a):
            pass

    httpd = http.server.HTTPServer(("127.0.0.1", 0), Refuse)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    try:
        monkeypatch.setenv("OPENAI_API_KEY", "wrong")
        cfg = load_config("smoke", overrides=["labeler.backend=openai",
                                              f"labeler.base_url=http://127.0.0.1:{httpd.server_address[1]}/v1"])
        assert "refused the key (HTTP 401)" in probe(cfg.labeler)
    finally:
        httpd.shutdown()


class _SilentBus:
    """A bus whose labeler always answers with an error (a VLM server gone)."""

    def __init__(self):
        self.stop = threading.Event()
        self.last_error = None
        self.asked = 0

    def should_stop(self):
        return self.stop.is_set()

    def request(self, key, request, cls, timeout_s):
        self.asked += 1
        self.last_error = ("labeler backend failed: BackendUnavailable: openai at http://gpu:8000/v1/chat/completions:"
                           " no pair of 20 could be answered; first error: APIConnectionError: Connection error.")
        return None

    def reject(self, key, problem):
        pass


def test_a_labeler_silent_past_max_silence_fails_the_round_naming_its_last_error():
    from services.potential_trainer import LabelFailures, query_labels

    cfg = load_config("smoke", overrides=["labeler.max_silence_s=1.5"])
    bus, failures = _SilentBus(), LabelFailures()
    t0 = time.monotonic()
    with pytest.raises(ServiceFailure) as err:
        query_labels(bus, cfg, object(), {"labeler-token"}, failures)
    assert err.value.code == EXIT_SILENT and time.monotonic() - t0 < 15
    assert "labeler.max_silence_s=2" in str(err.value) and "http://gpu:8000/v1" in str(err.value)
    assert failures.count == bus.asked >= 2 and "Connection error" in failures.last
    assert load_config("smoke").labeler.max_silence_s == 300.0                  # oracle: max(300, 4 × 30 s)
    vlm = load_config("smoke", overrides=["labeler.backend=openai", "labeler.base_url=http://gpu:8000/v1"])
    assert vlm.labeler.max_silence_s == 3600.0                                  # 4 × 900 s


def test_free_port_never_hands_out_the_same_port_twice(monkeypatch):
    """The OS may give a just-closed port again; two servers asked for in a row (Slurm's controller and node
    daemon) collided once. free_port remembers what it gave."""
    import socket as socket_mod

    from common import runtime

    assert len({runtime.free_port() for _ in range(5)}) == 5          # real calls: five servers, five ports
    ports = iter([40001, 40001, 40001, 40002])

    class Fake:
        def __enter__(self):
            return self

        def __exit__(self, *a):
            return False

        def bind(self, addr):
            self.port = next(ports)

        def getsockname(self):
            return ("127.0.0.1", self.port)

    monkeypatch.setattr(runtime, "_PORTS_GIVEN", set())
    monkeypatch.setattr(socket_mod, "socket", lambda *a, **k: Fake())
    assert runtime.free_port() == 40001 and runtime.free_port() == 40002


@pytest.mark.system
@pytest.mark.long
def test_a_vlm_server_gone_mid_run_fails_the_run_naming_it(tmp_path):
    """The VLM server answers the first rounds and then goes (its listener closed, pooled connections hung up):
    within labeler.max_silence_s the run ends failed, exit non-zero, its reason naming the server."""
    import json

    from testing.stub_server import Reply, StubChatServer, brighter_wins

    gone = threading.Event()

    def respond(body):
        return Reply(hang_up=True) if gone.is_set() else brighter_wins(body)

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with StubChatServer(respond) as srv:
        cmd = [sys.executable, "-m", "services.up", "--profile", "smoke", "run.name=vlmgone", f"run.runs_dir={tmp_path}",
               f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]", "labeler.name=vlmgone",
               "labeler.backend=openai", f"labeler.base_url={srv.url}", "labeler.timeout_s=2",
               "labeler.max_silence_s=10", "run.steps=100000", "eval.video=false"]
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OPENAI_API_KEY="stub")
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        try:
            t0 = time.monotonic()
            while len(srv.requests) < 20 and time.monotonic() - t0 < 300 and proc.poll() is None:
                time.sleep(0.5)        # a round of M = 20 pairs answered
            assert len(srv.requests) >= 20 and proc.poll() is None, proc.stdout.read()[-3000:] if proc.poll() else ""
            gone.set()
            srv._httpd.shutdown()
            srv._httpd.server_close()          # new connections are refused from here on
            out, _ = proc.communicate(timeout=240)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    summary = json.loads((tmp_path / "vlmgone" / "summary.json").read_text())
    assert proc.returncode != 0 and summary["status"] == "failed", (proc.returncode, summary, out[-3000:])
    assert "potential_trainer" in summary["reason"] and "labeler.max_silence_s" in summary["reason"], summary
    assert srv.url in summary["reason"], summary                  # the server, named
    assert summary["env_steps"] < 100_000
