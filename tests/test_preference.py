"""Bradley–Terry cross-entropy (Eq. 3) and MAE (Eq. 4) on hand-computed values; the CNN shape."""

import math

import numpy as np
import pytest
import torch

from common.algo.preference import Potential, PreferenceCNN, bradley_terry_ce, preference_accuracy, preference_mae


def test_bt_ce_hand_computed():
    s0 = torch.tensor([0.0, 1.0])
    s1 = torch.tensor([0.0, 0.0])
    y = torch.tensor([0, 1])
    # pair 1: P[σ⁰≻σ¹] = 1/2, y=0 → −log ½ ; pair 2: P[σ¹≻σ⁰] = σ(−1), y=1 → −log σ(−1) = log(1+e)
    expected = (math.log(2.0) + math.log(1.0 + math.e)) / 2
    assert float(bradley_terry_ce(s0, s1, y)) == pytest.approx(expected, rel=1e-6)


def test_bt_ce_excludes_no_preference():
    s0 = torch.tensor([0.0, 5.0, -3.0])
    s1 = torch.tensor([0.0, 0.0, 2.0])
    with_nopref = bradley_terry_ce(s0, s1, torch.tensor([0, -1, -1]))
    assert float(with_nopref) == pytest.approx(math.log(2.0), rel=1e-6)
    assert float(bradley_terry_ce(s0, s1, torch.tensor([-1, -1, -1]))) == 0.0


def test_bt_ce_gradient_moves_scores_towards_label():
    s0 = torch.zeros(1, requires_grad=True)
    s1 = torch.zeros(1, requires_grad=True)
    bradley_terry_ce(s0, s1, torch.tensor([1])).backward()
    assert s0.grad.item() == pytest.approx(0.5) and s1.grad.item() == pytest.approx(-0.5)


def test_mae_hand_computed():
    s0 = torch.tensor([math.log(3.0), 0.0, 9.0])
    s1 = torch.tensor([0.0, 0.0, 0.0])
    y = torch.tensor([0, 1, -1])
    # pair 1: P0 = σ(ln 3) = 3/4, P1 = 1/4, y=0 → ½(| |0−1| − 3/4 | + |0 − 1/4|) = ½(1/4 + 1/4) = 1/4
    # pair 2: P0 = P1 = 1/2, y=1 → ½(|0 − 1/2| + |1 − 1/2|) = 1/2 ; pair 3 excluded
    assert float(preference_mae(s0, s1, y)) == pytest.approx((0.25 + 0.5) / 2, rel=1e-6)


def test_accuracy_counts_only_labelled_pairs():
    s0, s1 = torch.tensor([1.0, 0.0, 0.0]), torch.tensor([0.0, 1.0, 1.0])
    assert preference_accuracy(s0, s1, torch.tensor([0, 0, -1])) == pytest.approx(0.5)


def test_cnn_paper_architecture_and_potential_range():
    net = PreferenceCNN(84)
    convs = [m for m in net.conv if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size[0] for c in convs] == [5, 3, 3, 3]
    assert [c.out_channels for c in convs] == [16, 32, 64, 128]
    assert [c.stride[0] for c in convs] == [3, 2, 2, 2]
    images = np.random.default_rng(0).integers(0, 256, (5, 84, 84, 3), dtype=np.uint8)
    phi = Potential(net, lam=0.9)(images)
    assert phi.shape == (5,) and (phi > 0).all() and (phi < 0.9).all()


def test_cnn_rejects_too_small_images():
    with pytest.raises(ValueError, match="too small"):
        PreferenceCNN(32)


