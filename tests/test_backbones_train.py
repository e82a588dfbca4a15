"""Training-side checks of the depth backbones: self-supervised learning on a synthetic scene,
PASMnet's own losses, initial weights from a local file, and the multi-scale loss weighting.

Tiny presets at 64x128 on one thread; every test stays within ~20 s on two shared CPU cores.
"""

from __future__ import annotations

import math

import pytest
import torch
from torch import nn

from dms_ray.data.synthetic import SceneConfig, masks_for, render_scene
from dms_ray.depth.backbones import (
    InitWeightsError,
    build_backbone,
    load_init_weights,
    run_backbone,
    tiny_kwargs,
)
from dms_ray.depth.backbones.pasmnet_losses import (
    pam_cycle_loss,
    pasmnet_loss,
    photometric_loss,
)
from dms_ray.depth.losses import min_reprojection_loss, multiscale_loss

H, W = 64, 128


def scene_batch(seeds=(0, 1)) -> tuple[torch.Tensor, ...]:
    """Rendered synthetic scenes (exact disparity, up to ~13 px): left, right ``[B, 3, H, W]``
    in [0, 1], left disparity ``[B, 1, H, W]`` px, and the pixels visible in the right view."""
    cfg = SceneConfig(height=H, width=W)
    out: list[list[torch.Tensor]] = [[], [], [], []]
    for seed in seeds:
        scene = render_scene(seed, cfg, positions={"left": 0.0, "right": 1.0})
        out[0].append(torch.from_numpy(scene.views["left"]).permute(2, 0, 1).float() / 255)
        out[1].append(torch.from_numpy(scene.views["right"]).permute(2, 0, 1).float() / 255)
        out[2].append(torch.from_numpy(scene.disp_left)[None])
        out[3].append(torch.from_numpy(masks_for(scene, {"right": 1.0})["right"].valid)[None])
    return tuple(torch.stack(t) for t in out)


def tiny(name: str, **overrides) -> nn.Module:
    with torch.random.fork_rng():
        torch.manual_seed(0)
        return build_backbone(name, preset="tiny", **overrides)


# ---------------------------------------------------------------------------------------------
# self-supervised learning on a synthetic scene
# ---------------------------------------------------------------------------------------------

#: (steps, Adam learning rate) per network. Measured EPE (px, visible pixels) of the tiny nets
#: on this batch, start -> end: cfnet 4.84 -> 2.57, igev_stereo 9.06 -> 2.91,
#: pasmnet 6.69 -> 3.40, raft_stereo 3.91 -> 2.35.
LEARNING = {"pasmnet": (20, 1e-3), "raft_stereo": (20, 1e-3), "igev_stereo": (20, 2e-3),
            "cfnet": (20, 1e-3)}


@pytest.mark.parametrize("name", sorted(LEARNING))
def test_self_supervised_steps_lower_the_epe(name):
    """Adam on the photometric loss (``losses.multiscale_loss`` against the real right view,
    over every output scale) of two fixed scenes: the end-point error against the exact
    disparity must fall well below its start."""
    left, right, gt, visible = scene_batch()
    net = tiny(name)
    steps, lr = LEARNING[name]
    opt = torch.optim.Adam(net.parameters(), lr=lr)

    def epe() -> float:
        with torch.no_grad():
            disp = run_backbone(net, left, right)["disp"]
        return float((disp - gt).abs()[visible].mean())

    start = epe()
    losses = []
    for _ in range(steps):
        out = run_backbone(net, left, right)
        loss, _ = multiscale_loss(left, {1.0: right}, out["disp_scales"])
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    end = epe()
    assert all(math.isfinite(v) for v in losses)
    assert end < 0.8 * start, (name, start, end, losses)
    assert losses[-1] < losses[0]


