"""Disparity networks for stage 2, behind one registry and one output contract.

Registry
--------
``build_backbone(name, **kwargs)`` builds a registered network (``list_backbones()``:
``cfnet``, ``gwcnet``, ``igev_stereo``, ``monodepth2``, ``pasmnet``, ``raft_stereo``,
``stereonet``) or a plug-in named ``"package.module:callable"``: the module is imported and the
callable is called with ``kwargs``; it must return a ``torch.nn.Module``.
``@register(name, tiny={...}, presets={...})`` adds a builder. Presets: ``build_backbone(name,
preset="tiny")`` (every network; also ``tiny_kwargs(name)``) trains a step at 64x128 on CPU in
about a second or less; further presets per network (``list_presets(name)``, e.g. RAFT-Stereo's
``"realtime"``); explicit ``kwargs`` override a preset's. The default (no preset) is the full,
published size. Every built-in accepts ``max_disp`` (px at input resolution, default 192) and
``width`` (base channel count), plus its own options. ``init_weights=PATH`` loads a local state
dict into any network (:func:`load_init_weights`; ``.pt`` / ``.pth`` / ``.safetensors``, and
torchvision ResNet-18 keys for Monodepth2's encoder), and every built-in's official checkpoint
as its repository saves it (:mod:`.official`; ``export_official`` writes one back). A config
names a plug-in like a built-in::

    net = build_backbone("my_pkg.nets:make_net", max_disp=192, width=32)  # make_net(**kwargs)

Default builds (parameters): CFNet 22.4 M, GwcNet 6.9 M (``preset="g"``: GwcNet-G, 6.5 M),
IGEV-Stereo 12.6 M, Monodepth2 14.3 M, PASMnet 7.8 M, RAFT-Stereo 11.1 M, StereoNet 0.40 M.

A plug-in's network may return this contract's dict or a bare ``[B, 1, H, W]`` disparity tensor
(:func:`run_backbone` / :func:`as_disp_dict` complete it); it is taken as stereo unless its
class sets ``is_stereo = False``.

Inputs (contract)
-----------------
* ``left``, ``right``: float ``[B, 3, H, W]`` RGB in ``[0, 1]`` (each net normalises inside).
* ``H`` and ``W`` multiples of ``SIZE_MULTIPLE = 32``; anything else raises
  :class:`InputSizeError` (pad, e.g. KITTI 375x1242 -> 384x1248).
* Stereo networks (``net.is_stereo`` True): ``net(left, right)``; monocular
  (``is_stereo`` False): ``net(left)``. ``run_backbone(net, left, right)`` calls either kind.

Output dictionary (contract, Monodepth2-style)
----------------------------------------------
``out = net(...)`` is a dict with

* ``"disp"``: ``[B, 1, H, W]`` disparity of the left image in **pixels of the input
  resolution**; left pixel ``(x, y)`` is seen by the right view at ``(x - disp, y)``. Every
  built-in computes its published forward pass and returns its output unclamped (RAFT-Stereo's
  and IGEV-Stereo's iterates can dip below 0, PASMnet's and StereoNet's exceed ``max_disp``);
  :func:`clamp_output` (``loss.clamp_disp``, on in training) clamps to ``[0, max_disp]``.
* ``"disp_scales"``: list, finest first, of ``[B, 1, h_i, w_i]`` disparities in **pixels of their
  own resolution** (so in ``[0, max_disp * w_i / W]``); ``disp_scales[0] is disp``. Multi-scale
  losses either compare at ``(h_i, w_i)`` or resize with :func:`upsample_disp`, which rescales
  the values. Built-ins: StereoNet ``[1, 1/2, 1/4, 1/8]``, PASMnet ``[1, 1/4, 1/8, 1/16]``,
  Monodepth2 ``[1, 1/2, 1/4, 1/8]``, CFNet ``[1, 1/4, 1/8]``, GwcNet, RAFT-Stereo and
  IGEV-Stereo ``[1]``.
* ``"disp_iters"``: list, first to last, of full-resolution ``[B, 1, H, W]`` predictions of a
  sequence (RAFT-Stereo's GRU iterates; IGEV-Stereo's initial disparity and GRU iterates;
  GwcNet's stacked-hourglass and CFNet's nine deep-supervision outputs, in training mode) for
  sequence / deep-supervision losses; ``disp_iters[-1] is disp``. ``[disp]`` for single-shot nets
  and in eval mode.
* optional extras, e.g. PASMnet's ``"valid_mask"`` ``[B, 1, H, W]`` in ``{0, 1}`` and, in
  training mode, ``"pam"`` (attention maps for :mod:`.pasmnet_losses`).

:func:`validate_output` checks a dict against this contract.
"""

# Importing the model modules registers them (a dict insertion; nothing else happens).
from dms_ray.depth.backbones import (  # noqa: F401
    cfnet,
    gwcnet,
    igev_stereo,
    monodepth2,
    pasmnet,
    raft_stereo,
    stereonet,
)
from dms_ray.depth.backbones.common import (
    OUTPUT_KEYS,
    SIZE_MULTIPLE,
    BackboneError,
    BackboneOutputError,
    InputSizeError,
    clamp_output,
    disp_output,
    upsample_disp,
    validate_output,
)
from dms_ray.depth.backbones.official import OfficialFormat, export_official, official_state
from dms_ray.depth.backbones.registry import (
    BACKBONES,
    PRESETS,
    PluginError,
    UnknownBackboneError,
    as_disp_dict,
    build_backbone,
    is_stereo,
    list_backbones,
    list_presets,
    preset_kwargs,
    register,
    resolve_plugin,
    run_backbone,
    tiny_kwargs,
)
from dms_ray.depth.backbones.weights import InitWeightsError, load_init_weights

__all__ = [
    "BACKBONES",
    "OUTPUT_KEYS",
    "PRESETS",
    "SIZE_MULTIPLE",
    "BackboneError",
    "BackboneOutputError",
    "InitWeightsError",
    "InputSizeError",
    "OfficialFormat",
    "PluginError",
    "UnknownBackboneError",
    "as_disp_dict",
    "build_backbone",
    "clamp_output",
    "disp_output",
    "export_official",
    "is_stereo",
    "list_backbones",
    "list_presets",
    "load_init_weights",
    "official_state",
    "preset_kwargs",
    "register",
    "resolve_plugin",
    "run_backbone",
    "tiny_kwargs",
    "upsample_disp",
    "validate_output",
]
