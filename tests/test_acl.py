"""Roles, credentials and the router's access control (common/protocol/acl.py, common/bus/credentials.py): the
generated block against TOPOLOGY, then real routers on loopback that refuse what it does not allow."""

import json
import stat
import threading
import time

import numpy as np
import pytest
import zenoh

from common.bus import credentials
from common.bus.transport import Bus, zenoh_config
from common.config import ConfigError, ZenohSettings, load_config
from common.protocol import acl, keys
from common.protocol.messages import Control, RunInfo, Weights, encode
from common.runtime import ServiceFailure
from tests.conftest import raw_client, wait_for

# Waits on Zenoh and timeouts more than it computes: `make test-fast` runs these modules on a worker of their
# own (xdist group "net"), beside the workers that compute, so the waits overlap the work.
pytestmark = pytest.mark.xdist_group("net")

RUN = "r1"
PRODUCE = {acl.PUBSUB: [("put", "ingress")], acl.QUERY: [("declare_queryable", "ingress"), ("reply", "ingress")],
           acl.LIVELINESS: [("liveliness_token", "ingress")]}
CONSUME = {acl.PUBSUB: [("declare_subscriber", "ingress"), ("put", "egress")],
           acl.QUERY: [("query", "ingress"), ("reply", "egress")],
           acl.LIVELINESS: [("declare_liveliness_subscriber", "ingress"), ("liveliness_query", "ingress"),
                            ("liveliness_token", "egress")]}
EVERY_PRODUCING = sorted({m for ms in PRODUCE.values() for m in ms})
EVERY_CONSUMING = sorted({m for ms in CONSUME.values() for m in ms})
SAMPLE = {"<run>": RUN, "<actor>": "actor-0", "<name>": "shared", "<source>": "learner", "<id>": "i1",
          "<owner>": RUN, "<zid>": "abc"}


def allowed(block: dict, role: str, message: str, flow: str, key: str) -> bool:
    """What Zenoh decides for a session logged in as ``role`` (the block has allow rules only); the actor
    role as actor-0, or as the actor login given."""
    user = acl.username("actor-0" if role == "actor" else role)
    subjects = {s["id"] for s in block["subjects"] if user in s["usernames"]}
    rules = {r["id"]: r for r in block["rules"]}
    for policy in block["policies"]:
        if subjects & set(policy["subjects"]):
            for r in (rules[i] for i in policy["rules"]):
                if (message in r["messages"] and flow in r["flows"]
                        and any(zenoh.KeyExpr(k).includes(zenoh.KeyExpr(key)) for k in r["key_exprs"])):
                    return r["permission"] == "allow"
    return block["default_permission"] == "allow"


def instances(template: str, service: str | None = None) -> list[str]:
    """Concrete keys of a TOPOLOGY template: ``<service>`` as ``service``, or as each service when None."""
    services = [service] if service else list(keys.SERVICES)
    out = []
    for s in services:
        key = template.replace("<service>", s)
        if service:         # a producer's metrics and presence go out under its own name (an actor's id)
            key = key.replace("<source>", "actor-0" if s == "actor" else s)
            key = key.replace("<id>", "actor-0") if s == "actor" else key
        for placeholder, value in SAMPLE.items():
            key = key.replace(placeholder, value)
        out.append(key)
    return out


def roles_of(side: tuple[str, ...]) -> set[str]:
    return {n.rstrip("?") for n in side} & set(acl.ROLES)


# ------------------------------------------------------------------ the generated block

