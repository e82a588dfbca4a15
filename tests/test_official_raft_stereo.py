"""RAFT-Stereo against the official code (github.com/princeton-vl/RAFT-Stereo): checkpoint keys
and file layout, export, wrong files, the published forward-pass facts, the real-time preset,
and a known answer of the official code.

Full-size networks at 32x64 (a few iterations) on one thread.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import InitWeightsError, build_backbone, validate_output
from dms_ray.depth.backbones.official import export_official, official_state
from dms_ray.depth.backbones.raft_stereo import CorrPyramid1D

NAME = "raft_stereo"
H, W = 32, 64
OUTPUTS = Path(__file__).parent / "data" / "official_outputs"


def build(**kwargs) -> torch.nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build_backbone(NAME, **kwargs)


def official_file(path: Path, state: dict) -> Path:
    """``state`` saved as RAFT-Stereo's ``train_stereo.py`` saves a checkpoint: the
    ``state_dict()`` of an ``nn.DataParallel``."""
    torch.save({f"module.{k}": v for k, v in state.items()}, path)
    return path


def tied(state: dict) -> dict:
    """A random official state as a real checkpoint has it: RAFT's residual blocks save their
    projection norm twice (``norm3.*`` and ``downsample.1.*``, one module), so the two agree."""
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
    assert shapes_of(net.state_dict()) == official_shapes(NAME)  # no renames at all
    assert sum(p.numel() for p in net.parameters()) == 11_116_176


def test_an_official_checkpoint_loads_bit_for_bit(tmp_path):
    state = tied(random_official_state(official_shapes(NAME), seed=3))
    net = build_backbone(NAME, init_weights=official_file(tmp_path / "raftstereo-x.pth", state))
    got = official_state(net)
    assert set(got) == set(state)
    for key, value in state.items():
        assert torch.equal(got[key], value), key


def test_export_then_load_is_exact_and_has_the_official_layout(tmp_path):
    source = build()
    with torch.no_grad():  # non-default BatchNorm statistics too
        for key, value in source.state_dict().items():
            if value.is_floating_point():
                value.add_(torch.randn(value.shape, generator=torch.Generator().manual_seed(
                    len(key))) * 0.01)
    (path,) = export_official(source, tmp_path / "raft.pth")
    raw = torch.load(path, weights_only=True)
    assert all(k.startswith("module.") for k in raw)  # a bare DataParallel state dict
    assert shapes_of({k.removeprefix("module."): v for k, v in raw.items()}) == \
        official_shapes(NAME)
    again = build_backbone(NAME, init_weights=path)
    theirs = again.state_dict()
    for key, value in source.state_dict().items():
        assert torch.equal(theirs[key], value), key


def test_wrong_files_name_the_official_key(tmp_path):
    good = random_official_state(official_shapes(NAME), seed=4)
    bad_shape = dict(good)
    # dms-ray's old 1-channel flow conv
    bad_shape["update_block.encoder.convf1.weight"] = torch.zeros(64, 1, 7, 7)
    missing = {k: v for k, v in good.items() if k != "update_block.mask.2.bias"}
    unknown = {**good, "update_block.gru32.convh.weight": torch.zeros(1)}
    cases = [(bad_shape, r"update_block\.encoder\.convf1\.weight.*shape \(64, 1, 7, 7\)"),
             (missing, r"lacks 1 .*update_block\.mask\.2\.bias"),
             (unknown, r"update_block\.gru32\.convh\.weight.*is not in")]
    for i, (state, match) in enumerate(cases):
        with pytest.raises(InitWeightsError, match=match):
            build_backbone(NAME, init_weights=official_file(tmp_path / f"bad{i}.pth", state))


def test_the_realtime_checkpoint_layout_loads_into_the_realtime_preset(tmp_path):
    """The official real-time model (2 GRU levels) still builds ``cnet.layer5``,
    ``cnet.outputs32`` and ``update_block.gru32``: unused, dropped on load, zeros on export."""
    net = build(preset="realtime", width=8)
    shapes = shapes_of(official_state(net))
    extra = {k for k in shapes if k not in net.state_dict()}
    assert {k.split(".")[0] + "." + k.split(".")[1] for k in extra} == {
        "cnet.layer5", "cnet.outputs32", "update_block.gru32"}
    assert "conv2.1.weight" in shapes and not any(k.startswith("fnet.") for k in shapes)
    state = tied(random_official_state(shapes, seed=5))
    loaded = build_backbone(NAME, preset="realtime", width=8,
                            init_weights=official_file(tmp_path / "rt.pth", state))
    got = official_state(loaded)
    for key, value in state.items():
        assert torch.equal(got[key], value if key not in extra else torch.zeros_like(value)), key
    loaded.eval()
    with torch.no_grad():
        out = loaded(*pair(6))
    validate_output(out, H, W, None, NAME)


# ---------------------------------------------------------------------------------------------
# the published forward pass
# ---------------------------------------------------------------------------------------------


def test_input_is_mapped_from_0_255_to_minus_1_1_as_published():
    net = build(preset="tiny").eval()
    seen: list[torch.Tensor] = []
    hook = net.fnet.conv1.register_forward_hook(lambda m, a, out: seen.append(a[0].detach()))
    left, right = pair(2)
    with torch.no_grad():
        net(left, right)
    hook.remove()
    # the official 2 * (x / 255) - 1 of x = 255 * image, bit for bit
    assert torch.equal(seen[0], torch.cat([2 * ((left * 255) / 255.0) - 1.0,
                                           2 * ((right * 255) / 255.0) - 1.0]))


def test_the_flow_has_two_channels_and_its_vertical_part_stays_zero():
    """``convf1`` sees ``(-d, 0)``; the flow head's second channel is dropped."""
    net = build(preset="tiny").eval()
    seen: list[torch.Tensor] = []
    enc = net.update_block.encoder
    hook = enc.convf1.register_forward_hook(lambda m, a, out: seen.append(a[0].detach()))
    left, right = pair(3)
    with torch.no_grad():
        disp = net(left, right, iters=3)["disp"]
        assert enc.convf1.in_channels == 2 and enc.conv.out_channels == 2 * net.width - 2
        assert net.update_block.flow_head.conv2.out_channels == 2
        net.update_block.flow_head.conv2.bias[1] += 5.0  # the vertical delta: ignored
        again = net(left, right, iters=3)["disp"]
    hook.remove()
    assert len(seen) == 6 and all(s.shape[1] == 2 for s in seen)
    assert all(float(s[:, 1].abs().max()) == 0.0 for s in seen)
    assert float(seen[1][:, 0].abs().max()) > 0  # after one update the flow moved
    assert torch.equal(disp, again)