def test_pasmnet_losses_are_finite_and_favour_the_true_disparity():
    left, right, gt, visible = scene_batch((2,))
    net = tiny("pasmnet")
    out = run_backbone(net, left, right)
    total, logs = pasmnet_loss(out, left, right)
    assert math.isfinite(total.item()) and set(logs) >= {"pam_cycle", "pam_photometric"}
    total.backward()
    assert all(p.grad is not None for p in net.cas_pam.parameters())
    # the photometric term is lower at the true disparity than off by 2 px
    mask = visible.float()
    assert photometric_loss(left, right, gt, mask) < photometric_loss(left, right, gt + 2, mask)
    # a perfect cycle (identity attention) costs nothing
    eye = torch.eye(8).expand(1, 4, 8, 8)
    ones = torch.ones(1, 1, 4, 8)
    assert pam_cycle_loss([(eye, eye)], [(ones, ones)], weights=[1.0]).item() == 0.0
    with pytest.raises(ValueError, match="training mode"):
        pasmnet_loss({"disp": gt}, left, right)


# ---------------------------------------------------------------------------------------------
# initial weights from a local file
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".pt", ".safetensors"])
def test_init_weights_round_trip(tmp_path, suffix):
    source = tiny("stereonet")
    with torch.no_grad():
        for p in source.parameters():
            p.add_(0.5)
    path = tmp_path / f"weights{suffix}"
    state = source.state_dict()
    if suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file({k: v.contiguous() for k, v in state.items()}, str(path))
    else:
        torch.save({"state_dict": {f"module.{k}": v for k, v in state.items()}}, path)
    net = build_backbone("stereonet", preset="tiny", init_weights=path)
    for key, value in net.state_dict().items():
        torch.testing.assert_close(value, state[key])


def test_init_weights_errors_name_the_file_and_the_key(tmp_path):
    net = tiny("stereonet")
    state = net.state_dict()
    bad_shape = dict(state)
    key = next(k for k, v in state.items() if v.ndim == 4)
    bad_shape[key] = torch.zeros(1, 1, 1, 1)
    torch.save(bad_shape, tmp_path / "shape.pth")
    with pytest.raises(InitWeightsError, match=rf"shape.pth.*{key}.*\(1, 1, 1, 1\)"):
        load_init_weights(net, tmp_path / "shape.pth")
    torch.save({**state, "extra.weight": torch.zeros(1)}, tmp_path / "extra.pth")
    with pytest.raises(InitWeightsError, match=r"extra.pth.*'extra.weight' is not in"):
        load_init_weights(net, tmp_path / "extra.pth")
    missing = dict(state)
    missing.pop(key)
    torch.save(missing, tmp_path / "missing.pth")
    with pytest.raises(InitWeightsError, match=rf"missing.pth.*lacks 1 .*{key}"):
        load_init_weights(net, tmp_path / "missing.pth")
    with pytest.raises(InitWeightsError, match="no such file"):
        load_init_weights(net, tmp_path / "nope.pt")


def torchvision_resnet18_state(width: int = 64) -> dict[str, torch.Tensor]:
    """A state dict with torchvision's ResNet-18 key names and shapes (random values)."""
    gen = torch.Generator().manual_seed(0)
    state: dict[str, torch.Tensor] = {}

    def conv(name: str, out_ch: int, in_ch: int, k: int) -> None:
        state[f"{name}.weight"] = torch.randn(out_ch, in_ch, k, k, generator=gen)

    def bn(name: str, ch: int) -> None:
        state[f"{name}.weight"] = torch.rand(ch, generator=gen) + 0.5
        state[f"{name}.bias"] = torch.randn(ch, generator=gen)
        state[f"{name}.running_mean"] = torch.randn(ch, generator=gen)
        state[f"{name}.running_var"] = torch.rand(ch, generator=gen) + 0.5
        state[f"{name}.num_batches_tracked"] = torch.tensor(7)

    conv("conv1", width, 3, 7)
    bn("bn1", width)
    in_ch = width
    for layer, out_ch in enumerate((width, 2 * width, 4 * width, 8 * width), start=1):
        for block in range(2):
            prefix = f"layer{layer}.{block}"
            conv(f"{prefix}.conv1", out_ch, in_ch if block == 0 else out_ch, 3)
            bn(f"{prefix}.bn1", out_ch)
            conv(f"{prefix}.conv2", out_ch, out_ch, 3)
            bn(f"{prefix}.bn2", out_ch)
            if block == 0 and layer > 1:
                conv(f"{prefix}.downsample.0", out_ch, in_ch, 1)
                bn(f"{prefix}.downsample.1", out_ch)
        in_ch = out_ch
    state["fc.weight"] = torch.randn(1000, 8 * width, generator=gen)
    state["fc.bias"] = torch.randn(1000, generator=gen)
    return state