@pytest.mark.slow
def test_generated_block_is_what_zenoh_accepts_and_denies_by_default():
    block = acl.access_control()
    assert block["enabled"] is True and block["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in block["rules"])
    every_actor = [f"pbrs-actor-{i}" for i in range(acl.ACTOR_SLOTS)]
    assert {s["id"]: s["usernames"] for s in block["subjects"]} == {**{r: [f"pbrs-{r}"] for r in acl.LOGINS},
                                                                     "actor": every_actor}
    assert all(k.startswith(keys.ROOT + "/") for r in block["rules"] for k in r["key_exprs"])
    zenoh.Config().insert_json5("access_control", json.dumps(block))    # Zenoh checks every field name


def test_producers_and_consumers_of_every_topology_row_and_nobody_else():
    block = acl.access_control()
    for link in keys.TOPOLOGY:
        producers, consumers = roles_of(link.producers), roles_of(link.consumers)
        for kind in acl.link_kinds(link):
            for role in producers:
                for key in instances(link.key, role):
                    for message, flow in PRODUCE[kind]:
                        assert allowed(block, role, message, flow, key), (role, message, flow, key)
            for role in consumers:
                for key in instances(link.key):
                    for message, flow in CONSUME[kind]:
                        assert allowed(block, role, message, flow, key), (role, message, flow, key)
        for role in set(acl.ROLES) - producers:
            for key in instances(link.key):
                for message, flow in EVERY_PRODUCING:
                    assert not allowed(block, role, message, flow, key), (role, message, flow, key)
        for role in set(acl.ROLES) - consumers:
            for key in instances(link.key):
                for message, flow in EVERY_CONSUMING:
                    assert not allowed(block, role, message, flow, key), (role, message, flow, key)
    for role in acl.ROLES:       # a producer holds its own role's presence token only, and puts metrics as itself
        for other in set(keys.SERVICES) - {role}:
            assert not allowed(block, role, "liveliness_token", "ingress", keys.alive(RUN, other, "x"))
            assert not allowed(block, role, "put", "ingress", keys.metrics(RUN, other)), (role, other)
        for key in ("pbrs/r1/elsewhere", "elsewhere", "@/abc/router", "pbrs/labeler/shared/other"):
            for message, flow in EVERY_PRODUCING + EVERY_CONSUMING:
                assert not allowed(block, role, message, flow, key), (role, message, flow, key)
    # each actor speaks only as itself: its own transitions, metrics and presence; no other actor's, no new one
    for me, other in (("actor-0", "actor-1"), ("actor-1", "actor-0"), ("actor-15", "actor-0")):
        for key in (keys.transitions(RUN, me), keys.metrics(RUN, me)):
            assert allowed(block, me, "put", "ingress", key), (me, key)
        assert allowed(block, me, "liveliness_token", "ingress", keys.alive(RUN, "actor", me))
        for stranger in (other, "actor-evil", "actor-16", "actor-lab3-12"):
            for key in (keys.transitions(RUN, stranger), keys.metrics(RUN, stranger)):
                assert not allowed(block, me, "put", "ingress", key), (me, key)
            assert not allowed(block, me, "liveliness_token", "ingress", keys.alive(RUN, "actor", stranger))
        assert allowed(block, me, "declare_subscriber", "ingress", keys.policy(RUN))      # what every actor takes


def test_the_wildcards_services_declare_are_allowed_to_their_consumers():
    block = acl.access_control()
    declared = [("launcher", "declare_subscriber", keys.all_metrics(RUN)),
                ("learner", "declare_subscriber", keys.all_transitions(RUN)),
                ("potential_trainer", "declare_subscriber", keys.all_transitions(RUN)),
                ("launcher", "declare_liveliness_subscriber", keys.all_alive(RUN)),
                ("launcher", "liveliness_query", keys.all_routers()),
                *[(r, "declare_liveliness_subscriber", keys.launcher_alive(RUN)) for r in (*keys.RUN_SERVICES, "labeler")]]
    for role, message, key in declared:
        assert allowed(block, role, message, "ingress", key), (role, message, key)
    # a publisher learns of such a subscriber (Zenoh's client publishers send only where one is)
    assert allowed(block, "actor", "declare_subscriber", "egress", keys.all_metrics(RUN))
    assert allowed(block, "actor", "declare_subscriber", "egress", keys.all_transitions(RUN))
    assert not allowed(block, "actor", "declare_subscriber", "ingress", keys.all_metrics(RUN))


def test_a_row_that_says_no_kind_of_use_is_an_error():
    row = keys.Link("pbrs/<run>/x", "X", "carrier pigeon", ("actor",), ("learner",))
    with pytest.raises(ValueError, match="carrier pigeon"):
        acl.access_control((row,))


# ------------------------------------------------------------------ the credentials folder

def test_credentials_are_private_one_user_per_role_and_rotate(tmp_path):
    folder = tmp_path / "credentials"
    written = credentials.write_credentials(folder, ["tcp/0.0.0.0:7447"])
    assert stat.S_IMODE(folder.stat().st_mode) == 0o700
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in written.values())
    users = {r: credentials.role_credentials(folder, r) for r in acl.LOGINS}
    assert {u for u, _ in users.values()} == {f"pbrs-{r}" for r in acl.LOGINS}
    assert len({p for _, p in users.values()}) == len(acl.LOGINS)
    lines = (folder / credentials.DICTIONARY).read_text().splitlines()
    assert sorted(lines) == sorted(f"{u}:{p}" for u, p in users.values())
    conf = zenoh.Config.from_file(str(written["router_config"]))     # zenohd's drop-in parses
    loaded, block = json.loads(conf.get_json("access_control")), acl.access_control()
    for s in loaded["subjects"]:            # Zenoh fills in the subject fields left out (interfaces …)
        assert {k for k, v in s.items() if v is not None} == {"id", "usernames"}
    assert {**loaded, "subjects": [{"id": s["id"], "usernames": s["usernames"]} for s in loaded["subjects"]]} == block
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(folder / credentials.DICTIONARY)
    credentials.write_credentials(folder, ["tcp/0.0.0.0:7447"])     # again: new passwords for every role
    assert all(credentials.role_credentials(folder, r)[1] != users[r][1] for r in acl.LOGINS)
    assert not list(folder.glob(".*.tmp"))