@pytest.mark.slow
def test_cnn_learns_a_preference_from_labels():
    """r_ψ trained with Eq. 3 ranks brighter images higher when labels say so."""
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    net = PreferenceCNN(48, channels=(8, 8, 16, 16))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    def batch(n):
        a, b = rng.integers(0, 256, n), rng.integers(0, 256, n)
        i0 = np.broadcast_to(a[:, None, None, None], (n, 48, 48, 3)).astype(np.uint8)
        i1 = np.broadcast_to(b[:, None, None, None], (n, 48, 48, 3)).astype(np.uint8)
        return torch.from_numpy(i0.copy()), torch.from_numpy(i1.copy()), torch.from_numpy((b > a).astype(np.int64))
    for _ in range(150):
        x0, x1, y = batch(32)
        loss = bradley_terry_ce(net(x0), net(x1), y)
        opt.zero_grad()
        loss.backward()
        opt.step()
    x0, x1, y = batch(200)
    with torch.no_grad():
        assert preference_accuracy(net(x0), net(x1), y) > 0.9


def test_resnet18_scores_images_and_has_resnet18_depth():
    from common.algo.preference import PreferenceResNet18, build_preference_model

    net = build_preference_model(64, (), (), (), "resnet18")
    assert isinstance(net, PreferenceResNet18)
    convs = [m for m in net.modules() if isinstance(m, torch.nn.Conv2d) and m.kernel_size != (1, 1)]
    assert len(convs) == 17                      # 1 stem + 8 basic blocks × 2: the "18" with the head
    net.eval()
    x = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (3, 64, 64, 3), dtype=np.uint8))
    assert net(x).shape == (3,)
    with pytest.raises(ValueError, match="unknown preference model"):
        build_preference_model(64, (), (), (), "vit")


def test_reference_cnn_matches_rl_vlm_f_layer_for_layer():
    """RL-VLM-F's image reward CNN at 300 px (its conv_net.CNN via gen_image_net): Conv(3→16, 5, s3),
    ReLU, Conv(16→32, 3, s2), ReLU, Conv(32→64, 3, s2), ReLU, Conv(64→128, 3, s2), ReLU, flatten
    (128·11·11 = 15,488), Linear(15,488→1): 1,216 + 4,640 + 18,496 + 73,856 + 15,489 = 113,697
    parameters (without the 480 BatchNorm parameters the reference builds and never uses)."""
    net = PreferenceCNN(300)
    layers = [type(m).__name__ for m in list(net.conv) + list(net.head)]
    assert layers == ["Conv2d", "ReLU"] * 4 + ["Flatten", "Linear"]
    assert [p.numel() for p in net.parameters()] == [1200, 16, 4608, 32, 18432, 64, 73728, 128, 15488, 1]
    assert sum(p.numel() for p in net.parameters()) == 113_697
    assert all(float(c.bias.detach().abs().max()) == 0.0 for c in net.conv if isinstance(c, torch.nn.Conv2d))
    assert float(net.head[1].weight.detach().abs().max()) <= 1e-3
    assert net.bounded_scores
    old = PreferenceCNN(300, head="mlp")
    assert sum(p.numel() for p in old.parameters()) == 113_697 - 15_489 + 15_488 * 256 + 256 + 257
    assert not old.bounded_scores


def test_resnet18_has_torchvisions_resnet18_layout():
    from common.algo.preference import PreferenceResNet18

    net = PreferenceResNet18(64)
    assert sum(p.numel() for p in net.parameters()) == 11_177_025   # torchvision resnet18(num_classes=1)


def test_the_loss_sees_the_sigmoid_output_and_phi_is_lambda_sigma():
    from common.algo.preference import loss_scores

    net = PreferenceCNN(48, channels=(8, 8, 16, 16))
    f = torch.tensor([-2.0, 0.0, 3.0])
    assert torch.allclose(loss_scores(net, f), torch.sigmoid(f))
    assert torch.equal(loss_scores(PreferenceCNN(48, channels=(8, 8, 16, 16), head="mlp"), f), f)
    images = np.random.default_rng(0).integers(0, 256, (4, 48, 48, 3), dtype=np.uint8)
    with torch.no_grad():
        raw = net(torch.from_numpy(images)).numpy()
    assert np.allclose(Potential(net, lam=0.9)(images), 0.9 / (1 + np.exp(-raw)), atol=1e-6)   # Eq. 5


