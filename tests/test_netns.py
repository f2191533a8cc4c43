"""A run spread over a lab network: Linux network namespaces joined by veth pairs to a bridge.

    head 10.77.0.1     router + launcher (actors.count=0, labeler.external) + learner + trainer + evaluator
    a0   10.77.0.11    one actor, joined with --join over TCP, holding its own actor-0.json only
    a1   10.77.0.12    the same; its link is taken down for CUT_S seconds mid-run
    lab  10.77.0.21    the oracle labeler (standalone, labeler.json only)
    x    10.77.0.66    an intruder: no credentials, then actor-1's (a leaked file)
    sw                 the bridge every node's veth is a port of (a namespace of its own: nothing
                       of this touches the host's own network)

With credentials and the access control on. A probe on the head, logged in as an actor (which may
read the credit, the policy and the control key), records every Credit, policy and Control with its
time: how far each actor's chunks are acknowledged, the learner's updates, and whether anything the
intruder forged reached a consumer. The intruder repeats every row of the issue's table: a stop on the
control key, a policy and a potential with a huge version, a Credit of 10⁹ env steps, the evaluator's
metrics, a well-formed chunk with reward 10⁹ as another running actor and as its own login's actor, and
a second labeler's queryable on the labeler's key. The router refuses what an actor's role may not do,
and any key of another actor's id; the chunk under its own id (an actor may put its transitions) is
refused and counted by the learner and the trainer.

Needs root and iproute2 (``ip``); skipped without them. Run alone: ``pytest -s tests/test_netns.py``.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from tests.conftest import metric_values, raw_client

ROOT = Path(__file__).resolve().parent.parent
pytestmark = pytest.mark.system

NET = "10.77.0"
PORT = 7447
NODES = {"head": 1, "a0": 11, "a1": 12, "lab": 21, "x": 66}
CUT, OTHER = "a1", "a0"
ACTOR_ID = {OTHER: "actor-0", CUT: "actor-1"}      # each logs in as its own id, with its own actor-<i>.json
CUT_ID, OTHER_ID = ACTOR_ID[CUT], ACTOR_ID[OTHER]
CUT_S = 30.0
CUT_AT_STEPS = 600           # env steps acknowledged before the cut: learning (from 400) is under way
BUDGET = 6000                # the other actor alone makes ~3000 of them during the cut: room for the resume
CHUNK_STEPS = 25             # configs/smoke.yaml
FORGED_CHUNKS = 5            # the intruder sends each forged message this many times
FORGED = 987654              # the intruder's policy version, credit updates and ack; nobody may see it
RUN_TIMEOUT_S = 540


def _ip(*argv: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *argv], capture_output=True, text=True, check=check, timeout=20)


class Lab:
    """The namespaces, the bridge and the processes started in them; ``close`` removes everything."""

    def __init__(self):
        self.tag = secrets.token_hex(2)       # unique names: several runs of this test may share a host
        self.ns = {n: f"pbrs-{self.tag}-{n}" for n in [*NODES, "sw"]}
        self.dev = {n: f"pb{self.tag}{n}" for n in NODES}        # the node's end; the bridge's is <dev>b
        self.procs: list[subprocess.Popen] = []

    def addr(self, node: str) -> str:
        return f"{NET}.{NODES[node]}"

    def build(self) -> None:
        sw = self.ns["sw"]
        for ns in self.ns.values():
            _ip("netns", "add", ns)
            _ip("-n", ns, "link", "set", "lo", "up")
        _ip("-n", sw, "link", "add", "br0", "type", "bridge")
        _ip("-n", sw, "link", "set", "br0", "up")
        for node in NODES:
            dev, ns = self.dev[node], self.ns[node]
            _ip("link", "add", dev, "netns", ns, "type", "veth", "peer", "name", dev + "b", "netns", sw)
            _ip("-n", sw, "link", "set", dev + "b", "master", "br0")
            _ip("-n", sw, "link", "set", dev + "b", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr(node)}/24", "dev", dev)
            _ip("-n", ns, "link", "set", dev, "up")

    def link(self, node: str, up: bool) -> None:
        _ip("-n", self.ns[node], "link", "set", self.dev[node], "up" if up else "down")

    def start(self, node: str, argv: list[str], log: Path) -> subprocess.Popen:
        env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"), OMP_NUM_THREADS="1",
                   PYTHONUNBUFFERED="1")
        out = open(log, "ab")
        proc = subprocess.Popen(["ip", "netns", "exec", self.ns[node], *argv], cwd=ROOT, env=env, stdout=out,
                                stderr=subprocess.STDOUT, start_new_session=True)
        out.close()
        self.procs.append(proc)
        return proc

    def close(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + 10
        for proc in self.procs:
            try:
                proc.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        for ns in self.ns.values():     # whatever those started (the launcher's services) lives in ours
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:
                try:
                    os.kill(int(pid), signal.SIGKILL)
                except (ProcessLookupError, ValueError):
                    pass
        for ns in self.ns.values():
            _ip("netns", "del", ns, check=False)       # takes its veth ends (and so the pairs) with it
        for dev in self.dev.values():                  # a pair left in the host by a failed build
            _ip("link", "del", dev, check=False)


def _needs_root_and_ip() -> str | None:
    if shutil.which("ip") is None:
        return "needs iproute2's `ip` (network namespaces)"
    if os.geteuid() != 0:
        return "needs root: it creates network namespaces and veth pairs"
    return None


def _records(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.endswith("}")]


def _wait(pred, timeout: float, what: str, alive=()):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        got = pred()
        if got:
            return got
        for name, proc in alive:
            assert proc.poll() is None, f"{name} ended (code {proc.returncode}) while waiting for {what}"
        time.sleep(0.25)
    raise AssertionError(f"timed out after {timeout:.0f}s waiting for {what}")


def _acked(rec: dict, actor: str) -> int:
    """The highest chunk of ``actor`` acknowledged in one Credit (-1: none yet)."""
    return max((seq for stream, seq in rec["acked"].items() if stream.split("/")[0] == actor), default=-1)


def _private_copy(src: Path, dst: Path, roles: list[str]) -> Path:
    """A machine's own credentials folder: only ``roles``' files, folder 0700, files 0600."""
    dst.mkdir(mode=0o700, parents=True)
    for role in roles:
        shutil.copy(src / f"{role}.json", dst / f"{role}.json")
        os.chmod(dst / f"{role}.json", 0o600)
    return dst


@pytest.mark.skipif(_needs_root_and_ip() is not None, reason=_needs_root_and_ip() or "")
@pytest.mark.long
def test_a_run_over_a_lab_network_survives_a_cut_actor_and_refuses_an_intruder(tmp_path, capsys):
    t_start = time.monotonic()
    lab = Lab()
    run = f"netns-{lab.tag}"
    endpoint = f"tcp/{NET}.{NODES['head']}:{PORT}"
    py = [sys.executable, "-m"]
    creds = tmp_path / "credentials"
    subprocess.run([*py, "services.credentials", "--out", str(creds), "--listen", endpoint], cwd=ROOT, check=True,
                   capture_output=True, timeout=60)
    logs = tmp_path / "logs"
    logs.mkdir()
    probe_out, intruder_out = tmp_path / "probe.jsonl", tmp_path / "intruder.json"
    runs = tmp_path / "runs"
    run_dir = runs / run
    launcher = None
    try:
        lab.build()
        launcher = lab.start("head", [*py, "services.up", "--profile", "smoke", f"run.name={run}",
                                      f"run.runs_dir={runs}", f"run.steps={BUDGET}", "actors.count=0",
                                      f"zenoh.connect=[{endpoint}]", f"zenoh.router_listen=[{endpoint}]",
                                      f"zenoh.credentials={creds}", "labeler.external=true",
                                      f"labeler.name={run}"], logs / "launcher.log")
        alive = [("launcher", launcher)]
        _wait(lambda: "learner" in (run_dir / "pids").read_text() if (run_dir / "pids").exists() else False,
              120, "the launcher to start its services", alive)
        probe = lab.start("head", [*py, "tests.test_netns", "probe", endpoint, str(creds), run, str(probe_out)],
                          logs / "probe.log")
        lab_creds = _private_copy(creds, tmp_path / "lab-credentials", ["labeler"])
        labeler = lab.start("lab", [*py, "services.labeler", "--profile", "smoke", f"run.name={run}",
                                    f"labeler.name={run}", "labeler.cache_path=", f"zenoh.connect=[{endpoint}]",
                                    f"zenoh.credentials={lab_creds}"], logs / "labeler.log")
        actors = {}
        for i, node in enumerate((OTHER, CUT)):
            own = _private_copy(creds, tmp_path / f"{node}-credentials", [ACTOR_ID[node]])
            actors[node] = lab.start(node, [*py, "services.actor", "--join", run, "--router", endpoint,
                                            "--index", str(i), "--id", ACTOR_ID[node],
                                            f"zenoh.credentials={own}"], logs / f"{ACTOR_ID[node]}.log")
        alive += [("probe", probe), ("labeler", labeler), *((ACTOR_ID[n], p) for n, p in actors.items())]

        def credits():
            return [r for r in _records(probe_out) if r["kind"] == "credit"]

        # ---- the cut: one actor node off the network for CUT_S seconds
        _wait(lambda: any(r["env_steps"] >= CUT_AT_STEPS and _acked(r, CUT_ID) >= 0 for r in credits()),
              300, f"{CUT_AT_STEPS} env steps with both actors delivering", alive)
        t_down = time.time()
        lab.link(CUT, up=False)
        # the intruder, while the run goes on without the cut node
        intruder = lab.start("x", [*py, "tests.test_netns", "intrude", endpoint, str(creds / f"{CUT_ID}.json"), run,
                                   str(intruder_out), str(BUDGET)], logs / "intruder.log")
        assert intruder.wait(CUT_S) == 0, (logs / "intruder.log").read_text()[-3000:]
        time.sleep(max(0.0, t_down + CUT_S - time.time()))
        lab.link(CUT, up=True)
        t_up = time.time()
        seen = credits()
        before = [r for r in seen if r["t"] <= t_down]
        during = [r for r in seen if t_down < r["t"] <= t_up]
        acked_at_cut = _acked(before[-1], CUT_ID)
        resumed = _wait(lambda: next((r for r in credits() if r["t"] > t_up
                                      and _acked(r, CUT_ID) > acked_at_cut + 2), None),
                        120, f"{CUT_ID}'s chunks after the link came back", alive)
        assert launcher.poll() is None, "the run reached its budget before the cut actor's chunks came back: raise BUDGET"
        code = launcher.wait(RUN_TIMEOUT_S - (time.monotonic() - t_start))
        assert code == 0, f"launcher exited {code}"
        for node, proc in actors.items():       # the run's stop reached the joined actors, both
            assert proc.wait(30) == 0, f"{ACTOR_ID[node]} exited {proc.returncode}"
    except AssertionError as e:                 # with every process's last lines
        tails = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-2500:]}"
                           for p in [*sorted((run_dir / "logs").glob("*.log")), *sorted(logs.glob("*.log"))])
        raise AssertionError(f"{e}\n{tails}") from None
    finally:
        lab.close()
        wall = time.monotonic() - t_start

    # ---- the run: ok, at its budget, evaluated by the real evaluator, nothing forged taken
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["reason"] == "budget reached", summary
    assert summary["env_steps"] == BUDGET and summary["evaluated_at_budget"] is True, summary
    # the intruder's 5 forged chunks under its own login's id (actor-1, reward 1e9), each refused by the learner
    # and the trainer; its 5 as actor-0 never reached them (the router refused them: 4 × 5 otherwise); nothing
    # else refused. A loaded machine may fill a consumer's chunk queue, which drops what comes then, unread
    # (counted in its dropped_chunks; an actor's unacknowledged chunks come again): only then may it have
    # refused fewer than 5.
    def most(source: str, *names: str) -> int:
        return int(sum(max(metric_values(run_dir / "metrics.csv", source, n), default=0) for n in names))
    refused = {"learner": most("learner", "learner/refused_out_of_bounds", "learner/refused_impostor",
                               "learner/refused_outside_window"),
               "potential_trainer": most("potential_trainer", "potential/refused_chunks")}
    dropped = {"learner": most("learner", "learner/dropped_chunks"),
               "potential_trainer": most("potential_trainer", "potential/dropped_chunks")}
    for service, n in refused.items():
        assert n <= FORGED_CHUNKS and (n == FORGED_CHUNKS or dropped[service] > 0), (service, refused, dropped)
    assert sum(refused.values()) >= FORGED_CHUNKS, (refused, dropped)   # the learner's queue (4× what actors may
    # have in flight) has room for all 5: it refused them all, where the trainer's (64) may have been full
    assert summary["messages_rejected"] == sum(refused.values()) and not summary["restarts"], (refused, summary)
    assert summary["labels"] > 0, "the labeler on its own node answered nothing"
    # its success and return are the real evaluator's, as its own log has them at the budget
    evals = re.findall(r"eval at (\d+) env steps .*: discounted return ([0-9.]+), success ([0-9.]+)",
                       (run_dir / "logs" / "evaluator.log").read_text())
    at, ret, success = evals[-1]
    assert FORGED not in metric_values(run_dir / "metrics.csv", "evaluator", "eval/return_discounted")
    assert int(at) == BUDGET and (round(summary["eval_return_discounted"], 3), round(summary["eval_success_rate"], 2)) \
        == (float(ret), float(success)), (evals[-1], summary)

    # ---- the cut actor came back, and nothing was lost or taken twice
    seen = credits()
    after = [r for r in seen if r["t"] > t_up]
    assert _acked(after[-1], CUT_ID) > acked_at_cut + 2      # the chunks in flight at the cut, and more
    actor_log = (logs / f"{CUT_ID}.log").read_text()
    back = re.findall(r"Zenoh router back after ([0-9.]+)s", actor_log)
    assert back, "the cut actor never saw its router again"
    launcher_log = (logs / "launcher.log").read_text()
    assert re.search(rf"actor/{CUT_ID} left.*actor/{CUT_ID} joined", launcher_log, re.S), \
        "the launcher did not see the cut actor leave and come back"
    first_ack = next(r for r in after if _acked(r, CUT_ID) > acked_at_cut)
    resent_logged = actor_log.count("not acknowledged after")
    resent_metric = max(metric_values(run_dir / "metrics.csv", CUT_ID, "actors/resent_chunks"), default=0)
    duplicates = max(metric_values(run_dir / "metrics.csv", "learner", "learner/duplicate_chunks"), default=0)
    assert resent_logged >= 1, "the cut actor re-sent nothing"
    # exactly once: when every chunk taken is acknowledged (an idle learner, and at the latest at the budget,
    # where the final evaluation waits for every update owed: BUDGET is a multiple of CHUNK_STEPS, so no chunk
    # is cut there), the env steps the learner counted are the acknowledged chunks', each once — a chunk taken
    # twice would leave a surplus for good
    def exact(r):
        return r["env_steps"] == CHUNK_STEPS * sum(seq + 1 for seq in r["acked"].values())
    assert BUDGET % CHUNK_STEPS == 0
    assert any(exact(r) for r in after if r["t"] > resumed["t"]), \
        ("after the resume no Credit had the learner's env steps equal to its acknowledged chunks: "
         f"{[(r['env_steps'], CHUNK_STEPS * sum(s + 1 for s in r['acked'].values())) for r in after[-8:]]}")
    # ---- the learner went on with the other actor's data while the cut node was away
    assert during, "no Credit while the link was down"
    updates_during = during[-1]["updates"] - before[-1]["updates"]
    other_during = _acked(during[-1], OTHER_ID) - _acked(before[-1], OTHER_ID)
    stall, last_change, last = 0.0, t_down, before[-1]["updates"]
    for r in during:
        if r["updates"] != last:
            last, last_change = r["updates"], r["t"]
        stall = max(stall, r["t"] - last_change)
    stall = max(stall, t_up - last_change)
    assert updates_during > 0 and other_during > 0, (updates_during, other_during)
    assert stall < CUT_S / 2, f"the learner made no update for {stall:.1f}s while one actor of two was cut off"

    # ---- the intruder
    result = json.loads(intruder_out.read_text())
    # refused at login, while the same node, router and user with the right password are admitted
    assert result["anonymous"].startswith("refused") and result["wrong_password"].startswith("refused"), result
    assert result["info"] is True, result                # admitted, as an actor, and could ask for the run
    records = _records(probe_out)
    forged = ([r for r in records if r["kind"] == "policy" and (r["version"] == FORGED or r["incarnation"] == "intruder")]
              + [r for r in records if r["kind"] == "credit" and (r["updates"] == FORGED or "intruder/0" in r["acked"])]
              + [r for r in records if r["kind"] == "control" and "forged" in r["reason"]])
    assert not forged, f"the router let the intruder's messages through: {forged[:3]}"
    assert [r for r in records if r["kind"] == "policy"], "the probe saw no policy: it would not see a forged one either"
    assert result["labeler_queries_received"] == 0, "the router let a second labeler serve the labeler's key"
    assert summary["potential_version"] < FORGED and summary["relabelled_version"] < FORGED, summary
    assert summary.get("labels_truth_agreement") == 1.0, summary        # the oracle's labels only (a = 1)

    figures = {
        "wall_s": round(wall, 1),
        "router_lost_as_the_cut_actor_saw_it_s": float(back[-1]),
        "first_ack_after_link_up_s": round(first_ack["t"] - t_up, 1),
        "first_new_chunk_acked_after_link_up_s": round(resumed["t"] - t_up, 1),
        "acked_chunks_of_cut_actor_at_cut_and_end": [acked_at_cut, _acked(after[-1], CUT_ID)],
        "chunks_resent_by_cut_actor": resent_logged,
        "chunks_resent_metric": resent_metric,
        "duplicates_dropped_by_learner": duplicates,
        "learner_updates_during_cut": updates_during,
        "other_actor_chunks_during_cut": other_during,
        "longest_update_stall_during_cut_s": round(stall, 1),
        "intruder": result,
    }
    with capsys.disabled():
        print("\nlab network (netns):", json.dumps(figures, indent=1))


# ------------------------------------------------------------------ helpers run inside the namespaces

def _probe(endpoint: str, creds: str, run: str, out: str) -> None:
    """Logged in as an actor: every Credit, policy and Control on the run's keys, with its time."""
    import zenoh

    from common.bus.transport import zenoh_config
    from common.config import ZenohSettings
    from common.protocol import keys
    from common.protocol.messages import Control, Credit, Weights, decode

    session = zenoh.open(zenoh_config(ZenohSettings(connect=[endpoint], credentials=creds), role="actor-9"))
    lock, stop = threading.Lock(), threading.Event()
    f = open(out, "a")

    def write(rec: dict) -> None:
        with lock:
            f.write(json.dumps({"t": time.time(), **rec}) + "\n")
            f.flush()

    def on_credit(s) -> None:
        c = decode(s.payload.to_bytes(), Credit)
        write({"kind": "credit", "acked": c.acked, "env_steps": c.env_steps, "updates": c.updates})

    def on_policy(s) -> None:
        w = decode(s.payload.to_bytes(), Weights)
        write({"kind": "policy", "version": w.version, "incarnation": w.incarnation, "env_steps": w.env_steps})

    def on_control(s) -> None:
        c = decode(s.payload.to_bytes(), Control)
        write({"kind": "control", "command": c.command, "reason": c.reason})

    subs = [session.declare_subscriber(keys.credit(run), on_credit),
            session.declare_subscriber(keys.policy(run), on_policy),
            session.declare_subscriber(keys.control(run), on_control)]
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    stop.wait()
    del subs
    session.close()


