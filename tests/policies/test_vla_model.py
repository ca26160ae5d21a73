"""The built-in VLA's torch model: token shapes, tap layer, flow-matching loss, sampling."""

from __future__ import annotations

import pytest
import torch

from vlaconf.policies.vla_model import VLAConfig, VLAModel, key_point_loss

TINY = VLAConfig(image_size=16, stem_channels=(8, 16), d_model=32, n_layers=2, n_heads=2,
                 ff_mult=2, vocab_size=20, max_words=6, chunk=16, head_hidden=256, time_dim=16,
                 tap_layer=1, action_space="joint_delta", aux_points=0, keypoint_image=0)


def _inputs(b: int, cfg: VLAConfig = TINY, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    mask = torch.zeros(b, cfg.max_words, dtype=torch.bool)
    mask[:, :3] = True
    return {"image": torch.rand(b, 3, cfg.image_size, cfg.image_size, generator=g),
            "words": torch.randint(2, cfg.vocab_size, (b, cfg.max_words), generator=g) * mask,
            "word_mask": mask, "state": torch.randn(b, 8, generator=g)}


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_trunk_shapes_and_default_size() -> None:
    torch.manual_seed(0)
    m = VLAModel(TINY)
    out = m.trunk(**_inputs(3))
    assert out.visual.shape == (3, 4, 32)  # 16 px / 8 -> 2 x 2 patch tokens
    assert out.language.shape == (3, 6, 32)
    assert out.language_mask.shape == (3, 6) and out.language_mask[:, :3].all()
    assert out.context.shape == (3, 96)  # mean visual, proprio, keypoints: 3 x 32
    v = m.velocity(torch.randn(3, 16, 8), torch.rand(3), out.context)
    assert v.shape == (3, 16, 8)
    full = VLAConfig()
    assert full.n_visual == 64 and full.max_words == 16 and full.chunk == 16
    n = sum(p.numel() for p in VLAModel(full).parameters())
    assert 1.4e6 < n < 2.0e6  # d = 128: 1.6 M parameters (docs/policy.md)


def test_tap_is_the_configured_layer_output() -> None:
    torch.manual_seed(0)
    for layer in (0, 1, 2):
        m = VLAModel(VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16),
                                  "tap_layer": layer})).eval()
        seen: list[torch.Tensor] = []
        hooks = [lyr.register_forward_hook(lambda _m, _i, o, s=seen: s.append(o))
                 for lyr in m.layers]
        out = m.trunk(**_inputs(2))
        for h in hooks:
            h.remove()
        assert len(seen) == 2  # each trunk layer ran exactly once
        if layer == 0:
            assert not torch.allclose(out.visual, seen[0][:, :4])
        else:
            torch.testing.assert_close(out.visual, seen[layer - 1][:, :4])
            torch.testing.assert_close(out.language, seen[layer - 1][:, 4:10])


def test_padding_words_do_not_change_the_output() -> None:
    torch.manual_seed(0)
    m = VLAModel(TINY).eval()
    x = _inputs(1)
    a = m.trunk(**x).context
    x["words"] = x["words"].clone()
    x["words"][:, 4:] = 7  # masked positions: a different id must not matter
    torch.testing.assert_close(m.trunk(**x).context, a)


def test_flow_matching_loss_decreases_on_tiny_overfit_set() -> None:
    torch.manual_seed(0)
    m = VLAModel(TINY)
    x = _inputs(8, seed=1)
    actions = torch.randn(8, 16, 8, generator=torch.Generator().manual_seed(2)) * 0.5
    valid = torch.ones(8, 16, dtype=torch.bool)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    g = torch.Generator().manual_seed(3)
    losses = []
    for _ in range(300):
        loss = m.loss(**x, actions=actions, action_valid=valid, generator=g)
        opt.zero_grad()
        loss.backward()  # type: ignore[no-untyped-call]
        opt.step()
        losses.append(float(loss.detach()))
    first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
    assert last < 0.75 * first, (first, last)
    # and the sampled chunks moved towards the demonstrated ones
    m.eval()
    with torch.no_grad():
        ctx = m.trunk(**x).context
        err = (m.sample(ctx, 10, generator=torch.Generator().manual_seed(0)) - actions).pow(2).mean()
    assert float(err) < float(actions.pow(2).mean() + 1.0)  # noise alone: E|a|^2 + 1