def test_monodepth2_accepts_torchvision_resnet18_keys(tmp_path):
    state = torchvision_resnet18_state(width=16)
    torch.save(state, tmp_path / "resnet18.pth")
    kwargs = {**tiny_kwargs("monodepth2"), "width": 16, "layers": (2, 2, 2, 2)}
    with torch.random.fork_rng():
        torch.manual_seed(0)
        before = build_backbone("monodepth2", **kwargs).state_dict()
    with torch.random.fork_rng():
        torch.manual_seed(0)
        net = build_backbone("monodepth2", **kwargs, init_weights=tmp_path / "resnet18.pth")
    loaded = net.state_dict()
    enc = net.encoder
    torch.testing.assert_close(enc.stem[0].weight, state["conv1.weight"])
    torch.testing.assert_close(enc.stem[1].running_var, state["bn1.running_var"])
    torch.testing.assert_close(enc.stages[1][0].conv1[0].weight, state["layer2.0.conv1.weight"])
    torch.testing.assert_close(enc.stages[3][1].conv2[1].bias, state["layer4.1.bn2.bias"])
    torch.testing.assert_close(enc.stages[2][0].skip[0].weight,
                               state["layer3.0.downsample.0.weight"])
    decoder = [k for k in loaded if not k.startswith("encoder.")]
    assert decoder and all(torch.equal(loaded[k], before[k]) for k in decoder)  # untouched
    # an encoder of another depth does not fit: the error names the file and the key
    torch.save(torchvision_resnet18_state(width=8), tmp_path / "narrow.pth")
    with pytest.raises(InitWeightsError, match=r"narrow.pth.*'encoder.stem.0.weight'"):
        load_init_weights(net, tmp_path / "narrow.pth")


# ---------------------------------------------------------------------------------------------
# multi-scale loss weighting
# ---------------------------------------------------------------------------------------------


def test_multiscale_loss_weights_scales_equally_by_default():
    left, right, gt, _ = scene_batch((3,))
    disps = [torch.nn.functional.interpolate(gt, scale_factor=0.5 ** i) * 0.5 ** i + 1.0
             for i in range(3)]  # 1 px off, in each scale's own pixels
    kwargs = {"smoothness_weight": 0.0}
    equal, extras = multiscale_loss(left, {1.0: right}, disps, **kwargs)
    torch.testing.assert_close(equal, extras["photometric"].mean())
    halving, extras = multiscale_loss(left, {1.0: right}, disps, scale_weighting="halving",
                                      **kwargs)
    torch.testing.assert_close(halving, (extras["photometric"]
                                         * torch.tensor([1.0, 0.5, 0.25])).sum())
    single, _ = min_reprojection_loss(left, {1.0: right}, disps[0])
    explicit, _ = multiscale_loss(left, {1.0: right}, disps, weights=[1, 0, 0], **kwargs)
    torch.testing.assert_close(explicit, single)
    with pytest.raises(ValueError, match="scale_weighting"):
        multiscale_loss(left, {1.0: right}, disps, scale_weighting="monodepth2")
