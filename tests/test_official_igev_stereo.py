"""IGEV-Stereo against the official code (github.com/gangweiX/IGEV, ``IGEV-Stereo/``): checkpoint
keys and file layout (timm 0.5.4 ``mobilenetv2_100`` names under ``feature.``), export, wrong
files, the published forward-pass facts, and a known answer of the official code.

Full-size networks at 32x64 (a few iterations) on one thread.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import InitWeightsError, build_backbone, validate_output
from dms_ray.depth.backbones.igev_stereo import GROUPS, GeometryLookup
from dms_ray.depth.backbones.official import export_official, official_state

NAME = "igev_stereo"
H, W = 32, 64
OUTPUTS = Path(__file__).parent / "data" / "official_outputs"
UNUSED = "cost_agg.conv1_up.bn."  # built by the official code, never applied


def build(**kwargs) -> torch.nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build_backbone(NAME, **kwargs)


def official_file(path: Path, state: dict) -> Path:
    """``state`` saved as IGEV's ``train_stereo.py`` saves a checkpoint: the ``state_dict()`` of
    an ``nn.DataParallel``."""
    torch.save({f"module.{k}": v for k, v in state.items()}, path)
    return path


def tied(state: dict) -> dict:
    """RAFT's residual blocks (IGEV's context network) save their projection norm twice
    (``norm3.*`` and ``downsample.1.*``, one module): in a real checkpoint the two agree."""
    return {k: state[k.replace(".norm3.", ".downsample.1.")] for k in state}


def pair(seed: int = 1, h: int = H, w: int = W) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, h, w, generator=gen), torch.rand(1, 3, h, w, generator=gen)


# ---------------------------------------------------------------------------------------------
# checkpoint keys and files
# ---------------------------------------------------------------------------------------------


def test_default_build_has_exactly_the_official_keys_and_shapes():
    net = build()
    assert shapes_of(official_state(net)) == official_shapes(NAME)
    ours = shapes_of(net.state_dict())  # no renames: only the unused norm is missing
    assert ours == {k: v for k, v in official_shapes(NAME).items() if not k.startswith(UNUSED)}
    assert sum(p.numel() for p in net.parameters()) == 12_598_114 - 16


def test_an_official_checkpoint_loads_bit_for_bit(tmp_path):
    state = tied(random_official_state(official_shapes(NAME), seed=3))
    net = build_backbone(NAME, init_weights=official_file(tmp_path / "sceneflow.pth", state))
    got = official_state(net)
    assert set(got) == set(state)
    for key, value in state.items():
        want = torch.zeros_like(value) if key.startswith(UNUSED) else value
        assert torch.equal(got[key], want), key


def test_export_then_load_is_exact_and_has_the_official_layout(tmp_path):
    source = build()
    with torch.no_grad():  # non-default BatchNorm statistics too
        for key, value in source.state_dict().items():
            if value.is_floating_point():
                value.add_(torch.randn(value.shape, generator=torch.Generator().manual_seed(
                    len(key))) * 0.01)
    (path,) = export_official(source, tmp_path / "igev.pth")
    raw = torch.load(path, weights_only=True)
    assert all(k.startswith("module.") for k in raw)  # a bare DataParallel state dict
    assert shapes_of({k.removeprefix("module."): v for k, v in raw.items()}) == \
        official_shapes(NAME)
    assert float(raw[f"module.{UNUSED}weight"].abs().sum()) == 0.0
    again = build_backbone(NAME, init_weights=path)
    theirs = again.state_dict()
    for key, value in source.state_dict().items():
        assert torch.equal(theirs[key], value), key


def test_wrong_files_name_the_official_key(tmp_path):
    good = random_official_state(official_shapes(NAME), seed=4)
    bad_shape = dict(good)
    bad_shape["feature.block3.1.0.conv_pwl.weight"] = torch.zeros(64, 384, 1, 1)
    missing = {k: v for k, v in good.items() if k != "update_block.mask_feat_4.0.bias"}
    unknown = {**good, "feature.block5.0.0.conv_pw.weight": torch.zeros(1)}
    cases = [(bad_shape, r"feature\.block3\.1\.0\.conv_pwl\.weight.*shape \(64, 384, 1, 1\)"),
             (missing, r"lacks 1 .*update_block\.mask_feat_4\.0\.bias"),
             (unknown, r"feature\.block5\.0\.0\.conv_pw\.weight.*is not in")]
    for i, (state, match) in enumerate(cases):
        with pytest.raises(InitWeightsError, match=match):
            build_backbone(NAME, init_weights=official_file(tmp_path / f"bad{i}.pth", state))


# ---------------------------------------------------------------------------------------------
# the published forward pass
# ---------------------------------------------------------------------------------------------


def test_input_is_mapped_from_0_255_to_minus_1_1_as_published():
    net = build(preset="tiny").eval()
    seen: list[torch.Tensor] = []
    hook = net.feature.conv_stem.register_forward_hook(lambda m, a, o: seen.append(a[0]))
    left, right = pair(2)
    with torch.no_grad():
        net(left, right)
    hook.remove()
    # the official 2 * (x / 255) - 1 of x = 255 * image, bit for bit, one view at a time
    assert len(seen) == 2
    assert torch.equal(seen[0], 2 * ((left * 255) / 255.0) - 1.0)
    assert torch.equal(seen[1], 2 * ((right * 255) / 255.0) - 1.0)


def test_geometry_features_are_ordered_per_level_volume_then_correlation():
    """``convc1`` sees, per level, the ``8 (2r + 1)`` volume samples then the ``2r + 1``
    correlation samples (dms-ray had all volume levels first); level ``l`` at ``d / 2^l`` and
    ``(x - d) / 2^l``."""
    gen = torch.Generator().manual_seed(5)
    b, h, w, d, r = 1, 2, 8, 8, 1
    geo = torch.randn(b, GROUPS, d, h, w, generator=gen)
    fl, fr = torch.randn(b, 4, h, w, generator=gen), torch.randn(b, 4, h, w, generator=gen)
    lookup = GeometryLookup(geo, fl, fr, levels=2, radius=r)
    out = lookup(torch.full((b, 1, h, w), 2.0))
    k = 2 * r + 1
    assert out.shape[1] == GeometryLookup.channels(2, r) == 2 * k * (GROUPS + 1)
    y, x = 1, 5
    corr = torch.einsum("c,cv->v", fl[0, :, y, x], fr[0, :, y])  # not scaled
    vol = geo[0, :, :, y, x]  # [8, D]
    level0 = out[0, :, y, x][: GROUPS * k].view(GROUPS, k)
    torch.testing.assert_close(level0, vol[:, 1:4])  # d + (-1, 0, 1)
    torch.testing.assert_close(out[0, GROUPS * k: (GROUPS + 1) * k, y, x], corr[2:5])
    # level 1: the volume pooled by 2 at d / 2 = 1 +- 1, the correlation at (5 - 2) / 2 = 1.5
    start = (GROUPS + 1) * k
    level1 = out[0, start: start + GROUPS * k, y, x].view(GROUPS, k)
    torch.testing.assert_close(level1, vol.view(GROUPS, 4, 2).mean(2)[:, 0:3])
    cells = corr.view(4, 2).mean(1)
    torch.testing.assert_close(out[0, start + GROUPS * k + 1, y, x],
                               0.5 * cells[1] + 0.5 * cells[2])


def test_the_disparity_has_one_channel_and_outputs_are_not_clamped():
    net = build(preset="tiny").eval()
    assert net.update_block.encoder.convd1.in_channels == 1
    assert net.update_block.disp_head.conv2.out_channels == 1
    left, right = pair(6)
    with torch.no_grad():
        net.update_block.disp_head.conv2.bias[0] -= 30.0
        low = net(left, right)["disp"]
        net.update_block.disp_head.conv2.bias[0] += 90.0  # far beyond max_disp (32)
        high = net(left, right)["disp"]
    assert float(low.max()) < 0
    assert float(high.min()) > net.max_disp
    validate_output({"disp": high, "disp_scales": [high], "disp_iters": [high]}, H, W, None,
                    NAME)


def test_training_returns_the_initial_disparity_and_every_iterate():
    net = build(preset="tiny", iters=3).train()
    out = net(*pair(7))
    assert len(out["disp_iters"]) == 4 and out["disp"] is out["disp_iters"][-1]
    out["disp"].mean().backward()
    net.eval()
    with torch.no_grad():
        assert len(net(*pair(7), iters=5)["disp_iters"]) == 1


def test_known_answer_of_the_official_code(tmp_path):
    """``tests/data/official_outputs/igev_stereo.pt`` was produced by the official code
    (gangweiX/IGEV at commit e61a675, ``IGEV-Stereo/core``, ``IGEVStereo(args)`` with the default
    arguments of ``train_stereo.py``, timm 0.5.4 with ``pretrained=False``, float32, run outside
    the project on CPU, torch 2.13) with the weights ``random_official_state(igev_stereo.json,
    seed)``, the pair drawn from ``input_seed`` in [0, 1] and given to it x 255,
    ``test_mode=True`` for ``iters`` iterations and in training mode (the initial disparity and
    every iterate) for ``train_iters``. dms-ray matched it bit for bit there (also at 64x128
    with 32 iterations)."""
    ref = torch.load(OUTPUTS / f"{NAME}.pt", weights_only=True)
    state = random_official_state(official_shapes(NAME), ref["seed"])
    net = build_backbone(NAME, init_weights=official_file(tmp_path / "w.pth", state)).eval()
    h, w = ref["size"]
    left, right = pair(ref["input_seed"], h, w)
    scale = float(ref["disp"].abs().max())
    with torch.no_grad():
        disp = net(left, right, iters=ref["iters"])["disp"]
        torch.testing.assert_close(disp, ref["disp"], rtol=0, atol=1e-4 * scale)
        iters = net.train()(left, right, iters=ref["train_iters"])["disp_iters"]
    assert len(iters) == len(ref["train_disp_iters"]) == ref["train_iters"] + 1
    for got, want in zip(iters, ref["train_disp_iters"], strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4 * scale)