def test_a_missing_or_readable_credentials_file_is_named(tmp_path, creds):
    with pytest.raises(ConfigError, match="no credentials folder"):
        credentials.role_credentials(tmp_path / "nowhere", "actor-0")
    partial = tmp_path / "partial"
    partial.mkdir()
    (partial / "learner.json").write_text((creds / "learner.json").read_text())
    (partial / "learner.json").chmod(0o644)
    with pytest.raises(ConfigError, match="actor-3.json .*one per actor"):
        credentials.role_credentials(partial, "actor-3")
    with pytest.raises(ConfigError, match="chmod 600"):
        credentials.role_credentials(partial, "learner")
    with pytest.raises(ConfigError, match="actor-0.json"):
        zenoh_config(ZenohSettings(credentials=str(partial)), role="actor-0")
    with pytest.raises(ConfigError, match="dictionary.txt"):
        zenoh_config(ZenohSettings(credentials=str(partial)), mode="router")
    problems = credentials.missing(partial, ["launcher", "actor-0"], router=True)
    assert len(problems) == 3 and all(n in " ".join(problems) for n in ("launcher.json", "actor-0.json", "dictionary.txt"))
    from common.cores.launcher import preflight

    cfg = load_config("smoke", overrides=[f"zenoh.credentials={partial}"])
    assert any("potential_trainer.json" in p for p in preflight(cfg))
    assert not any("credentials" in p for p in preflight(load_config("smoke", overrides=[f"zenoh.credentials={creds}"])))


def test_credentials_need_client_sessions_and_a_linking_router_its_login(tmp_path):
    from common.cores.launcher import preflight

    with pytest.raises(ConfigError, match="zenoh.mode=client"):
        load_config("smoke", overrides=["zenoh.credentials=x", "zenoh.mode=peer"])
    # a router that links to the shared labeler's needs the folder's link login and id (an older folder lacks them)
    older = tmp_path / "older"
    credentials.write_credentials(older, ["tcp/127.0.0.1:7447"])
    (older / "link.json").unlink()
    linking = load_config("smoke", overrides=[f"zenoh.credentials={older}", "zenoh.router_connect=[tcp/127.0.0.1:1]"])
    assert any("link.json" in p for p in preflight(linking))
    assert not any("link.json" in p for p in preflight(load_config("smoke", overrides=[f"zenoh.credentials={older}"])))
    assert load_config("smoke").zenoh.credentials == ""        # make up: no credentials, nothing to set up


