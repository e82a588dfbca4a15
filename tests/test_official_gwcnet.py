"""GwcNet (GwcNet-GC, the default, and GwcNet-G, preset ``"g"``) against the official code
(github.com/xy-guo/GwcNet): checkpoint keys and file layout, export, wrong files, the published
forward-pass facts, and a known answer of the official code.

Full-size networks at 64x128 on one thread.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from official_weights import official_shapes, random_official_state, shapes_of

from dms_ray.depth.backbones import InitWeightsError, build_backbone, validate_output
from dms_ray.depth.backbones.official import export_official, official_state

H, W = 64, 128
OUTPUTS = Path(__file__).parent / "data" / "official_outputs"
#: (official key file, build_backbone keyword arguments)
VARIANTS = {"gwcnet": {}, "gwcnet_g": {"preset": "g"}}


def build(name: str = "gwcnet", **kwargs) -> torch.nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build_backbone("gwcnet", **{**VARIANTS[name], **kwargs})


def official_file(path: Path, state: dict) -> Path:
    """``state`` saved as xy-guo/GwcNet's ``main.py`` saves a checkpoint."""
    torch.save({"epoch": 7, "model": {f"module.{k}": v for k, v in state.items()},
                "optimizer": {"state": {}, "param_groups": []}}, path)
    return path