def test_pooled_levels_are_sampled_at_x_over_2_to_the_level():
    gen = torch.Generator().manual_seed(4)
    fl = torch.randn(1, 4, 2, 8, generator=gen)
    fr = torch.randn(1, 4, 2, 8, generator=gen)
    pyr = CorrPyramid1D(fl, fr, num_levels=3, radius=1)
    corr = pyr.lookup(torch.full((1, 1, 2, 8), 2.0))  # [1, 3 * 3, 2, 8]
    y, x = 1, 5
    full = torch.einsum("c,cv->v", fl[0, :, y, x], fr[0, :, y]) / 2.0
    # level 1 at (x - d) / 2 = 1.5: halfway between cells 1 and 2 (the published convention;
    # cell centres, (3 - 0.5) / 2 = 1.25, would weigh them 0.75 / 0.25)
    cells = full.view(4, 2).mean(1)
    torch.testing.assert_close(corr[0, 4, y, x], 0.5 * cells[1] + 0.5 * cells[2])
    # level 2 at 3 / 4 = 0.75, its neighbours -0.25 (a quarter of cell 0) and 1.75
    quads = full.view(2, 4).mean(1)
    torch.testing.assert_close(corr[0, 7, y, x], 0.25 * quads[0] + 0.75 * quads[1])
    torch.testing.assert_close(corr[0, 6, y, x], 0.75 * quads[0])
    torch.testing.assert_close(corr[0, 8, y, x], 0.25 * quads[1])


def test_outputs_are_not_clamped():
    net = build(preset="tiny").eval()
    left, right = pair(5)
    with torch.no_grad():
        net.update_block.flow_head.conv2.bias[0] += 20.0  # flow x up: disparity negative
        low = net(left, right)["disp"]
        net.update_block.flow_head.conv2.bias[0] -= 60.0  # far beyond max_disp (32)
        high = net(left, right)["disp"]
    assert float(low.max()) < 0
    assert float(high.min()) > net.max_disp
    validate_output({"disp": high, "disp_scales": [high], "disp_iters": [high]}, H, W, None,
                    NAME)


def test_training_returns_every_iterate_and_eval_the_last():
    net = build(preset="tiny", iters=4, test_iters=2).train()
    out = net(*pair(7))
    assert len(out["disp_iters"]) == 4 and out["disp"] is out["disp_iters"][-1]
    out["disp"].mean().backward()
    net.eval()
    with torch.no_grad():
        assert len(net(*pair(7))["disp_iters"]) == 1


def test_known_answer_of_the_official_code(tmp_path):
    """``tests/data/official_outputs/raft_stereo.pt`` was produced by the official code
    (princeton-vl/RAFT-Stereo at commit 6068c1a, ``RAFTStereo(args)`` with the default arguments
    of ``train_stereo.py``, ``corr_implementation="reg"``, run outside the project on CPU, torch
    2.13) with the weights ``random_official_state(raft_stereo.json, seed)``, the pair drawn from
    ``input_seed`` in [0, 1] and given to it x 255, ``test_mode=True`` (disp = -flow_up) for
    ``iters`` iterations and in training mode for ``train_iters``. dms-ray matched it bit for bit
    there (also at 64x128 with 32 iterations, and the real-time configuration)."""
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
    assert len(iters) == len(ref["train_disp_iters"]) == ref["train_iters"]
    for got, want in zip(iters, ref["train_disp_iters"], strict=True):
        torch.testing.assert_close(got, want, rtol=0, atol=1e-4 * scale)