# ------------------------------------------------------------------ real routers on loopback

def _client(endpoint: str, user: str | None = None, password: str | None = None) -> zenoh.Session:
    return raw_client(endpoint, user, password)


def test_without_credentials_the_default_still_connects(zenoh_router):
    assert zenoh_router.credentials == ""
    bus = Bus(zenoh_router, RUN, "actor")
    try:
        assert bus.connected()
    finally:
        bus.close()


def test_the_router_refuses_sessions_without_valid_credentials(secure_router, creds, tmp_path):
    endpoint = secure_router.connect[0]
    user, password = credentials.role_credentials(creds, "actor-0")
    for login in ((), (user, password + "x"), ("pbrs-stranger", password)):
        with pytest.raises(zenoh.ZError, match="Unable to connect"):    # Zenoh gives up at its connect timeout
            raw_client(endpoint, *login, timeout_ms=400)
    session = _client(endpoint, user, password)
    try:
        assert list(session.info.routers_zid())
    finally:
        session.close()
    other = tmp_path / "other"          # another `make credentials`: same users, other passwords
    credentials.write_credentials(other, ["tcp/127.0.0.1:7447"])
    with pytest.raises(ServiceFailure, match="refused this session's login as pbrs-actor"):
        Bus(secure_router.model_copy(update={"credentials": str(other), "router_timeout_s": 1}), RUN, "actor",
            "actor-0")
    with pytest.raises(ConfigError, match="logs in as its own id"):      # with credentials an actor is actor-<i>
        Bus(secure_router, RUN, "actor", "actor-lab3")


def test_a_role_delivers_only_what_topology_lets_it(secure_router):
    actor = Bus(secure_router, RUN, "actor", "actor-0")
    other_actor = Bus(secure_router, RUN, "actor", "actor-1")
    learner = Bus(secure_router, RUN, "learner")
    launcher = Bus(secure_router, RUN, "launcher")
    got: dict[str, list[bytes]] = {"transitions": [], "policy": []}
    try:
        subs = [learner.session.declare_subscriber(keys.all_transitions(RUN), lambda s: got["transitions"].append(s)),
                other_actor.session.declare_subscriber(keys.policy(RUN), lambda s: got["policy"].append(s))]
        present = threading.Event()
        launcher.watch_presence(keys.all_alive(RUN), lambda key, alive: alive and "actor-0" in key and present.set())
        assert present.wait(3), "the launcher does not see the actor's presence token"
        time.sleep(0.3)
        # forbidden: an actor's policy weights to another actor, its stop to the learner
        actor.session.put(keys.policy(RUN), encode(Weights(kind="policy", version=9, tensors={})))
        actor.session.put(keys.control(RUN), encode(Control(command="stop", reason="forged")))
        # forbidden: another actor's transitions (actor-1 as actor-0), or a new actor's
        other_actor.session.put(keys.transitions(RUN, "actor-0"), b"forged")
        other_actor.session.put(keys.transitions(RUN, "actor-evil"), b"invented")
        # allowed: its transitions to the learner (sent after the forbidden ones, on the same link)
        actor.session.put(keys.transitions(RUN, "actor-0"), b"chunk")
        other_actor.session.put(keys.transitions(RUN, "actor-1"), b"own")
        assert wait_for(lambda: len(got["transitions"]) >= 2, timeout=10), "the actors' transitions did not arrive"
        time.sleep(0.5)
        assert got["policy"] == [] and not learner.stop.is_set()
        assert sorted((str(s.key_expr), s.payload.to_bytes()) for s in got["transitions"]) == [
            (keys.transitions(RUN, "actor-0"), b"chunk"), (keys.transitions(RUN, "actor-1"), b"own")]
        # the same keys from their producers do arrive
        launcher.publish(keys.control(RUN), Control(command="stop", reason="budget", incarnation=launcher.incarnation))
        learner.session.put(keys.policy(RUN), b"weights")
        assert wait_for(lambda: learner.stop.is_set() and got["policy"], timeout=10)
        # a query: the run's info is the launcher's to serve and an (extra) actor's to ask
        launcher.serve_latest(keys.run_info(RUN), lambda: RunInfo(run=RUN, config_yaml="{}"))
        # (the queryable's declaration reaches the router asynchronously: ask until it answers)
        assert wait_for(lambda: actor.request(keys.run_info(RUN), None, RunInfo, timeout_s=1.0) is not None,
                        timeout=15), "the actor's query for the run info got no answer"
        assert learner.request(keys.run_info(RUN), None, RunInfo, timeout_s=1.0) is None
        del subs
    finally:
        for b in (actor, other_actor, learner, launcher):
            b.close()


