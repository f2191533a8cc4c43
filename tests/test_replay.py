"""Replay buffer: wrap-around, full relabel after wrapping, Φ(s)/Φ(s') links, terminated ≠ truncated."""

import numpy as np
import pytest

from common.data.replay import ReplayBuffer, Transitions

IMG = (4, 4, 3)


def image_of(value: int) -> np.ndarray:
    return np.full(IMG, value % 256, np.uint8)


def feed(buf: ReplayBuffer, stream: str, episode: int, start_value: int, values: list[int], *,
         first: bool, last_truncated: bool = False, last_terminated: bool = False) -> None:
    """One chunk: transitions whose s' images carry ``values``; the reset image carries start_value."""
    n = len(values)
    obs = np.arange(n, dtype=np.float32)[:, None].repeat(3, 1)
    term = np.zeros(n, bool)
    trunc = np.zeros(n, bool)
    term[-1], trunc[-1] = last_terminated, last_truncated
    start = np.zeros(n, bool)
    start[0] = first
    buf.add(stream, Transitions(obs, np.zeros((n, 2), np.float32), np.zeros(n, np.float32), obs + 1, term, trunc,
                                np.full(n, episode), start, np.stack([image_of(v) for v in values]),
                                np.stack([image_of(start_value)]) if first else np.zeros((0, *IMG), np.uint8)))


def value_potential(offset: float):
    """Φ that reads the image's pixel value back: Φ(I) = value/1000 + offset."""
    return lambda images: images[:, 0, 0, 0].astype(np.float32) / 1000 + offset


def test_wraps_around_and_keeps_the_newest():
    buf = ReplayBuffer(5, 3, 2, IMG, gamma=0.99)
    feed(buf, "a", 0, 0, [1, 2, 3, 4, 5, 6, 7], first=True)
    assert buf.size == 5 and buf.pos == 2 and buf.inserted == 7
    assert sorted(buf.next_image[:, 0, 0, 0].tolist()) == [3, 4, 5, 6, 7]


def test_relabel_after_wrapping_changes_every_stored_phi_and_links_s_to_previous_image():
    buf = ReplayBuffer(6, 3, 2, IMG, gamma=0.99)
    feed(buf, "a", 0, 10, [11, 12, 13, 14], first=True)
    feed(buf, "a", 0, 10, [15, 16, 17, 18], first=False)      # wraps: 11, 12 overwritten
    assert buf.size == 6 and buf.pos == 2
    buf.begin_relabel(1, value_potential(0.0))
    while not buf.relabel_step(2):
        pass
    idx = np.arange(6)
    phi_s, phi_next = buf.potentials(idx)
    values = buf.next_image[idx, 0, 0, 0].astype(int)
    np.testing.assert_allclose(phi_next, values / 1000, rtol=1e-6)
    np.testing.assert_allclose(phi_s, (values - 1) / 1000, rtol=1e-6)   # s image is the previous s'
    before = np.concatenate(buf.potentials(idx))
    buf.begin_relabel(2, value_potential(0.5))
    while not buf.relabel_step(4):
        pass
    after = np.concatenate(buf.potentials(idx))
    assert buf.version == 2 and buf.relabels == 2
    assert (after != before).all(), "every stored Φ(s) and Φ(s'), wrapped slots included, must change"
    np.testing.assert_allclose(after - before, 0.5, rtol=1e-5)


