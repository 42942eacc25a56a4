"""MicroHookACT's modules, each against a direct re-computation of the paper's equations."""

import math

import pytest
import torch
import torch.nn.functional as F

from microhook.policy.acgl import ACGL, centred_crop, modulation_weights
from microhook.policy.act import ACT, kl_divergence
from microhook.policy.attention import ObjectAttention, attention_centroid, attention_peak
from microhook.policy.configuration_microhook import PolicyConfig
from microhook.policy.modeling_microhook import MODELS, build_model

SMALL = PolicyConfig(dim=32, heads=4, feedforward=64, latent_dim=8, dropout=0.0, local_size=5)


def test_object_attention_matches_equations_2_to_4():
    torch.manual_seed(0)
    module = ObjectAttention(dim=16, iterations=3)
    tokens = torch.randn(2, 12, 16)
    attn, slot = module(tokens)
    # Direct re-computation of eq. 2-4.
    x = module.norm_inputs(tokens)
    k, v = module.to_k(x), module.to_v(x)
    s = module.slot.expand(2, -1)
    for _ in range(3):
        q = module.to_q(module.norm_slot(s))
        a = torch.sigmoid((q[:, None, :] * k).sum(-1) / math.sqrt(16))  # eq. 2
        u = (a[..., None] * v).sum(1) / a.sum(1, keepdim=True)  # eq. 3
        s = s + module.mlp(module.gru(u, s))  # eq. 4
    torch.testing.assert_close(attn, a, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(slot, s, rtol=1e-4, atol=1e-5)
    assert attn.shape == (2, 12) and ((attn > 0) & (attn < 1)).all()


def test_centroid_of_hand_made_maps():
    maps = torch.zeros(2, 4, 5)
    maps[0, 1, 3] = 1.0  # one cell: its centre
    maps[1, 0, 0] = maps[1, 3, 4] = 1.0  # two opposite corners: the middle
    c = attention_centroid(maps.view(2, -1), 4, 5)
    torch.testing.assert_close(c[0], torch.tensor([3.5, 1.5]))
    torch.testing.assert_close(c[1], torch.tensor([2.5, 2.0]))


def test_peak_of_hand_made_maps():
    maps = torch.full((2, 4, 5), 0.1)
    maps[0, 1, 3] = 0.9  # the largest cell, not the centroid of a spread map
    maps[1, 3, 0] = 0.5
    c = attention_peak(maps.view(2, -1), 4, 5)
    torch.testing.assert_close(c, torch.tensor([[3.5, 1.5], [0.5, 3.5]]))


def test_crops_follow_the_crop_centre_field():
    torch.manual_seed(0)
    features = torch.randn(2, 24, 6, 6)
    for centre, expected in (("centroid", attention_centroid), ("peak", attention_peak)):
        model = build_model(SMALL.replace(crop_centre=centre), 24, (6, 6))
        visual = model.visual(features)
        attn = visual.attention.view(2, -1)
        torch.testing.assert_close(visual.centroid, expected(attn, 6, 6))
    with pytest.raises(ValueError, match=r"crop_centre.*'centroid', 'peak'.*'middle'"):
        build_model(SMALL.replace(crop_centre="middle"), 24, (6, 6))


def test_crop_centred_on_a_cell_is_an_integer_crop():
    f = torch.arange(2 * 6 * 6, dtype=torch.float32).view(1, 2, 6, 6)
    crop = centred_crop(f, torch.tensor([[2.5, 3.5]]), 3)  # cell (row 3, col 2)
    torch.testing.assert_close(crop, f[:, :, 2:5, 1:4])


def test_crop_at_the_border_is_zero_padded():
    f = torch.ones(1, 1, 6, 6)
    crop = centred_crop(f, torch.tensor([[0.5, 0.5]]), 5)  # corner cell
    assert crop[0, 0, :2].abs().max() < 1e-5 and crop[0, 0, :, :2].abs().max() < 1e-5
    torch.testing.assert_close(crop[0, 0, 2:, 2:], torch.ones(3, 3), atol=1e-5, rtol=0)


def test_acgl_token_counts():
    acgl = ACGL(dim=8, grid=(16, 16), pool=8, local=11)
    coarse, fine = acgl(torch.randn(3, 8, 16, 16), torch.full((3, 2), 8.0))
    assert coarse.shape == (3, 64, 8) and fine.shape == (3, 121, 8)


def test_modulation_weights_at_delta_are_one_half():
    w_g, w_l = modulation_weights(torch.tensor([-1.5, -3.0, 0.0]), delta=-1.5, tau=0.2)
    torch.testing.assert_close(w_g[0], torch.tensor(0.5))
    torch.testing.assert_close(w_l[0], torch.tensor(0.5))
    assert w_l[1] < 0.01 and w_l[2] > 0.99
    torch.testing.assert_close(w_g + w_l, torch.ones(3))


def test_act_shapes_and_kl():
    act = ACT(32, 10, 2, 1, 4, 64, 0.0, 8, 1)
    visual = torch.randn(2, 20, 32)
    chunk, mu, _ = act(visual, torch.randn(2, 10, 3), torch.ones(2, 10, dtype=torch.bool))
    assert chunk.shape == (2, 10, 3) and mu.shape == (2, 8)
    chunk, mu, _logvar = act(visual)
    assert mu is None and chunk.shape == (2, 10, 3)
    assert float(kl_divergence(torch.zeros(1, 8), torch.zeros(1, 8))) == 0.0


@pytest.mark.parametrize("method", MODELS)
def test_every_method_gives_a_chunk_and_a_finite_loss(method):
    torch.manual_seed(0)
    model = build_model(SMALL.replace(method=method), in_channels=24, grid=(16, 16))
    feats = torch.randn(4, 24, 16, 16)
    actions = torch.randn(4, 10, 3)
    mask = torch.ones(4, 10, dtype=torch.bool)
    mask[0, 5:] = False
    batch = {
        "features": feats,
        "actions": actions,
        "mask": mask,
        "progress": torch.randn(4),
        "stage": torch.tensor([0, 1, 2, 2]),
    }
    loss, parts = model(batch)
    assert torch.isfinite(loss) and parts["loss"] > 0
    loss.backward()
    with torch.no_grad():
        predicted = model.predict_action_chunk(feats)
    assert predicted.chunk.shape == (4, 10, 3)
    assert (predicted.stage is not None) == (method == "hlf")
    assert (predicted.attention is not None) == method.startswith("microhookact")
    act_model = model.stages[0] if method == "hlf" else model  # bench flops counts these
    assert act_model.visual(feats).tokens.shape[1] == model.visual_tokens


@pytest.mark.parametrize("loss", ["l1", "l2"])
def test_the_action_loss_is_the_masked_mean_of_the_chosen_error(loss):
    model = build_model(SMALL.replace(action_loss=loss), in_channels=24, grid=(16, 16))
    actions = torch.randn(2, 10, 3)
    predicted = actions + 0.5 * torch.randn(2, 10, 3)
    mu = logvar = torch.zeros(2, 8)  # KL 0

    class FixedChunk(torch.nn.Module):
        def forward(self, tokens, actions=None, mask=None):
            return predicted, mu, logvar

    model.act = FixedChunk()
    mask = torch.ones(2, 10, dtype=torch.bool)
    mask[1, 4:] = False
    _, parts = model(
        {
            "features": torch.randn(2, 24, 16, 16),
            "actions": actions,
            "mask": mask,
            "progress": torch.zeros(2),
        }
    )
    error = (predicted - actions)[mask]
    expected = error.abs().mean() if loss == "l1" else error.square().mean()
    assert parts[loss] == pytest.approx(float(expected), rel=1e-5)
    assert parts["kl"] == 0.0


def test_an_unknown_action_loss_is_refused_naming_the_field():
    with pytest.raises(ValueError, match="action_loss"):
        build_model(SMALL.replace(action_loss="huber"), in_channels=24, grid=(16, 16))


def test_gradients_reach_slot_and_attention_through_the_action_loss_alone():
    torch.manual_seed(0)
    config = SMALL.replace(beta_kl=0.0, gamma_progress=0.0)
    model = build_model(config, in_channels=24, grid=(16, 16))
    feats = torch.randn(4, 24, 16, 16)
    loss, _ = model(
        {
            "features": feats,
            "actions": torch.randn(4, 10, 3),
            "mask": torch.ones(4, 10, dtype=torch.bool),
            "progress": torch.zeros(4),
        }
    )
    loss.backward()
    attention = model.visual.attention
    for param in (attention.slot, attention.to_q.weight, attention.to_k.weight):
        assert param.grad is not None and param.grad.abs().sum() > 0
    # The progress head gets nothing from the action loss (the weights use p detached).
    head = model.visual.progress.mlp[0].weight
    assert head.grad is None or head.grad.abs().sum() == 0


def test_policy_overfits_a_tiny_batch():
    torch.manual_seed(0)
    model = build_model(SMALL, in_channels=24, grid=(8, 8))
    feats = torch.randn(8, 24, 8, 8)
    actions = torch.randn(8, 10, 3)
    mask = torch.ones(8, 10, dtype=torch.bool)
    progress = torch.randn(8)
    optimizer = torch.optim.AdamW(model.parameters(), lr=3e-3)
    first = None
    for _ in range(60):  # the loss falls about 25-fold in these steps
        loss, parts = model(
            {"features": feats, "actions": actions, "mask": mask, "progress": progress}
        )
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        first = first or parts["loss"]
    assert parts["loss"] < first / 10


def test_attention_dropout_follows_the_config():
    from torch import nn

    from microhook.policy.configuration_microhook import preset
    from microhook.policy.modeling_microhook import build_model

    for name, expected in (("cpu", 0.0), ("paper", 0.1)):
        config = preset(name).replace(dim=32, feedforward=64, heads=4)
        model = build_model(config, 16, (8, 8))
        rates = {m.dropout for m in model.modules() if isinstance(m, nn.MultiheadAttention)}
        assert rates == {expected}
        # The residual and feed-forward dropout are unchanged.
        assert {m.p for m in model.modules() if isinstance(m, nn.Dropout)} == {0.1}


def test_hlf_moves_each_rollouts_stage_forward_only_and_trains_on_stage_labels():
    torch.manual_seed(0)
    model = build_model(SMALL.replace(method="hlf"), in_channels=24, grid=(16, 16)).eval()
    feats = torch.randn(3, 24, 16, 16)
    before = torch.tensor([2, 0, 1])
    with torch.no_grad():
        chosen = model.selector(feats).argmax(dim=1)
        out = model.predict_action_chunk(feats, before)
        assert out.stage.tolist() == torch.maximum(before, chosen).tolist()
        for i, stage in enumerate(out.stage.tolist()):
            own = model.stages[stage].predict_action_chunk(feats[i : i + 1]).chunk[0]
            torch.testing.assert_close(out.chunk[i], own, atol=1e-5, rtol=1e-5)
    batch = {
        "features": feats,
        "actions": torch.randn(3, 10, 3),
        "mask": torch.ones(3, 10, dtype=torch.bool),
        "progress": torch.zeros(3),
    }
    with pytest.raises(ValueError, match="batch field 'stage'"):
        model(batch)


def test_hlf_trains_each_stage_on_its_own_rows_and_the_selector_by_cross_entropy():
    torch.manual_seed(0)
    model = build_model(SMALL.replace(method="hlf"), in_channels=24, grid=(8, 8))
    stage = torch.tensor([2, 0, 2, 1, 0, 2])
    batch = {
        "features": torch.randn(6, 24, 8, 8),
        "actions": torch.randn(6, 10, 3),
        "mask": torch.ones(6, 10, dtype=torch.bool),
        "progress": torch.randn(6),
        "stage": stage,
    }
    seen, losses = {}, {}
    for s, policy in enumerate(model.stages):

        def spy(sub, s=s, forward=policy.forward):
            seen[s] = sub
            losses[s], _ = forward(sub)
            return losses[s], {}

        policy.forward = spy
    total, parts = model(batch)
    for s, rows in ((0, [1, 4]), (1, [3]), (2, [0, 2, 5])):
        for name, value in batch.items():
            torch.testing.assert_close(seen[s][name], value[rows])
    logits = model.selector(batch["features"])
    ce = -torch.log_softmax(logits, dim=1)[torch.arange(6), stage].mean()
    torch.testing.assert_close(ce, F.cross_entropy(logits, stage))
    assert parts["selector_ce"] == pytest.approx(ce.item(), rel=1e-6)
    # Each stage's loss weighs by its share of the batch.
    expected = ce + (2 * losses[0] + losses[1] + 3 * losses[2]) / 6
    torch.testing.assert_close(total, expected)


def test_kl_divergence_matches_torch_distributions_on_random_inputs():
    torch.manual_seed(0)
    mu, logvar = torch.randn(5, 8), torch.randn(5, 8)
    # Summed over the latent dimensions, averaged over the batch.
    q = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    p = torch.distributions.Normal(torch.zeros(8), torch.ones(8))
    expected = torch.distributions.kl_divergence(q, p).sum(dim=1).mean()
    torch.testing.assert_close(kl_divergence(mu, logvar), expected)