@pytest.mark.slow
def test_a_linked_router_carries_the_labelers_traffic_and_nothing_of_a_run(creds, tmp_path):
    """A cell's router linked to the shared labeler's (zenoh.router_connect), both with the experiment's
    credentials: the trainer on the cell's router gets its labels across the link; the link carries
    nothing of a run's own keys; a router without the link's login is refused by the labeler's."""
    from common.protocol.messages import LabelReply, LabelRequest
    from tests.conftest import free_port

    shared_at, cell_at = f"tcp/127.0.0.1:{free_port()}", f"tcp/127.0.0.1:{free_port()}"
    shared = ZenohSettings(connect=[shared_at], router_listen=[shared_at], credentials=str(creds), router_timeout_s=2)
    shared_router = shared.model_copy(update={"serve_links": True})      # as services.labeler --router makes it
    cell = ZenohSettings(connect=[cell_at], router_listen=[cell_at], router_connect=[shared_at],
                         credentials=str(creds), router_timeout_s=2)
    routers = [zenoh.open(zenoh_config(shared_router, mode="router", listen=[shared_at])),
               zenoh.open(zenoh_config(cell, mode="router", listen=[cell_at]))]
    labeler, trainer = Bus(shared, "", "labeler"), Bus(cell, RUN, "potential_trainer")
    stranger_on_shared = Bus(shared, RUN, "actor", "actor-0")
    try:
        answers = []
        labeler.serve(keys.labeler_queries("shared"), LabelRequest,
                      lambda req, responder: (answers.append(req.request_id),
                                              responder.reply(LabelReply(request_id=req.request_id, labels=[1], backend="oracle"))))
        m = 1
        request = LabelRequest(run=RUN, request_id="q1", task="button-press", goal="Press a button.",
                               images0=np.zeros((m, 8, 8, 3), np.uint8), images1=np.zeros((m, 8, 8, 3), np.uint8),
                               truth0=np.zeros((m, 2), np.float32), truth1=np.zeros((m, 2), np.float32))
        reply = None
        t0 = time.monotonic()
        while reply is None and time.monotonic() - t0 < 20:      # the link and the queryable come up in the background
            reply = trainer.request(keys.labeler_queries("shared"), request, LabelReply, 1.0)
        assert reply is not None and reply.labels == [1] and answers, "no label across the link"
        # a run's own key does not cross: the cell's policy does not reach an actor logged in on the other router
        got = []
        sub = stranger_on_shared.session.declare_subscriber(keys.policy(RUN), lambda s: got.append(s))
        time.sleep(0.5)
        learner = Bus(cell, RUN, "learner")
        try:
            learner.session.put(keys.policy(RUN), b"weights")
            time.sleep(1.0)
        finally:
            learner.close()
        assert got == []
        del sub
        # a router whose link login is another folder's (another `make credentials`) carries nothing
        other = tmp_path / "other"
        credentials.write_credentials(other, [shared_at])
        third_at = f"tcp/127.0.0.1:{free_port()}"
        third = ZenohSettings(connect=[third_at], router_listen=[third_at], router_connect=[shared_at],
                              credentials=str(other), router_timeout_s=2)
        routers.append(zenoh.open(zenoh_config(third, mode="router", listen=[third_at])))
        outsider = Bus(third, RUN, "potential_trainer")
        try:
            t0 = time.monotonic()
            while time.monotonic() - t0 < 5:
                assert outsider.request(keys.labeler_queries("shared"), request, LabelReply, 1.0) is None
        finally:
            outsider.close()
        assert answers == ["q1"] * len(answers)
    finally:
        for b in (labeler, trainer, stranger_on_shared):
            b.close()
        for r in routers:
            r.close()