def test_sampling_is_deterministic_with_a_seeded_generator() -> None:
    torch.manual_seed(0)
    m = VLAModel(TINY).eval()
    ctx = m.trunk(**_inputs(2)).context
    a = m.sample(ctx, 5, generator=torch.Generator().manual_seed(4))
    b = m.sample(ctx, 5, generator=torch.Generator().manual_seed(4))
    c = m.sample(ctx, 5, generator=torch.Generator().manual_seed(5))
    torch.testing.assert_close(a, b)
    assert not torch.allclose(a, c)


@pytest.mark.parametrize("bad", [{"image_size": 20}, {"patch": 4}, {"stem_channels": (8, 8, 16)},
                                 {"tap_layer": 3}, {"d_model": 31}])
def test_config_rejects_bad_shapes(bad: dict[str, int]) -> None:
    with pytest.raises(ValueError):
        VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16), **bad})


def test_a_separate_keypoint_stem_reads_the_full_size_input() -> None:
    torch.manual_seed(0)
    cfg = VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16), "keypoint_image": 32,
                       "keypoints": 4})
    assert cfg.input_size == 32 and cfg.image_size == 16
    m = VLAModel(cfg).eval()
    inp = _inputs(2, cfg)
    inp["image"] = torch.rand(2, 3, 32, 32)
    out = m.trunk(**inp)
    assert out.visual.shape == (2, 4, 32) and out.keypoint_xy is not None
    assert out.keypoint_xy.shape == (2, 8) and out.keypoint_xy.abs().max() <= 1.0
    # Tokens come from the 2 x 2 average; a change that keeps every 2 x 2 mean keeps them.
    swapped = inp["image"].clone()
    swapped[:, :, 0::2, :], swapped[:, :, 1::2, :] = inp["image"][:, :, 1::2, :], inp["image"][:, :, 0::2, :]
    same = m.trunk(**{**inp, "image": swapped})
    torch.testing.assert_close(same.visual, out.visual)
    assert not torch.allclose(same.keypoint_xy, out.keypoint_xy)  # the keypoints see pixels
    with pytest.raises(ValueError, match="multiple of image_size"):
        VLAConfig(**{**cfg.to_json(), "keypoint_image": 24})


def test_aux_in_context_hands_the_head_the_predicted_points_and_proprio() -> None:
    torch.manual_seed(0)
    cfg = VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16), "aux_points": 2,
                       "aux_in_context": True})
    m = VLAModel(cfg).eval()
    out = m.trunk(**_inputs(3, cfg))
    assert out.key_points is not None and out.key_points.shape == (3, 6)
    assert out.context.shape == (3, 3 * 32 + 6 + 8)
    torch.testing.assert_close(out.context[:, 96:102], out.key_points)
    torch.testing.assert_close(out.context[:, 102:], _inputs(3, cfg)["state"])
    with pytest.raises(ValueError, match="aux_points"):
        VLAConfig(**{**TINY.to_json(), "stem_channels": (8, 16), "aux_in_context": True})


