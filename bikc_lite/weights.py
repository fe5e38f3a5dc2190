"""How trained weights are stored: int8 per output channel with float16 for the rest
(:func:`quantize_state` / :func:`dequantize_state`), and the copies ``pretrained add`` ships
(float32, float16 or int8: :data:`STORAGE`)."""

from __future__ import annotations

from pathlib import Path

import torch


INT8_SCALES = "int8_scales"
"""Key of a ``policy.pt`` stored with int8 weights (:func:`quantize_state`): {part: {name: scales}}."""


def quantize_tensor(w: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Symmetric int8 quantization per output channel (dim 0) of a float tensor ``(C, ...)``.

    s_c = max |w_c| / 127 (1 where a channel is all zero), q = round(w / s_c) in [-127, 127];
    ``q * s_c`` is within s_c / 2 of w everywhere. Returns ``(q int8, s (C,) float32)``.
    """
    w = w.detach().float()
    amax = w.abs().reshape(w.shape[0], -1).amax(dim=1)
    scale = torch.where(amax > 0, amax / 127.0, torch.ones_like(amax))
    shape = (-1,) + (1,) * (w.dim() - 1)
    q = torch.round(w / scale.view(shape)).clamp(-127, 127).to(torch.int8)
    return q, scale


INT8_KEEP = ("unet.final", "head")
"""Tensors (name prefixes) that int8 storage keeps in float16: the layers that write the output
(the UNet's final block, the predictor's and ACT's heads). Their rounding reaches the actions
undamped: on the conveyor CP, quantizing ``unet.final`` alone moved the sampled chunk by 0.006
(normalized units, mean), five times more than any other layer, and the closed loop fell from 44%
to 10% with every layer in int8."""


def quantize_state(state: dict, min_numel: int = 256, keep: tuple[str, ...] = INT8_KEEP) -> dict:
    """A ``policy.pt`` state ({part: state_dict}) with every float tensor of at least 2 dims and
    ``min_numel`` entries stored as int8 per output channel (:func:`quantize_tensor`), except
    those whose name starts with one of ``keep``, and the other float tensors (biases, norms,
    small tables, the kept layers) as float16. :func:`dequantize_state` undoes it."""
    out, scales = {}, {}
    for part, sd in state.items():
        if sd is None:
            out[part] = None
            continue
        out[part], scales[part] = {}, {}
        for k, v in sd.items():
            if v.is_floating_point() and v.dim() >= 2 and v.numel() >= min_numel and not k.startswith(keep):
                out[part][k], scales[part][k] = quantize_tensor(v)
            else:
                out[part][k] = v.half() if v.is_floating_point() else v
    out[INT8_SCALES] = scales
    return out


def dequantize_state(state: dict) -> dict:
    """Float tensors back from :func:`quantize_state` (a state without int8 weights is returned as is)."""
    scales = state.get(INT8_SCALES)
    if scales is None:
        return state
    out = {}
    for part, sd in state.items():
        if part == INT8_SCALES:
            continue
        if sd is None:
            out[part] = None
            continue
        out[part] = {}
        for k, v in sd.items():
            s = scales.get(part, {}).get(k)
            out[part][k] = v if s is None else v.float() * s.view((-1,) + (1,) * (v.dim() - 1))
    return out


def _converted_copy(src: Path, dst: Path, convert) -> None:
    """Write ``convert(state)`` of the ``policy.pt`` ``src`` to ``dst`` atomically."""
    from .utils import atomic_path

    state = torch.load(src, map_location="cpu", weights_only=True)
    with atomic_path(dst) as tmp:
        torch.save(convert(state), tmp)


def half_precision_copy(src: Path, dst: Path) -> None:
    """Write the weights of ``src`` (a ``policy.pt``) to ``dst`` with every floating tensor as float16.

    Loading copies them back into the float32 networks (``load_state_dict`` converts), so the
    only change is the rounding of each weight to 11 significant bits.
    """
    _converted_copy(src, dst, lambda state: {
        part: (None if sd is None else {k: v.half() if v.is_floating_point() else v for k, v in sd.items()})
        for part, sd in state.items()})


def int8_copy(src: Path, dst: Path) -> None:
    """Write the weights of ``src`` (a ``policy.pt``) to ``dst`` with the weight matrices and kernels in
    int8, one scale per output channel (:func:`quantize_state`), and the
    rest in float16: about a quarter of the float32 size. Loading dequantizes them."""
    _converted_copy(src, dst, quantize_state)


STORAGE = {"float32": "float32, as trained", "float16": "float16 (trained in float32)",
           "int8": "int8 per output channel, float16 biases (trained in float32)"}
"""How ``add`` can store the weights, and the manifest's description of each."""