def _phi_reference(net, images, lam):
    with torch.no_grad():
        return lam / (1 + np.exp(-net(torch.from_numpy(np.ascontiguousarray(images))).numpy()))


def test_potential_batches_a_memory_mapped_store_without_changing_phi(tmp_path):
    """Batches of 4 over 11 images read from a np.memmap (a disk-backed replay's store) give the
    one-batch Φ; an empty slice gives an empty result."""
    net = PreferenceCNN(48, channels=(8, 8, 16, 16))
    images = np.random.default_rng(1).integers(0, 256, (11, 48, 48, 3), dtype=np.uint8)
    store = np.memmap(tmp_path / "images.u8", np.uint8, "w+", shape=images.shape)
    store[:] = images
    store.flush()
    pot = Potential(net, lam=0.7, batch=4)
    np.testing.assert_allclose(pot(store), _phi_reference(net, images, 0.7), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(pot(store[3:10]), _phi_reference(net, images[3:10], 0.7), rtol=1e-5, atol=1e-6)
    assert pot(store[:0]).shape == (0,)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_potential_on_cuda_streams_the_same_phi():
    """The double-buffered CUDA path (pinned chunks of 3, copy stream) equals the CPU Φ, also when the
    image count is not a multiple of the chunk and across calls reusing the buffers."""
    net = PreferenceCNN(48, channels=(8, 8, 16, 16))
    images = np.random.default_rng(2).integers(0, 256, (10, 48, 48, 3), dtype=np.uint8)
    ref = _phi_reference(net, images, 0.9)
    pot = Potential(net, lam=0.9, device="cuda", batch=8, chunk=3)
    for sl in (slice(0, 10), slice(2, 9), slice(0, 1)):
        np.testing.assert_allclose(pot(images[sl]), ref[sl], rtol=1e-3, atol=1e-4)


# ----------------------------------------------------------------------------- the training regimen
class _Brightness(torch.nn.Module):
    """f = w · mean pixel: one weight, starting at 0 (every pair a tie: predicted "image 1")."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(()))

    def forward(self, images):
        return self.w * images.float().mean(dim=(1, 2, 3)) / 255.0


def _brightness_pairs(n, rng):
    dark = rng.integers(0, 100, (n, 4, 4, 3), dtype=np.uint8)
    bright = rng.integers(150, 255, (n, 4, 4, 3), dtype=np.uint8)
    return dark, bright, np.ones(n, np.int8)            # image 2 is always the better one


def _fit(model, i0, i1, y, **kw):
    from common.algo.preference import fit_preferences

    opt = torch.optim.SGD(model.parameters(), lr=50.0)
    args = dict(regimen="reference", batch_size=8, updates=5, max_epochs=10, stop_accuracy=0.97, loss="ce",
                rng=np.random.default_rng(0))
    return fit_preferences(model, opt, i0, i1, y, **{**args, **kw})


def test_reference_regimen_stops_after_the_first_pass_above_the_accuracy_threshold():
    """32 pairs in 4 minibatches: on pass 1 the first minibatch is all ties (w = 0: scored wrong), the other
    three right after its step, so the pass's accuracy is ¾ — below 0.97; pass 2 is all right: it stops."""
    i0, i1, y = _brightness_pairs(32, np.random.default_rng(1))
    stats = _fit(_Brightness(), i0, i1, y)
    assert stats["potential/epochs"] == 2 and stats["potential/updates_in_round"] == 8
    assert stats["potential/train_accuracy"] == 1.0
    stats = _fit(_Brightness(), i0, i1, y, stop_accuracy=0.7)          # ¾ already passes 0.7: one pass
    assert stats["potential/epochs"] == 1 and stats["potential/train_accuracy"] == 0.75
    stats = _fit(_Brightness(), i0, i1, y, max_epochs=1, stop_accuracy=0.99)
    assert stats["potential/epochs"] == 1


def test_reference_regimen_runs_every_pass_when_the_labels_cannot_be_fit():
    i0, i1, _ = _brightness_pairs(32, np.random.default_rng(1))
    y = np.random.default_rng(2).integers(0, 2, 32).astype(np.int8)     # a coin: no w fits them above 0.97
    stats = _fit(_Brightness(), i0, i1, y, max_epochs=6)
    assert stats["potential/epochs"] == 6 and stats["potential/updates_in_round"] == 24
    y[:5] = -1                                                          # no-preference pairs are left out
    stats = _fit(_Brightness(), i0, i1, y, max_epochs=1)
    assert stats["potential/updates_in_round"] == 4                     # 27 pairs in minibatches of 8


def test_fixed_regimen_takes_its_n_r_updates_and_an_ensemble_member_each_its_own_batches():
    from common.algo.preference import PreferenceEnsemble

    i0, i1, y = _brightness_pairs(32, np.random.default_rng(1))
    stats = _fit(_Brightness(), i0, i1, y, regimen="fixed", updates=7)
    assert stats["potential/updates_in_round"] == 7 and "potential/epochs" not in stats
    members = [_Brightness(), _Brightness()]
    seen = []
    for m in members:
        m.register_forward_hook(lambda mod, inp, out: seen.append((id(mod), inp[0].sum().item())))
    ens = PreferenceEnsemble.__new__(PreferenceEnsemble)
    torch.nn.Module.__init__(ens)
    ens.members, ens.bounded_scores = torch.nn.ModuleList(members), False
    _fit(ens, i0, i1, y, max_epochs=1)
    first = [s for mid, s in seen if mid == id(members[0])]
    second = [s for mid, s in seen if mid == id(members[1])]
    assert len(first) == len(second) == 8 and first != second          # 4 minibatches × 2 images, other draws
    with pytest.raises(ValueError, match="unknown regimen"):
        _fit(_Brightness(), i0, i1, y, regimen="adaptive")


def test_an_ensembles_potential_is_lambda_times_the_mean_of_its_members_sigmoids():
    from common.algo.preference import Potential, PreferenceEnsemble, build_preference_model

    torch.manual_seed(0)
    ens = build_preference_model(48, [5, 3, 3, 3], [4, 4, 4, 4], [3, 2, 2, 2], ensemble=3)
    assert isinstance(ens, PreferenceEnsemble) and len(ens.members) == 3 and ens.bounded_scores
    with torch.no_grad():                 # members far apart, so the combination is visible
        for k, m in enumerate(ens.members):
            m.head[1].bias.fill_(2.0 * k - 2.0)
    images = np.random.default_rng(0).integers(0, 255, (5, 48, 48, 3), dtype=np.uint8)
    x = torch.from_numpy(images)
    with torch.no_grad():
        member_sigmoids = torch.stack([torch.sigmoid(m(x)) for m in ens.members]).mean(0)
        np.testing.assert_allclose(torch.sigmoid(ens(x)).numpy(), member_sigmoids.numpy(), rtol=1e-5)
    np.testing.assert_allclose(Potential(ens, lam=0.9)(images), 0.9 * member_sigmoids.numpy(), rtol=1e-5)
    assert not isinstance(build_preference_model(48, [5, 3, 3, 3], [4, 4, 4, 4], [3, 2, 2, 2]), PreferenceEnsemble)
    with pytest.raises(ValueError, match="ensemble must be >= 1"):
        build_preference_model(48, [5, 3, 3, 3], [4, 4, 4, 4], [3, 2, 2, 2], ensemble=0)


def test_random_shifts_move_each_image_by_at_most_pad_pixels():
    from common.algo.preference import shift_images

    img = np.zeros((64, 16, 16, 3), np.uint8)
    img[:, 8, 8] = 255                                        # one bright pixel in the middle
    out = shift_images(img, 2, np.random.default_rng(0))
    assert out.shape == img.shape and out.dtype == np.uint8
    where = np.argwhere(out[..., 0] == 255)
    assert len(where) == 64 and np.abs(where[:, 1:] - 8).max() <= 2
    assert len({(r, c) for _, r, c in where}) > 10             # independent offsets per image
    assert shift_images(img, 0, np.random.default_rng(0)) is img


def test_loss_on_logit_compares_f_itself_and_sigmoid_the_bounded_output():
    """Eq. 3 on f (σ only in Φ) against Eq. 3 on σ(f): with f = ±3 the first loss is log(1 + e^−6), the second
    log(1 + e^−(σ(3) − σ(−3)))."""
    from common.algo.preference import fit_preferences

    class Fixed(torch.nn.Module):
        bounded_scores = True

        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(()))

        def forward(self, images):
            return self.w * torch.where(images.float().mean(dim=(1, 2, 3)) > 127, 3.0, -3.0)

    i0, i1, y = _brightness_pairs(8, np.random.default_rng(0))
    kw = dict(regimen="fixed", batch_size=8, updates=1, max_epochs=1, stop_accuracy=1.0, loss="ce",
              rng=np.random.default_rng(0))
    opt = torch.optim.SGD(Fixed().parameters(), lr=0.0)
    on_logit = fit_preferences(Fixed(), opt, i0, i1, y, loss_on="logit", **kw)["potential/loss"]
    on_sigmoid = fit_preferences(Fixed(), opt, i0, i1, y, loss_on="sigmoid", **kw)["potential/loss"]
    assert on_logit == pytest.approx(math.log1p(math.exp(-6.0)), rel=1e-4)
    d = 1 / (1 + math.exp(-3.0)) - 1 / (1 + math.exp(3.0))
    assert on_sigmoid == pytest.approx(math.log1p(math.exp(-d)), rel=1e-4)
    with pytest.raises(ValueError, match="loss_on"):
        fit_preferences(Fixed(), opt, i0, i1, y, loss_on="tanh", **kw)


