"""Monodepth2's official checkpoint (nianticlabs/monodepth2): ``encoder.pth`` + ``depth.pth``,
read and written by :mod:`dms_ray.depth.backbones.official`, and the published forward pass."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import build_backbone
from dms_ray.depth.backbones.official import export_official, official_state
from dms_ray.depth.backbones.weights import InitWeightsError

FILES = (("encoder.pth", "encoder."), ("depth.pth", "depth."))
EXTRAS = {"height": 192, "width": 640, "use_stereo": True}
KNOWN = Path(__file__).parent / "data" / "official_outputs" / "monodepth2.pt"
UNUSED = ("encoder.encoder.fc.weight", "encoder.encoder.fc.bias")


def official_flat() -> dict[str, list[int]]:
    """``monodepth2.json`` as one dict, each key prefixed by its file (``encoder.`` /
    ``depth.``), as :func:`official_state` names them."""
    files = official_shapes("monodepth2")
    return {prefix + key: shape for name, prefix in FILES for key, shape in files[name].items()}


def save_official(state: dict[str, torch.Tensor], folder: Path, extras: bool = True) -> Path:
    """Write ``state`` as the repository's trainer does: one bare state dict per file, the
    encoder's with ``height`` / ``width`` / ``use_stereo``."""
    folder.mkdir(parents=True, exist_ok=True)
    for name, prefix in FILES:
        part = {k[len(prefix):]: v for k, v in state.items() if k.startswith(prefix)}
        if name == "encoder.pth" and extras:
            part.update(EXTRAS)
        torch.save(part, folder / name)
    return folder


def test_default_build_has_the_official_keys_and_shapes():
    net = build_backbone("monodepth2")
    assert shapes_of(official_state(net)) == official_flat()
    # the official count includes the unused fc classifier (512 * 1000 + 1000)
    assert sum(p.numel() for p in net.parameters()) == 14_842_236 - 513_000


def test_official_folder_loads_bit_for_bit(tmp_path):
    state = random_official_state(official_flat(), seed=3)
    net = build_backbone("monodepth2", init_weights=save_official(state, tmp_path / "w"))
    got = official_state(net)
    for key, value in state.items():
        if key in UNUSED:
            assert not got[key].any()  # never used: written as zeros
        else:
            assert torch.equal(got[key], value), key


def test_encoder_file_alone_loads_the_encoder_only(tmp_path):
    state = random_official_state(official_flat(), seed=4)
    folder = save_official(state, tmp_path / "w")
    with torch.random.fork_rng():
        torch.manual_seed(0)
        before = official_state(build_backbone("monodepth2"))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = build_backbone("monodepth2", init_weights=folder / "encoder.pth")
    got = official_state(net)
    for key in state:
        if key.startswith("depth."):
            assert torch.equal(got[key], before[key]), key  # the decoder keeps its init
        elif key not in UNUSED:
            assert torch.equal(got[key], state[key]), key


def test_export_is_the_official_layout_and_reloads_exactly(tmp_path):
    torch.manual_seed(5)
    source = build_backbone("monodepth2")
    with torch.no_grad():
        for value in source.state_dict().values():
            if value.is_floating_point():
                value.add_(torch.randn_like(value))
    written = export_official(source, tmp_path / "out")
    assert [p.name for p in written] == ["encoder.pth", "depth.pth"]
    encoder = torch.load(tmp_path / "out" / "encoder.pth", weights_only=True)
    depth = torch.load(tmp_path / "out" / "depth.pth", weights_only=True)
    files = official_shapes("monodepth2")
    assert {k: v for k, v in encoder.items() if k in EXTRAS} == EXTRAS
    assert shapes_of({k: v for k, v in encoder.items() if k not in EXTRAS}) == \
        files["encoder.pth"]
    assert shapes_of(depth) == files["depth.pth"]
    assert not encoder["encoder.fc.weight"].any()
    net = build_backbone("monodepth2", init_weights=tmp_path / "out")
    for key, value in source.state_dict().items():
        assert torch.equal(net.state_dict()[key], value), key


@pytest.mark.parametrize("fault", ["shape", "missing", "unknown"])
def test_a_wrong_file_names_the_official_key(tmp_path, fault):
    state = random_official_state(official_flat(), seed=6)
    key = "depth.decoder.3.conv.conv.weight"
    if fault == "shape":
        state[key] = torch.zeros(1, 1, 3, 3)
        match = r"'depth.decoder.3.conv.conv.weight' .*has shape \(1, 1, 3, 3\)"
    elif fault == "missing":
        del state[key]
        match = r"lacks 1 .*'depth.decoder.3.conv.conv.weight'"
    else:
        state["depth.decoder.99.conv.weight"] = torch.zeros(1)
        match = r"'depth.decoder.99.conv.weight' is not in"
    folder = save_official(state, tmp_path / "w")
    with pytest.raises(InitWeightsError, match=match):
        build_backbone("monodepth2", init_weights=folder)


def test_known_answer_of_the_official_code(tmp_path):
    """``tests/data/official_outputs/monodepth2.pt`` was produced by the official code
    (nianticlabs/monodepth2 commit b676244: ``ResnetEncoder(18, False)`` + ``DepthDecoder``,
    eval mode, torchvision 0.28 on CPU), run outside the project, with the weights
    ``random_official_state(official_flat(), seed)`` and a ``torch.rand`` input from
    ``input_seed``; its per-scale sigmoids map to dms-ray's px as ``s_i * max_disp / 2^i``."""
    ref = torch.load(KNOWN, weights_only=True)
    state = random_official_state(official_flat(), ref["seed"])
    net = build_backbone("monodepth2", max_disp=ref["max_disp"],
                         init_weights=save_official(state, tmp_path / "w")).eval()
    image = torch.rand(1, 3, *ref["size"], generator=torch.Generator().manual_seed(
        ref["input_seed"]))
    with torch.no_grad():
        out = net(image)
    torch.testing.assert_close(out["disp"], ref["disp"], atol=1e-4 * ref["max_disp"], rtol=0)
    for i, sigmoid in enumerate(ref["sigmoid"]):
        torch.testing.assert_close(out["disp_scales"][i] / (ref["max_disp"] / 2 ** i), sigmoid,
                                   atol=1e-4, rtol=0)
