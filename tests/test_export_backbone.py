"""jobs/export_backbone.py: a trained run's network written as its official repository saves a
checkpoint, read back bit for bit; bad sources are exit status 2 with the path named."""

from __future__ import annotations

import torch

from dms_ray.config import dump_yaml, load_config
from dms_ray.depth.backbones import load_init_weights
from dms_ray.depth.checkpoints import write_checkpoint
from dms_ray.depth.config import DepthConfig
from dms_ray.depth.loop import build_model
from dms_ray.depth.step import StepState
from jobs.export_backbone import main


def _trained_run(tmp_path, backbone: str):
    """A run folder as train_depth leaves it: config.yaml + checkpoints/checkpoint_N."""
    run = tmp_path / "run"
    cfg = load_config(DepthConfig, None, [f"model.backbone={backbone}", "model.tiny=true",
                                          f"output={run}"])
    net = build_model(cfg)
    gen = torch.Generator().manual_seed(3)
    with torch.no_grad():  # weights no fresh build has
        for p in net.parameters():
            p.copy_(torch.randn(p.shape, generator=gen))
    state = StepState(optimizer=torch.optim.SGD(net.parameters(), lr=0.1), global_step=7)
    write_checkpoint(run / "checkpoints" / "checkpoint_00000007", net, state, cfg)
    dump_yaml(cfg, run / "config.yaml")
    return run, cfg, net


def test_export_writes_the_official_layout_and_loads_back_bit_exact(tmp_path, capsys):
    run, cfg, net = _trained_run(tmp_path, "gwcnet")
    out = tmp_path / "gwcnet_dms.ckpt"
    assert main([str(run), "--out", str(out)]) == 0
    assert "step 7" in capsys.readouterr().out
    raw = torch.load(out, weights_only=True)
    assert set(raw) >= {"model"} and all(k.startswith("module.") for k in raw["model"])  # GwcNet's
    fresh = load_init_weights(build_model(cfg), out)
    for key, value in net.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key


def test_export_of_a_split_format_writes_its_folder(tmp_path):
    run, cfg, net = _trained_run(tmp_path, "monodepth2")
    out = tmp_path / "md2"
    assert main([str(run / "checkpoints" / "checkpoint_00000007"), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["depth.pth", "encoder.pth"]
    fresh = load_init_weights(build_model(cfg), out)
    for key, value in net.state_dict().items():
        assert torch.equal(fresh.state_dict()[key], value), key


def test_export_errors_name_the_source(tmp_path, capsys):
    assert main([str(tmp_path / "nope"), "--out", str(tmp_path / "x.pth")]) == 2
    assert "nope" in capsys.readouterr().err
    run, _, _ = _trained_run(tmp_path, "gwcnet")
    (run / "config.yaml").unlink()
    assert main([str(run), "--out", str(tmp_path / "x.pth")]) == 2
    assert "config.yaml" in capsys.readouterr().err
    assert not (tmp_path / "x.pth").exists()