def test_first_transition_uses_reset_image_and_inherits_when_predecessor_evicted():
    buf = ReplayBuffer(3, 3, 2, IMG, gamma=0.99)
    buf.begin_relabel(1, value_potential(0.0))
    buf.relabel_step(10)
    feed(buf, "a", 0, 100, [101, 102], first=True)
    slot0 = 0
    phi_s, _ = buf.potentials(np.array([slot0]))
    assert phi_s[0] == pytest.approx(0.100)                      # reset image
    feed(buf, "a", 0, 100, [103, 104], first=False)              # evicts 101; 102 now first live
    live = {int(buf.next_image[j, 0, 0, 0]): j for j in range(3)}
    phi_s, _ = buf.potentials(np.array([live[102]]))
    assert phi_s[0] == pytest.approx(0.101)                      # inherited image of the evicted s'
    buf.begin_relabel(2, value_potential(0.2))
    buf.relabel_step(10)
    phi_s, _ = buf.potentials(np.array([live[102], live[103], live[104]]))
    np.testing.assert_allclose(phi_s, [0.301, 0.302, 0.303], rtol=1e-6)


def test_terminated_and_truncated_kept_apart_and_terminal_potential_zero():
    buf = ReplayBuffer(10, 3, 2, IMG, gamma=0.5)
    buf.begin_relabel(1, value_potential(0.0))
    buf.relabel_step(10)
    feed(buf, "a", 0, 0, [10, 20], first=True, last_truncated=True)
    feed(buf, "a", 1, 30, [40, 50], first=True, last_terminated=True)
    assert buf.truncated[:4].tolist() == [False, True, False, False]
    assert buf.terminated[:4].tolist() == [False, False, False, True]
    phi_s, phi_next = buf.potentials(np.arange(4))
    np.testing.assert_allclose(phi_next, [0.010, 0.020, 0.040, 0.0], rtol=1e-6)   # Φ(terminal) = 0
    np.testing.assert_allclose(phi_s, [0.0, 0.010, 0.030, 0.040], rtol=1e-6)
    b = buf.sample(200)
    assert set(b.terminated.tolist()) <= {0.0, 1.0}
    # sampled shaped rewards are exactly r + γΦ(s') − Φ(s) for the sampled rows
    allowed = {round(float(x), 6) for x in 0.5 * phi_next - phi_s}
    assert {round(float(x), 6) for x in b.reward} <= allowed


def test_streams_interleave_without_mixing_episodes():
    buf = ReplayBuffer(20, 3, 2, IMG, gamma=0.99)
    feed(buf, "a", 0, 100, [101, 102], first=True)
    feed(buf, "b", 0, 200, [201, 202], first=True)
    feed(buf, "a", 0, 100, [103], first=False)
    buf.begin_relabel(1, value_potential(0.0))
    buf.relabel_step(100)
    phi_s, _ = buf.potentials(np.arange(5))
    np.testing.assert_allclose(phi_s, [0.100, 0.101, 0.200, 0.201, 0.102], rtol=1e-6)


def test_inserts_during_a_relabel_get_the_new_potential():
    buf = ReplayBuffer(50, 3, 2, IMG, gamma=0.99)
    feed(buf, "a", 0, 0, list(range(1, 21)), first=True)
    buf.begin_relabel(1, value_potential(0.0))
    assert not buf.relabel_step(5)
    feed(buf, "a", 0, 0, [21, 22], first=False)
    while not buf.relabel_step(5):
        pass
    phi_s, phi_next = buf.potentials(np.arange(22))
    np.testing.assert_allclose(phi_next, np.arange(1, 23) / 1000, rtol=1e-6)


def test_rejects_bad_construction():
    with pytest.raises(ValueError):
        ReplayBuffer(0, 3, 2, IMG, gamma=0.99)
    with pytest.raises(ValueError):
        ReplayBuffer(5, 3, 2, (4, 4), gamma=0.99)


def _two_step_buffer(mode: str) -> ReplayBuffer:
    buf = ReplayBuffer(4, 3, 2, IMG, gamma=0.5, reward_mode=mode)
    n = 2
    obs = np.zeros((n, 3), np.float32)
    buf.add("a", Transitions(obs, np.zeros((n, 2), np.float32), np.array([0.0, 1.0], np.float32), obs,
                             np.zeros(n, bool), np.zeros(n, bool), np.zeros(n), np.array([True, False]),
                             np.stack([image_of(100), image_of(250)]), np.stack([image_of(200)]),
                             dense_reward=np.array([-0.7, -0.1], np.float32)))
    buf.begin_relabel(1, value_potential(0.0))
    buf.relabel_step(10)
    return buf