def pair(seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(1, 3, H, W, generator=gen), torch.rand(1, 3, H, W, generator=gen)


# ---------------------------------------------------------------------------------------------
# checkpoint keys and files
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_default_builds_have_exactly_the_official_keys_and_shapes(name):
    net = build(name)
    assert shapes_of(official_state(net)) == official_shapes(name)
    expected = {"gwcnet": 6_909_728, "gwcnet_g": 6_518_560}[name]
    assert sum(p.numel() for p in net.parameters()) == expected
    if name == "gwcnet_g":  # the option and the preset are the same network
        assert shapes_of(build_backbone("gwcnet", concat=False).state_dict()) == \
            shapes_of(net.state_dict())


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_an_official_checkpoint_loads_bit_for_bit(tmp_path, name):
    state = random_official_state(official_shapes(name), seed=3)
    path = official_file(tmp_path / "checkpoint_000009.ckpt", state)
    net = build_backbone("gwcnet", init_weights=path, **VARIANTS[name])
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
    (path,) = export_official(source, tmp_path / "gwcnet.ckpt")
    raw = torch.load(path, weights_only=True)
    assert set(raw) == {"epoch", "model", "optimizer"}
    assert all(k.startswith("module.") for k in raw["model"])
    assert shapes_of({k.removeprefix("module."): v for k, v in raw["model"].items()}) == \
        official_shapes("gwcnet")
    again = build_backbone("gwcnet", init_weights=path)
    theirs = again.state_dict()
    for key, value in source.state_dict().items():
        assert torch.equal(theirs[key], value), key


def test_wrong_files_name_the_official_key(tmp_path):
    good = random_official_state(official_shapes("gwcnet"), seed=4)
    bad_shape = dict(good)
    bad_shape["dres0.0.0.weight"] = torch.zeros(32, 40, 3, 3, 3)  # a GwcNet-G tensor
    missing = {k: v for k, v in good.items() if k != "classif3.2.weight"}
    unknown = {**good, "classif3.2.bias": torch.zeros(1)}
    cases = [(bad_shape, r"dres0\.0\.0\.weight.*shape \(32, 40, 3, 3, 3\)"),
             (missing, r"lacks 1 .*classif3\.2\.weight"),
             (unknown, r"classif3\.2\.bias.*is not in")]
    for i, (state, match) in enumerate(cases):
        path = official_file(tmp_path / f"bad{i}.ckpt", state)
        with pytest.raises(InitWeightsError, match=match):
            build_backbone("gwcnet", init_weights=path)
    # a GwcNet-GC checkpoint does not fit GwcNet-G
    with pytest.raises(InitWeightsError, match="lastconv"):
        build_backbone("gwcnet", preset="g",
                       init_weights=official_file(tmp_path / "gc.ckpt", good))


# ---------------------------------------------------------------------------------------------
# the published forward pass
# ---------------------------------------------------------------------------------------------


def test_input_is_imagenet_normalised_and_views_go_through_the_features_one_by_one():
    net = build("gwcnet", preset="tiny").train()
    seen: list[torch.Tensor] = []
    first = net.feature_extraction.firstconv[0][0]
    hook = first.register_forward_hook(lambda m, args, out: seen.append(args[0].detach()))
    left, right = pair(2)
    left2, right2 = torch.cat([left, right]), torch.cat([right, left])
    net(left2, right2)
    hook.remove()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert len(seen) == 2 and all(s.shape[0] == 2 for s in seen)  # one call per view
    torch.testing.assert_close(seen[0], (left2 - mean) / std, rtol=0, atol=1e-6)
    torch.testing.assert_close(seen[1], (right2 - mean) / std, rtol=0, atol=1e-6)


def test_no_activation_after_the_residual_sums():
    """Feature blocks and ``dres1(cost0) + cost0`` return the bare sum: negative values reach
    the next layer (a ReLU after the sum, as dms-ray had, would make them all >= 0)."""
    net = build("gwcnet", preset="tiny").eval()
    seen: dict[str, torch.Tensor] = {}

    def keep(name):
        return lambda m, args, out: seen.__setitem__(name, args[0].detach())

    hooks = [net.feature_extraction.layer2.register_forward_hook(keep("after_layer1")),
             net.dres2.register_forward_hook(keep("cost0"))]
    with torch.no_grad():
        net(*pair(3))
    for h in hooks:
        h.remove()
    assert float(seen["after_layer1"].min()) < 0
    assert float(seen["cost0"].min()) < 0


def test_training_returns_every_classifier_output_and_eval_the_last():
    net = build("gwcnet", preset="tiny", num_hourglass=2).train()
    out = net(*pair(4))
    assert len(out["disp_iters"]) == 3 and out["disp"] is out["disp_iters"][-1]
    net.eval()
    with torch.no_grad():
        out = net(*pair(4))
    assert len(out["disp_iters"]) == 1
    validate_output(out, H, W, None, "gwcnet")


@pytest.mark.parametrize("name", sorted(VARIANTS))
def test_known_answer_of_the_official_code(tmp_path, name):
    """``tests/data/official_outputs/<name>.pt`` was produced by the official code
    (xy-guo/GwcNet at commit 0987074f48b098c6e975a58ca5aacf233b0fb0eb, ``GwcNet_GC(192)`` /
    ``GwcNet_G(192)``, eval mode, run outside the project on CPU, torch 2.13) with the weights
    ``random_official_state(<name>.json, seed)`` and the ImageNet-normalised pair drawn from
    ``input_seed``; dms-ray matched it bit for bit there, in eval and training mode. The file
    also holds the four training-mode outputs (every 4th pixel)."""
    ref = torch.load(OUTPUTS / f"{name}.pt", weights_only=True)
    state = random_official_state(official_shapes(name), ref["seed"])
    net = build_backbone("gwcnet", init_weights=official_file(tmp_path / "w.ckpt", state),
                         **VARIANTS[name]).eval()
    h, w = ref["size"]
    gen = torch.Generator().manual_seed(ref["input_seed"])
    left, right = torch.rand(1, 3, h, w, generator=gen), torch.rand(1, 3, h, w, generator=gen)
    with torch.no_grad():
        disp = net(left, right)["disp"]
    scale = float(ref["disp"].abs().max())
    torch.testing.assert_close(disp, ref["disp"], rtol=0, atol=1e-4 * scale)
    with torch.no_grad():
        iters = net.train()(left, right)["disp_iters"]
    k = ref["train_stride"]
    assert len(iters) == len(ref["train_iters"]) == 4
    for got, want in zip(iters, ref["train_iters"], strict=True):
        torch.testing.assert_close(got[..., ::k, ::k], want, rtol=0, atol=1e-4 * scale)
