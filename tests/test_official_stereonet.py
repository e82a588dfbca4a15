"""StereoNet's official checkpoint (meteorshowers/StereoNet-ActiveStereoNet, 8X multi-refinement
k = r = 3, and the single-refinement variant) and the reimplementation's forward pass."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import build_backbone, upsample_disp
from dms_ray.depth.backbones.official import export_official, official_state
from dms_ray.depth.backbones.stereonet import BasicBlock
from dms_ray.depth.backbones.weights import InitWeightsError

KNOWN = Path(__file__).parent / "data" / "official_outputs" / "stereonet.pt"
VARIANTS = [("stereonet", {}), ("stereonet_single", {"preset": "single"})]


def save_official(state: dict, path: Path) -> Path:
    """As ``main8Xmulti.py`` saves: a DataParallel state dict under ``state_dict``."""
    torch.save({"epoch": 4, "state_dict": {f"module.{k}": v for k, v in state.items()},
                "optimizer": {"state": {}, "param_groups": []}}, path)
    return path


def is_unused(key: str) -> bool:
    return ".conv2." in key  # every BasicBlock's conv2: built by the official code, never used


@pytest.mark.parametrize(("name", "kwargs"), VARIANTS)
def test_default_build_has_the_official_keys_and_shapes(name, kwargs):
    net = build_backbone("stereonet", **kwargs)
    assert shapes_of(official_state(net)) == official_shapes(name)
    # the official 626 372 count includes 24 unused conv2 blocks (9 312 each)
    assert sum(p.numel() for p in net.parameters()) == (
        626_372 - 24 * 9_312 if name == "stereonet" else 399_810 - 12 * 9_312)


@pytest.mark.parametrize(("name", "kwargs"), VARIANTS)
def test_official_file_loads_bit_for_bit(tmp_path, name, kwargs):
    state = random_official_state(official_shapes(name), seed=3)
    net = build_backbone("stereonet", **kwargs,
                         init_weights=save_official(state, tmp_path / "checkpoint.pth"))
    got = official_state(net)
    for key, value in state.items():
        if is_unused(key):
            assert not got[key].any()
        else:
            assert torch.equal(got[key], value), key


def test_export_is_the_official_layout_and_reloads_exactly(tmp_path):
    torch.manual_seed(5)
    source = build_backbone("stereonet")
    with torch.no_grad():
        for value in source.state_dict().values():
            if value.is_floating_point():
                value.add_(torch.randn_like(value))
    (path,) = export_official(source, tmp_path / "checkpoint.pth")
    saved = torch.load(path, weights_only=True)
    assert set(saved) == {"epoch", "state_dict", "optimizer"}
    assert all(k.startswith("module.") for k in saved["state_dict"])
    assert shapes_of({k.removeprefix("module."): v for k, v in saved["state_dict"].items()}) \
        == official_shapes("stereonet")
    net = build_backbone("stereonet", init_weights=path)
    for key, value in source.state_dict().items():
        assert torch.equal(net.state_dict()[key], value), key


@pytest.mark.parametrize("fault", ["shape", "missing", "unknown"])
def test_a_wrong_file_names_the_official_key(tmp_path, fault):
    state = random_official_state(official_shapes("stereonet"), seed=6)
    key = "edge_aware_refinements.1.residual_astrous_blocks.2.conv1.0.0.weight"
    if fault == "shape":
        state[key] = torch.zeros(1, 1, 3, 3)
        match = rf"'{key}' .*has shape \(1, 1, 3, 3\)"
    elif fault == "missing":
        del state[key]
        match = rf"lacks 1 .*'{key}'"
    else:
        state["edge_aware_refinements.3.conv2d_out.weight"] = torch.zeros(1)
        match = r"'edge_aware_refinements.3.conv2d_out.weight' is not in"
    with pytest.raises(InitWeightsError, match=match):
        build_backbone("stereonet", init_weights=save_official(state, tmp_path / "w.pth"))


def test_residual_block_has_no_activation_after_the_sum():
    block = BasicBlock(4).eval()
    with torch.no_grad():
        for p in block.parameters():
            p.zero_()  # the branch gives leaky(0) = 0
    x = -torch.rand(1, 4, 5, 5) - 1.0
    assert torch.equal(block(x), x)  # negative values pass unchanged


def test_inputs_are_not_normalised_and_the_refinement_gets_raw_px():
    net = build_backbone("stereonet", preset="tiny").eval()
    seen: dict[str, torch.Tensor] = {}
    net.feature_extraction.downsample[0].register_forward_pre_hook(
        lambda m, args: seen.setdefault("image", args[0]))
    net.edge_aware_refinements[-1].conv2d_feature.register_forward_pre_hook(
        lambda m, args: seen.setdefault("refine", args[0]))
    left, right = torch.rand(1, 3, 64, 128), torch.rand(1, 3, 64, 128)
    with torch.no_grad():
        out = net(left, right)
    assert torch.equal(seen["image"], left)
    half = out["disp_scales"][1]  # the 1/2 refinement feeds the full-resolution one
    torch.testing.assert_close(seen["refine"][:, :1], upsample_disp(half, (64, 128)))


@pytest.mark.parametrize(("variant", "name", "kwargs"),
                         [("multi", *VARIANTS[0]), ("single", *VARIANTS[1])])
def test_known_answer_of_the_official_code(tmp_path, variant, name, kwargs):
    """``tests/data/official_outputs/stereonet.pt`` was produced by the official code
    (meteorshowers/StereoNet-ActiveStereoNet ``models/StereoNet8Xmulti.py`` at 8db6ad9 with
    k = r = 3, ``models/StereoNet_single.py`` at 2e240d1 with k = 3; maxdisp 192, eval mode,
    [0, 1] inputs, on the CPU with ``.cuda()`` a no-op), run outside the project, with
    ``random_official_state(<json>, seed)``: its list of full-resolution maps (coarse, then each
    refinement) is ``upsample_disp`` of our ``disp_scales``, coarse first. The refined maps
    reach ~2800 px: ReLU only, nothing clamps them."""
    ref = torch.load(KNOWN, weights_only=True)
    height, width = ref["size"]
    gen = torch.Generator().manual_seed(ref["input_seed"])
    left = torch.rand(1, 3, height, width, generator=gen)
    right = torch.roll(left, -5, dims=3) * 0.9 + 0.1 * torch.rand(1, 3, height, width,
                                                                    generator=gen)
    state = random_official_state(official_shapes(name), ref["seed"])
    net = build_backbone("stereonet", max_disp=ref["max_disp"], **kwargs,
                         init_weights=save_official(state, tmp_path / "w.pth")).eval()
    with torch.no_grad():
        out = net(left, right)
    full = [upsample_disp(d, (height, width)) for d in out["disp_scales"][::-1]]
    assert len(full) == len(ref[variant])
    for ours, theirs in zip(full, ref[variant], strict=True):
        scale = float(theirs.abs().max())
        torch.testing.assert_close(ours, theirs, atol=1e-4 * scale, rtol=0)
    assert float(out["disp"].max()) > ref["max_disp"]