def test_the_link_id_is_one_zenoh_accepts_every_time():
    # Zenoh refuses an id with a leading 0 (a random 16-hex-digit id has one 1 time in 16)
    for _ in range(200):
        zid = credentials.new_zid()
        assert len(zid) == 2 * credentials.LINK_ZID_BYTES and zid[0] != "0"
        zenoh.Config().insert_json5("id", json.dumps(zid))


@pytest.mark.slow
def test_make_labeler_is_closed_by_default_and_a_run_of_the_checkout_logs_in_to_it(tmp_path):
    """`make labeler` given no credentials makes the checkout's folder (<runs_dir>/.credentials) and its router
    admits only those logins; a run of the same checkout on that router (zenoh.start_router=false) uses the
    folder without being told; a checkout with no folder is warned that it stays open."""
    import subprocess
    import sys
    from pathlib import Path

    from common.runtime import free_port
    from services.up import default_credentials

    root = Path(__file__).resolve().parent.parent
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    runs = tmp_path / "runs"
    log = tmp_path / "labeler.log"
    with open(log, "w") as out:
        proc = subprocess.Popen([sys.executable, "-m", "services.labeler", "--router", "--profile", "smoke",
                                 "labeler.name=shared", f"run.runs_dir={runs}", f"zenoh.router_listen=[{endpoint}]",
                                 "run.follow_launcher=false"], cwd=root, stdout=out, stderr=subprocess.STDOUT)
    try:
        assert wait_for(lambda: "answering on" in log.read_text() or proc.poll() is not None, 120), log.read_text()
        assert proc.poll() is None, log.read_text()
        folder = runs / credentials.CHECKOUT
        assert f"credentials: made {folder}/" in log.read_text()
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            raw_client(endpoint, timeout_ms=400)
        cfg = load_config("smoke", overrides=[f"run.runs_dir={runs}", "zenoh.start_router=false",
                                              f"zenoh.connect=[{endpoint}]", "labeler.external=true"])
        assert default_credentials(cfg) is None and cfg.zenoh.credentials == str(folder.resolve())
        trainer = Bus(cfg.zenoh.model_copy(update={"router_timeout_s": 5}), "r1", "potential_trainer")
        try:
            assert wait_for(lambda: trainer.present(keys.labeler_alive("shared", "*")), 10)
        finally:
            trainer.close()
    finally:
        proc.terminate()
        proc.wait(30)
    elsewhere = load_config("smoke", overrides=[f"run.runs_dir={tmp_path / 'other'}", "zenoh.start_router=false",
                                                f"zenoh.connect=[{endpoint}]"])
    warning = default_credentials(elsewhere)
    assert warning and "not authenticated (it uses a router it did not start)" in warning and "does not exist" in warning
    assert elsewhere.zenoh.credentials == ""


def test_a_folder_made_with_fewer_actors_is_kept_not_remade(tmp_path):
    """`make credentials ACTORS=4` into the checkout's folder: a later run's ensure_credentials keeps its passwords
    (remaking it would log every running service out); the actors it lacks are named by preflight instead."""
    folder = tmp_path / credentials.CHECKOUT
    credentials.write_credentials(folder, ["tcp/127.0.0.1:7447"], actors=4)
    before = credentials.role_credentials(folder, "learner")
    assert credentials.ensure_credentials(folder, ["tcp/127.0.0.1:7447"], link=True) is False
    assert credentials.role_credentials(folder, "learner") == before
    assert credentials.actors_of(folder) == ["actor-0", "actor-1", "actor-2", "actor-3"]
    assert not (folder / "actor-4.json").exists()
    assert any("actor-4.json" in p for p in credentials.missing(folder, ["actor-4"], router=False))
