"""PASMnet's official checkpoint (The-Learning-And-Vision-Atelier-LAVA/PAM) and its published
forward pass: no disparity band by default, an uncapped refinement residual, the
partial-convolution fill's ``1 + 1e-4`` divisor."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import build_backbone
from dms_ray.depth.backbones.official import export_official, official_state
from dms_ray.depth.backbones.pasmnet_attention import fill_invalid, output_module
from dms_ray.depth.backbones.weights import InitWeightsError

KNOWN = Path(__file__).parent / "data" / "official_outputs" / "pasmnet.pt"


def test_default_build_has_the_official_keys_and_shapes():
    net = build_backbone("pasmnet")
    assert shapes_of(official_state(net)) == official_shapes("pasmnet")
    assert sum(p.numel() for p in net.parameters()) == 7_818_432


@pytest.mark.parametrize("layout", ["pth.tar", "bare"])
def test_official_file_loads_bit_for_bit(tmp_path, layout):
    state = random_official_state(official_shapes("pasmnet"), seed=3)
    path = tmp_path / "PASMnet_sceneflow_epoch10.pth.tar"
    if layout == "bare":
        torch.save(state, path)
    else:  # train.py's save_ckpt
        torch.save({"epoch": 10, "state_dict": state, "loss": [0.5, 0.4], "EPE": [2.0, 1.5]}, path)
    net = build_backbone("pasmnet", init_weights=path)
    got = official_state(net)
    assert all(torch.equal(got[k], v) for k, v in state.items())


def test_export_is_the_official_layout_and_reloads_exactly(tmp_path):
    torch.manual_seed(5)
    source = build_backbone("pasmnet")
    with torch.no_grad():
        for value in source.state_dict().values():
            if value.is_floating_point():
                value.add_(torch.randn_like(value))
    (path,) = export_official(source, tmp_path / "pasmnet.pth.tar")
    saved = torch.load(path, weights_only=True)
    assert set(saved) == {"epoch", "state_dict", "loss", "EPE"}
    assert shapes_of(saved["state_dict"]) == official_shapes("pasmnet")  # no prefix
    net = build_backbone("pasmnet", init_weights=path)
    for key, value in source.state_dict().items():
        assert torch.equal(net.state_dict()[key], value), key


@pytest.mark.parametrize("fault", ["shape", "missing", "unknown"])
def test_a_wrong_file_names_the_official_key(tmp_path, fault):
    state = random_official_state(official_shapes("pasmnet"), seed=6)
    key = "cas_pam.stage2.pab3.head.3.weight"
    if fault == "shape":
        state[key] = torch.zeros(1, 1, 3, 3)
        match = rf"'{key}' .*has shape \(1, 1, 3, 3\)"
    elif fault == "missing":
        del state[key]
        match = rf"lacks 1 .*'{key}'"
    else:
        state["cas_pam.stage4.pab1.query.0.weight"] = torch.zeros(1)
        match = r"'cas_pam.stage4.pab1.query.0.weight' is not in"
    torch.save({"epoch": 1, "state_dict": state, "loss": [], "EPE": []}, tmp_path / "w.pth.tar")
    with pytest.raises(InitWeightsError, match=match):
        build_backbone("pasmnet", init_weights=tmp_path / "w.pth.tar")


def test_the_fill_divides_by_one_plus_1e_4_per_pixel():
    disp = torch.tensor([5.0, 1.0, 2.0, 3.0, 4.0, 6.0]).view(1, 1, 1, 6)
    valid = torch.tensor([0.0, 1, 0, 0, 1, 0]).view(1, 1, 1, 6)
    base = torch.tensor(1.0) + 1e-4
    want = torch.stack([1 / base, torch.tensor(1.0), 1 / base, 1 / base ** 2,
                        torch.tensor(4.0), 4 / base]).view(1, 1, 1, 6)
    torch.testing.assert_close(fill_invalid(disp, valid), want, rtol=1e-7, atol=0)


def test_no_disparity_band_by_default():
    """The published max_disp = 0: every x' <= x is admissible (a band of max_disp // s only
    with ``band``)."""
    w = 16
    cost = torch.zeros(1, 1, w, w)
    for x in range(10, w):
        cost[0, 0, x, x - 10] = 50.0  # strong evidence for d = 10
    out = output_module((cost, cost.transpose(-1, -2)), None, False, morphology=False)
    assert out["disp"][0, 0, 0, 12] > 9.9
    banded = output_module((cost, cost.transpose(-1, -2)), 4, False, morphology=False)
    assert banded["disp"][0, 0, 0, 12] < 4
    net = build_backbone("pasmnet", preset="tiny")
    assert not net.band


def known_answer_inputs(ref: dict) -> tuple[torch.Tensor, torch.Tensor]:
    height, width = ref["size"]
    gen = torch.Generator().manual_seed(ref["input_seed"])
    left = torch.rand(1, 3, height, width, generator=gen)
    right = torch.roll(left, -5, dims=3) * 0.9 + 0.1 * torch.rand(1, 3, height, width,
                                                                    generator=gen)
    return left, right


@pytest.mark.parametrize(("band", "key"), [(False, "disp"), (True, "disp_band8")])
def test_known_answer_of_the_official_code(tmp_path, band, key):
    """``tests/data/official_outputs/pasmnet.pt`` was produced by the official code
    (The-Learning-And-Vision-Atelier-LAVA/PAM commit c3a69d4, ``PASMnet/models``, eval mode,
    ImageNet-normalised inputs, ``max_disp`` 0 for ``disp`` and 8 for ``disp_band8``), run
    outside the project, with ``random_official_state(pasmnet.json, seed)``. Its refined
    output reaches ~3800 px: the residual is not capped and the output not clamped."""
    ref = torch.load(KNOWN, weights_only=True)
    state = random_official_state(official_shapes("pasmnet"), ref["seed"])
    torch.save({"epoch": 1, "state_dict": state, "loss": [], "EPE": []}, tmp_path / "w.pth.tar")
    net = build_backbone("pasmnet", max_disp=8 if band else 192, band=band,
                         init_weights=tmp_path / "w.pth.tar").eval()
    with torch.no_grad():
        out = net(*known_answer_inputs(ref))
    scale = float(ref[key].abs().max())
    assert scale > 1000  # far above max_disp: nothing caps it
    torch.testing.assert_close(out["disp"], ref[key], atol=1e-4 * scale, rtol=0)
    torch.testing.assert_close(out["disp_scales"][1], ref[key.replace("disp", "disp4")],
                               atol=1e-4, rtol=0)