def test_the_math_attention_backend_computes_the_same_loss_and_gradients() -> None:
    from vlaconf.policies.vla_train import TrainConfig, attention_context

    torch.manual_seed(0)
    m = VLAModel(TINY).train()
    x = _inputs(4, seed=5)
    actions = torch.randn(4, 16, 8, generator=torch.Generator().manual_seed(6))
    valid = torch.ones(4, 16, dtype=torch.bool)
    grads = []
    ops: dict[str, set[str]] = {}
    for backend in ("default", "math"):
        m.zero_grad()
        with torch.profiler.profile() as prof, attention_context(backend):
            loss = m.loss(**x, actions=actions, action_valid=valid,
                          generator=torch.Generator().manual_seed(7))
        ops[backend] = {e.key for e in prof.key_averages()}
        loss.backward()  # type: ignore[no-untyped-call]
        grads.append((float(loss.detach()), [p.grad.clone() for p in m.parameters() if p.grad is not None]))
    # The backend really changes: torch's fused CPU kernel runs by default, never under math.
    fused = "aten::_scaled_dot_product_flash_attention_for_cpu"
    assert fused in ops["default"] and fused not in ops["math"]
    assert grads[0][0] == pytest.approx(grads[1][0], rel=1e-5)
    for a, b in zip(grads[0][1], grads[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="attention"):
        TrainConfig(attention="flash")


def test_keypoint_dilations_widen_the_keypoint_stem_and_round_trip() -> None:
    base = {**TINY.to_json(), "stem_channels": (8, 16), "keypoint_image": 32, "keypoints": 4}
    plain, wide = VLAConfig(**base), VLAConfig(**{**base, "keypoint_dilations": (1, 2, 4)})
    assert plain.keypoint_dilations == (1,)  # the default: the stem every checkpoint so far has
    convs = [m for m in VLAModel(wide).keypoint_stem.modules()  # type: ignore[union-attr]
             if isinstance(m, torch.nn.Conv2d) and m.kernel_size == (3, 3)]
    assert [c.dilation for c in convs] == [(1, 1), (2, 2), (4, 4)]
    assert VLAConfig.from_json(wide.to_json()) == wide
    header = wide.to_json()
    del header["keypoint_dilations"]  # a header written before the option
    assert VLAConfig.from_json(header).keypoint_dilations == (1,)
    inp = _inputs(2, wide)
    inp["image"] = torch.rand(2, 3, 32, 32)
    out = VLAModel(wide).eval().trunk(**inp)
    assert out.keypoint_xy is not None and out.keypoint_xy.shape == (2, 8)
    for bad in [(), (0,), (1, -2)]:
        with pytest.raises(ValueError, match="keypoint_dilations"):
            VLAConfig(**{**base, "keypoint_dilations": bad})
    with pytest.raises(ValueError, match="keypoint_image"):  # no separate stem to shape
        VLAConfig(**{**base, "keypoint_image": 0, "keypoint_dilations": (1, 2)})


def test_a_coarse_branch_adds_half_size_dilated_convs_and_round_trips() -> None:
    base = {**TINY.to_json(), "stem_channels": (8, 16), "keypoint_image": 32, "keypoints": 4,
            "aux_points": 2}
    coarse = VLAConfig(**{**base, "keypoint_coarse_dilations": (1, 2)})
    assert VLAConfig(**base).keypoint_coarse_dilations == ()  # the default: no branch
    assert VLAModel(VLAConfig(**base)).keypoint_coarse is None
    assert VLAConfig.from_json(coarse.to_json()) == coarse
    header = coarse.to_json()
    del header["keypoint_coarse_dilations"]  # a header written before the option
    assert VLAConfig.from_json(header).keypoint_coarse_dilations == ()
    torch.manual_seed(0)
    m = VLAModel(coarse).eval()
    assert m.keypoint_coarse is not None
    convs = [c for c in m.keypoint_coarse.modules() if isinstance(c, torch.nn.Conv2d)]
    assert [(c.stride, c.dilation) for c in convs] == [((2, 2), (1, 1)), ((1, 1), (1, 1)),
                                                       ((1, 1), (2, 2))]
    img = torch.rand(2, 3, 32, 32)
    x_in = img * 2.0 - 1.0
    fine = m.keypoint_stem(x_in)  # type: ignore[misc]
    feat = m._keypoint_features(x_in)
    assert feat.shape == fine.shape == (2, 16, 16, 16)
    assert not torch.allclose(feat, fine)  # the branch is added, not dropped
    inp = _inputs(2, coarse)
    inp["image"] = img
    out = m.trunk(**inp)
    assert out.key_points is not None
    torch.testing.assert_close(m.locate(img), out.key_points)
    assert m.aux_head is not None  # both paths read the branch, not the fine stem alone
    assert not torch.allclose(m.aux_head(m._keypoint_xy(fine)), out.key_points)
    with pytest.raises(ValueError, match="keypoint_coarse_dilations"):
        VLAConfig(**{**base, "keypoint_coarse_dilations": (1, 0)})
    with pytest.raises(ValueError, match="keypoint_image > 0"):
        VLAConfig(**{**base, "keypoint_image": 0, "keypoint_coarse_dilations": (1,)})


@pytest.mark.parametrize("keypoint_image", [0, 32])
def test_locate_is_the_trunks_key_point_path_alone(keypoint_image: int) -> None:
    torch.manual_seed(0)
    cfg = VLAConfig(**{**TINY.to_json(), "keypoints": 4, "aux_points": 2,
                       "keypoint_image": keypoint_image})
    m = VLAModel(cfg).eval()
    inp = _inputs(3, cfg)
    inp["image"] = torch.rand(3, 3, cfg.input_size, cfg.input_size)
    out = m.trunk(**inp)
    assert out.key_points is not None and out.key_points.shape == (3, 6)
    torch.testing.assert_close(m.locate(inp["image"]), out.key_points)
    with pytest.raises(ValueError, match="aux_points > 0"):
        VLAModel(TINY).locate(inp["image"])


def test_key_point_loss_counts_only_the_points_a_task_has() -> None:
    pred = torch.tensor([[1.0, 2.0, 3.0, 9.0]])
    env = torch.tensor([[1.0, 0.0, float("nan"), float("nan")]])
    assert float(key_point_loss(pred, env)) == pytest.approx(2.0)  # (0 + 4) / 2 finite entries
    assert float(key_point_loss(pred, torch.full((1, 4), float("nan")))) == 0.0
