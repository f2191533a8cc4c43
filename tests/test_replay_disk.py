"""Disk-backed replay: the same samples as the in-memory one, bit for bit — after the ring wraps,
across a close/reopen, and after a crash that threw away everything since the last commit."""

import numpy as np
import pytest

from common.data.replay import ReplayBuffer, Transitions

IMG = (6, 6, 3)
OBS, ACT = 5, 2


def potential(offset: float):
    """A Φ that depends on every pixel of each image alone (so batching cannot change a bit of it)."""
    return lambda images: images.reshape(len(images), -1).astype(np.float32).mean(1) / 255 + offset


class Streams:
    """Chunks of two interleaved actor streams with short episodes, some terminated, some truncated."""

    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)
        self.state = {"a": [0, 0, True], "b": [0, 0, True]}     # episode, steps left, next row opens one

    def chunk(self) -> tuple[str, Transitions]:
        rng = self.rng
        stream = "ab"[int(rng.integers(2))]
        st = self.state[stream]
        n = int(rng.integers(1, 8))
        episode, start, term, trunc = (np.zeros(n, np.int64), np.zeros(n, bool), np.zeros(n, bool), np.zeros(n, bool))
        starts = 0
        for i in range(n):
            if st[2]:
                st[1], st[2] = int(rng.integers(1, 9)), False
                start[i] = True
                starts += 1
            episode[i] = st[0]
            st[1] -= 1
            if st[1] == 0:
                (term if rng.random() < 0.3 else trunc)[i] = True
                st[0], st[2] = st[0] + 1, True
        return stream, Transitions(
            rng.normal(size=(n, OBS)).astype(np.float32), rng.uniform(-1, 1, (n, ACT)).astype(np.float32),
            (rng.random(n) < 0.2).astype(np.float32), rng.normal(size=(n, OBS)).astype(np.float32), term, trunc,
            episode, start, rng.integers(0, 256, (n, *IMG), dtype=np.uint8),
            rng.integers(0, 256, (starts, *IMG), dtype=np.uint8), rng.normal(size=n).astype(np.float32))


def memory_buffer(capacity=50):
    return ReplayBuffer(capacity, OBS, ACT, IMG, gamma=0.9, seed=3)


def disk_buffer(folder, capacity=50, slack=20):
    return ReplayBuffer(capacity, OBS, ACT, IMG, gamma=0.9, seed=3, folder=folder, slack=slack)


def assert_same(mem: ReplayBuffer, disk: ReplayBuffer, batch: int = 64) -> None:
    assert (mem.size, mem.inserted, mem.version) == (disk.size, disk.inserted, disk.version)
    for a, b in zip(mem.potentials(mem.live_slots()), disk.potentials(disk.live_slots())):
        assert a.tobytes() == b.tobytes()
    bm, bd = mem.sample(batch), disk.sample(batch)
    for name, a, b in zip(bm._fields, bm, bd):
        assert a.dtype == b.dtype and a.tobytes() == b.tobytes(), name
    np.testing.assert_array_equal(mem.episode_id[mem.last_sampled], disk.episode_id[disk.last_sampled])


def add(buf: ReplayBuffer, stream: str, rows: Transitions) -> None:
    if buf.needs_commit(len(rows.obs)):
        buf.commit({})
    buf.add(stream, rows)