def _rewards(buf: ReplayBuffer) -> dict[float, float]:
    """sparse reward → training reward, over many samples (rows are told apart by their sparse reward)."""
    b = buf.sample(100)
    return {float(r): float(t) for r, t in zip(b.sparse_reward, b.reward)}


def test_reward_modes_hand_computed():
    # row 0: s = reset image (Φ 0.2), s' image 0.1, r = 0, dense −0.7
    # row 1: s = row 0's s' (Φ 0.1), s' image 0.25, r = 1, dense −0.1 ; γ = 0.5
    assert _rewards(_two_step_buffer("pbrs")) == pytest.approx({0.0: 0.5 * 0.1 - 0.2, 1.0: 1 + 0.5 * 0.25 - 0.1})
    assert _rewards(_two_step_buffer("learned")) == pytest.approx({0.0: 0.1, 1.0: 1.25})   # r + v(s')
    assert _rewards(_two_step_buffer("dense")) == pytest.approx({0.0: -0.7, 1.0: -0.1})
    assert _rewards(_two_step_buffer("sparse")) == pytest.approx({0.0: 0.0, 1.0: 1.0})


def test_unknown_reward_mode_rejected():
    with pytest.raises(ValueError, match="reward_mode"):
        ReplayBuffer(4, 3, 2, IMG, gamma=0.5, reward_mode="magic")


def test_buffer_without_images_costs_no_image_memory():
    buf = ReplayBuffer(1000, 39, 4, (0, 0, 3), gamma=0.99, reward_mode="sparse")
    assert buf.next_image.nbytes == 0


def test_an_episode_head_evicted_before_the_relabel_reached_it_gets_the_new_phi():
    buf = ReplayBuffer(6, 3, 2, IMG, gamma=0.99)
    buf.begin_relabel(1, value_potential(0.0))
    buf.relabel_step(10)
    feed(buf, "a", 0, 10, [11, 12, 13, 14, 15, 16], first=True)
    buf.begin_relabel(2, value_potential(0.5))
    feed(buf, "a", 0, 10, [17, 18], first=False)          # evicts 11 and 12 before the relabel read them
    while not buf.relabel_step(2):
        pass
    live = buf.live_slots()
    phi_s, phi_next = buf.potentials(live)
    np.testing.assert_allclose(phi_s, np.arange(12, 18) / 1000 + 0.5, rtol=1e-6)   # Φ(s) of 13 is Φ_v2(image 12)
    np.testing.assert_allclose(phi_next, np.arange(13, 19) / 1000 + 0.5, rtol=1e-6)


def test_no_relabel_step_evaluates_more_than_its_slice_first_images_included():
    """Φ over the episodes' first images is sliced too: at paper scale a relabel's end must not stall
    SAC on hundreds of first images in one batch."""
    buf = ReplayBuffer(40, 3, 2, IMG, gamma=0.99)
    for ep in range(10):                                  # 10 episodes of 3: 10 reset images in the pool
        feed(buf, f"s{ep}", 0, 100 + ep, [10 * ep + 1, 10 * ep + 2, 10 * ep + 3], first=True, last_truncated=True)
    sizes = []
    phi = value_potential(0.25)
    buf.begin_relabel(1, lambda images: sizes.append(len(images)) or phi(images))
    steps = 1
    while not buf.relabel_step(4):
        steps += 1
    assert max(sizes) <= 4 and sum(sizes) == 30 + 10, sizes      # every s' image and every first image once
    assert steps == 10
    idx = np.arange(buf.size)
    phi_s, _ = buf.potentials(idx)
    firsts = buf.prev[idx] < 0
    np.testing.assert_allclose(phi_s[firsts], np.arange(100, 110) / 1000 + 0.25, rtol=1e-6)