def test_standardized_potential_keeps_the_order_and_centres_f_on_the_seen_images():
    from common.algo.preference import Potential, Standardized, build_preference_model, calibrate, members_of

    torch.manual_seed(0)
    net = build_preference_model(48, [5, 3, 3, 3], [4, 4, 4, 4], [3, 2, 2, 2], ensemble=2, standardize=True)
    assert isinstance(net, Standardized) and len(members_of(net)) == 2
    with torch.no_grad():
        for m in members_of(net):
            m.head[1].weight.mul_(3000.0)          # f spread far: σ(f) saturates without standardising
    images = np.random.default_rng(0).integers(0, 255, (64, 48, 48, 3), dtype=np.uint8)
    x = torch.from_numpy(images)
    with torch.no_grad():
        raw = net.inner(x).numpy()
    stats = calibrate(net, images)
    assert stats["potential/standardize_mu"] == pytest.approx(raw.mean(), rel=1e-4, abs=1e-6)
    with torch.no_grad():
        f = net(x).numpy()
    assert abs(f.mean()) < 1e-4 and f.std(ddof=1) == pytest.approx(1.0, rel=1e-3)
    assert (np.argsort(f) == np.argsort(raw)).all()                      # the same order
    assert set(net.state_dict()) >= {"mu", "sd"}                         # they travel with the weights
    phi = Potential(net, lam=0.9)(images)
    assert ((phi > 0.01) & (phi < 0.89)).mean() > 0.9                    # Φ no longer flat at 0 or λ
    assert calibrate(build_preference_model(48, [5, 3, 3, 3], [4, 4, 4, 4], [3, 2, 2, 2]), images) == {}