def test_disk_gives_the_same_samples_as_memory_through_wraps_relabels_reopen_and_a_crash(tmp_path):
    streams = Streams(0)
    mem, disk = memory_buffer(), disk_buffer(tmp_path)
    version = 0

    def step(n_chunks: int, relabel_every: int = 0, also=None):
        nonlocal version
        for c in range(n_chunks):
            stream, rows = streams.chunk()
            for buf in (mem, disk, *(also or ())):
                add(buf, stream, rows)
            if relabel_every and c % relabel_every == 0 and not mem.relabel_pending:
                version += 1
                for buf in (mem, disk):
                    buf.begin_relabel(version, potential(version / 10))
            for buf in (mem, disk):
                if buf.relabel_pending and buf.relabel_step(7) and buf is disk:
                    disk.commit({})           # a completed relabel is committed before the next begins
            assert_same(mem, disk)

    step(40, relabel_every=9)                 # ~160 rows into 50 slots: wrapped, relabelled while wrapping
    assert mem.inserted > 2 * mem.capacity and mem.relabels >= 2
    while mem.relabel_pending:
        for buf in (mem, disk):
            buf.relabel_step(7)
    disk.commit({"note": "mine"})
    disk.close()
    disk = disk_buffer(tmp_path)              # a close and reopen
    assert disk.extra == {"note": "mine"}
    disk.restore_potential(version, potential(version / 10))
    assert_same(mem, disk)
    step(30, relabel_every=7)
    while mem.relabel_pending:
        for buf in (mem, disk):
            if buf.relabel_step(7) and buf is disk:
                disk.commit({})
    disk.commit({"at": disk.inserted})
    # a crash: rows (and a relabel) after the commit are lost, and the reopened buffer is the committed one
    for _ in range(2):                        # at most 14 rows: within the slack
        disk.add(*streams.chunk())
    disk.begin_relabel(version + 1, potential(9.0))
    disk.relabel_step(1000)
    assert disk.version == version + 1
    disk.close()
    del disk
    disk = disk_buffer(tmp_path)
    assert disk.extra["at"] == disk.inserted == mem.inserted and disk.version == version
    disk.restore_potential(version, potential(version / 10))
    streams = Streams(1)                      # what comes after the crash (both buffers get it)
    assert_same(mem, disk)
    step(40, relabel_every=11)
    assert len(disk._pool) > 16, "the first-image pool grew (into a new file) along the way"


def test_commits_are_needed_within_the_slack(tmp_path):
    disk = disk_buffer(tmp_path, capacity=10, slack=5)
    row = Transitions(np.zeros((1, OBS), np.float32), np.zeros((1, ACT), np.float32), np.zeros(1, np.float32),
                      np.zeros((1, OBS), np.float32), np.zeros(1, bool), np.zeros(1, bool), np.zeros(1, np.int64),
                      np.zeros(1, bool), np.zeros((1, *IMG), np.uint8), np.zeros((0, *IMG), np.uint8))
    for _ in range(5):
        disk.add("a", row)
    assert disk.needs_commit(1)
    with pytest.raises(RuntimeError, match="commit first"):
        disk.add("a", row)
    disk.commit({})
    disk.add("a", row)


def test_reopen_with_other_settings_is_refused(tmp_path):
    disk = disk_buffer(tmp_path)
    disk.commit({})
    disk.close()
    with pytest.raises(ValueError, match="remove that folder"):
        disk_buffer(tmp_path, capacity=60)


def test_disk_buffer_keeps_the_large_arrays_in_files(tmp_path):
    disk = disk_buffer(tmp_path)
    names = {p.name for p in tmp_path.glob("*.npy")}
    assert {"next_image.npy", "obs.npy", "next_obs.npy", "action.npy", "phi-0.npy", "phi-1.npy"} <= names
    assert isinstance(disk.next_image.base, np.memmap) or disk.next_image.base is not None


def test_a_finished_runs_store_is_removed_whole_and_nothing_else_is(tmp_path):
    from common.data.replay import remove_store

    store = tmp_path / "replay"
    disk = disk_buffer(store)
    disk.commit({})
    disk.close()
    (store / "potential-v3.pt").write_bytes(b"r_psi")               # as the learner keeps beside it
    assert remove_store(store) > 0 and not store.exists()           # the bytes its sparse files held
    assert remove_store(store) is None                               # absent: nothing to do
    disk_buffer(store).close()
    (store / "notes.txt").write_text("mine")                         # a file no store writes: leave it all
    assert remove_store(store) is None and (store / "obs.npy").exists() and (store / "notes.txt").exists()