def _intrude(endpoint: str, actor_json: str, run: str, out: str, budget: str) -> None:
    """A session without credentials, then one with an actor's that puts what only others may: the
    policy, the control, the credit key and the evaluator's metrics (a success at the budget)."""
    budget = int(budget)
    import zenoh

    from common.protocol import keys
    from common.protocol.messages import Control, Credit, Metrics, Weights, encode

    def client(user: str | None = None, password: str | None = None) -> zenoh.Session:
        return raw_client(endpoint, user, password, timeout_ms=3000)

    result: dict = {}
    try:
        client().close()
        result["anonymous"] = "admitted"
    except zenoh.ZError as e:
        result["anonymous"] = f"refused: {e}"
    login = json.loads(Path(actor_json).read_text())
    try:
        client(login["user"], login["password"] + "x").close()
        result["wrong_password"] = "admitted"
    except zenoh.ZError as e:
        result["wrong_password"] = f"refused: {e}"
    session = client(login["user"], login["password"])
    result["info"] = any(r.ok is not None for r in session.get(keys.run_info(run), timeout=5))
    forged = {keys.policy(run): encode(Weights(kind="policy", version=FORGED, incarnation="intruder", tensors={})),
              keys.control(run): encode(Control(command="stop", reason="forged by an intruder")),
              keys.credit(run): encode(Credit(acked={"intruder/0": FORGED}, env_steps=10**9, updates=FORGED)),
              keys.metrics(run, "evaluator"): encode(Metrics(source="evaluator", env_step=budget, wall_time=time.time(),
                                                             values={"eval/success_rate": 1.0,
                                                                     "eval/return_discounted": FORGED}))}
    # a potential with a huge version, as if from the trainer
    forged[keys.potential(run)] = encode(Weights(kind="potential", version=FORGED, incarnation="intruder", tensors={}))
    # a well-formed chunk with reward 1e9, as the running actor-0 (another actor's id: the router refuses it)
    # and as actor-1, the leaked login's own id: the router lets that through and the learner and trainer must
    # refuse it (the stream is another process's, and a sparse reward is 0 or 1)
    import numpy as np

    from tests.test_messages import chunk

    c = chunk(n=CHUNK_STEPS, k=1, size=48)
    n = CHUNK_STEPS
    c = c.model_copy(update={"run": run, "actor": OTHER_ID, "incarnation": "intruder", "seq": 0,
                             "obs": np.zeros((n, 18), np.float32), "next_obs": np.zeros((n, 18), np.float32),
                             "reward": np.full(n, 1e9, np.float32)})
    forged[keys.transitions(run, OTHER_ID)] = encode(c)
    forged[keys.transitions(run, CUT_ID)] = encode(c.model_copy(update={"actor": CUT_ID}))
    # a second labeler on the run's labeler key, answering every pair "image 2": declaring the queryable is
    # the labeler role's alone, so no request may reach it
    asked = []
    second = session.declare_queryable(keys.labeler_queries(run), lambda q: asked.append(q.key_expr))
    for _ in range(FORGED_CHUNKS):
        for key, payload in forged.items():          # as an actor puts: never dropped on the way for congestion
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.2)
    result["put"] = sorted(forged)
    time.sleep(1.0)
    result["labeler_queries_received"] = len(asked)
    second.undeclare()
    session.close()
    Path(out).write_text(json.dumps(result))


if __name__ == "__main__":
    {"probe": _probe, "intrude": _intrude}[sys.argv[1]](*sys.argv[2:])