# ----------------------------------------------------------------------------- the learner around it
def _core_cfg(tmp_path, *overrides):
    from common.config import load_config

    return load_config("smoke", overrides=[f"run.runs_dir={tmp_path}", "run.name=disk", "sac.replay_storage=disk",
                                           "sac.initial_exploration_steps=0", "sac.batch_size=8", *overrides])


def _live_obs(core) -> np.ndarray:
    return core.buffer.obs[core.buffer.live_slots()]


def test_a_killed_learner_reopens_every_acknowledged_transition_and_takes_the_rest_again(tmp_path):
    from common.cores.learner import LearnerCore, preference_model
    from common.protocol.messages import Weights
    from common.protocol.weights import tensors_of
    from tests.test_cores import _chunks

    cfg = _core_cfg(tmp_path, "sac.updates_per_step=1", "potential.channels=[4,4,4,4]")
    chunks = _chunks(cfg, 6, image_size=48, episode_steps=40)
    core = LearnerCore(cfg, "before")
    w = Weights(kind="potential", version=1, tensors=tensors_of(preference_model(cfg).state_dict()))
    core.on_potential(w)
    while core.relabel_slice() is None:
        pass
    for c in chunks[:4]:
        assert core.ingest(c) is None
    while core.can_update():
        core.update()
    credit = core.credit()
    stream = chunks[0].stream
    assert credit.acked == {stream: 3} and core.buffer.version == 1
    for c in chunks[4:]:                    # taken, never acknowledged: the actor still holds them
        core.ingest(c)
    phi_before = core.buffer.potentials(core.buffer.live_slots()[:100])
    updates_before = core.sac.updates
    del core                                # SIGKILL: no checkpoint, no close

    again = LearnerCore(cfg, "after")
    assert again.resumed and again.buffer.size == again.env_steps == 100 == again.restored_size
    assert again.ledger.acked == {stream: 3} and again.buffer.version == 1
    assert again.updates_owed == updates_before      # SAC had no checkpoint: its updates are owed again
    np.testing.assert_array_equal(_live_obs(again), np.concatenate([c.obs for c in chunks[:4]]))
    for a, b in zip(phi_before, again.buffer.potentials(again.buffer.live_slots())):
        assert a.tobytes() == b.tobytes()
    again.on_potential(w)                   # the trainer's newest is the version 𝓑 holds: no relabel
    assert not again.buffer.relabel_pending
    for c in chunks:                        # the actor re-sends what was not acknowledged (and more, late)
        assert again.ingest(c) is None
    assert again.admission.duplicates == 4 and again.env_steps == again.buffer.size == 150
    np.testing.assert_array_equal(_live_obs(again), np.concatenate([c.obs for c in chunks]))
    again.update()
    sampled = again.buffer.episode_id[again.buffer.last_sampled]
    assert (sampled < again._restored_episodes).any(), "it trains on transitions from before the restart"
    assert 0 < again.report({}, 0.0)["replay/sampled_restored"] <= 1


def test_a_chunk_partly_in_the_replay_at_the_kill_gets_only_its_rest_taken(tmp_path):
    from common.cores.learner import LearnerCore
    from tests.test_cores import _chunks

    cfg = _core_cfg(tmp_path, "run.method=dense", "eval.every_steps=60")
    chunks = _chunks(cfg, 4)
    core = LearnerCore(cfg, "before")
    for c in chunks:                        # 60 taken (10 rows of chunk 2), the rest held for the evaluation
        core.ingest(c)
    assert core.env_steps == 60 and core.ledger.partial == {(chunks[2].stream, 2): 10}
    core.commit()
    del core
    again = LearnerCore(cfg, "after")
    assert again.env_steps == again.buffer.size == 60 and again.ledger.partial == {(chunks[2].stream, 2): 10}
    for c in chunks:
        again.ingest(c)
    while again.can_update():
        again.update()
    assert again.eval_snapshot() is not None and again.env_steps == again.buffer.size == 100
    np.testing.assert_array_equal(_live_obs(again), np.concatenate([c.obs for c in chunks]))


def test_after_a_machine_crash_only_a_flushed_commit_is_reopened(tmp_path, monkeypatch):
    import common.data.replay

    streams = Streams(3)
    disk = disk_buffer(tmp_path)
    for _ in range(4):
        add(disk, *streams.chunk())
    n = disk.size
    disk.commit({"flushed": True}, durable=True)
    disk.close()
    monkeypatch.setattr(common.data.replay, "boot_id", lambda: "another boot")
    disk = disk_buffer(tmp_path)              # flushed to the disk: kept across a reboot
    assert disk.size == n and disk.extra == {"flushed": True}
    add(disk, *streams.chunk())
    disk.commit({"flushed": False})
    disk.close()
    monkeypatch.setattr(common.data.replay, "boot_id", lambda: "a third boot")
    disk = disk_buffer(tmp_path)              # only in the page cache of a boot that is gone: starts empty
    assert disk.size == 0 and disk.extra is None
    add(disk, *streams.chunk())
    assert disk.size > 0


def test_a_store_larger_than_the_free_disk_is_refused_before_the_run_starts(tmp_path, monkeypatch):
    """Its files are sparse, so a disk that fills up later would kill the learner with SIGBUS mid-run:
    the whole size must be free at the start — the launcher's preflight says so, and so does the buffer."""
    import shutil

    from common.config import load_config
    from common.cores.launcher import preflight
    from common.data.replay import store_bytes, store_settings

    cfg = load_config("smoke", overrides=["sac.replay_storage=disk", f"run.runs_dir={tmp_path}", "run.name=big",
                                          "sac.replay_capacity=200000", "env.image_size=300"])
    st = store_settings(cfg)
    need = store_bytes(st["capacity"] + st["slack"], st["obs_dim"], st["act_dim"], st["image_shape"])
    assert need > 54e9                               # the paper's 200k images of 300 × 300 × 3
    real = shutil.disk_usage
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=need - 1))
    problems = preflight(cfg)
    assert any("replay on disk needs" in p and "sac.replay_storage=memory" in p for p in problems), problems
    with pytest.raises(ValueError, match="replay on disk needs"):
        ReplayBuffer(st["capacity"], st["obs_dim"], st["act_dim"], st["image_shape"], 0.99, folder=st["folder"],
                     slack=st["slack"])
    assert not (st["folder"] / "next_image.npy").exists()           # refused before any file was made
    monkeypatch.setattr(shutil, "disk_usage", lambda p: real(p)._replace(free=need))
    assert not any("replay on disk" in p for p in preflight(cfg))
    assert not any("replay on disk" in p for p in preflight(load_config("smoke", overrides=[f"run.runs_dir={tmp_path}"])))


@pytest.mark.parametrize("status, keep, gone", [("ok", False, True), ("ok", True, False), ("failed", False, False),
                                               ("interrupted", False, False)])
def test_the_launcher_deletes_the_replay_only_of_a_run_that_ended_ok(tmp_path, status, keep, gone):
    from services.up import Launcher

    cfg = _core_cfg(tmp_path, f"sac.keep_replay={str(keep).lower()}")
    store = cfg.run_dir() / "replay"
    disk_buffer(store).close()
    said = Launcher(cfg, cfg.run_dir(), profile="smoke")._finish_replay(status)
    assert store.exists() != gone, said
    assert said.startswith("deleted" if gone else "kept"), said
    memory = _core_cfg(tmp_path, "sac.replay_storage=memory")
    assert Launcher(memory, memory.run_dir(), profile="smoke")._finish_replay("ok") == "in memory"
