"""AP-GeM (Revaud et al., ICCV 2019): ResNet-101 -> GeM -> L2 -> learnt whitening FC -> L2,
loaded from a state-dict file of its weights (the trunk is :class:`ResNetTrunk`, the one ResNet
the backbones use too)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn

from mrnetvlad.baselines.base import build_config
from mrnetvlad.baselines.gem import GeMConfig, GeMMethod
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones.resnet import ResNetTrunk


def _read_state_dict(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise MRNetVLADError(f"{path}: AP-GeM weights file not found")
    try:
        obj: Any = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file is the user's to fix
        raise MRNetVLADError(
            f"{path}: not a readable PyTorch state dict ({type(exc).__name__}: {exc})"
        ) from None
    if isinstance(obj, dict):
        for key in ("state_dict", "model_state_dict", "net", "model"):
            if isinstance(obj.get(key), dict):
                obj = obj[key]
                break
    if not isinstance(obj, dict) or not obj or not all(
        isinstance(k, str) and isinstance(v, torch.Tensor) for k, v in obj.items()
    ):
        raise MRNetVLADError(
            f"{path}: expected a state dict (parameter name -> tensor), or a checkpoint with one "
            "under 'state_dict'"
        )
    prefix = "module."
    return {(k[len(prefix):] if k.startswith(prefix) else k): v for k, v in obj.items()}


def load_apgem(
    path: str | Path, conf: GeMConfig | dict | None = None
) -> GeMMethod:
    """The AP-GeM network (ResNet-101 -> GeM -> L2 -> whitening FC -> L2) from a state dict file.

    The file must hold a ResNet-101 trunk under torchvision's parameter names (an optional
    ``module.`` prefix is removed; a checkpoint dict with the weights under ``state_dict`` is
    accepted). A learnt whitening ``fc.weight`` / ``fc.bias`` and a GeM exponent (a scalar whose
    name ends in ``.p``) are used when present. Anything that does not fit raises
    :class:`MRNetVLADError` naming the file and the first offending parameter.
    """
    path = Path(path)
    state = _read_state_dict(path)
    with torch.device("meta"):  # shapes only; the real trunk is built once the file fits
        expected = ResNetTrunk().state_dict()
    for k, v in expected.items():
        if k in state and tuple(state[k].shape) != tuple(v.shape):
            raise MRNetVLADError(
                f"{path}: parameter {k!r} has shape {tuple(state[k].shape)}, expected {tuple(v.shape)}"
            )
    missing = [k for k in expected if k not in state and not k.endswith("num_batches_tracked")]
    if missing:
        raise MRNetVLADError(
            f"{path}: not a ResNet-101 AP-GeM state dict: {len(missing)} trunk parameters are "
            f"missing, the first is {missing[0]!r}"
        )
    trunk = ResNetTrunk()
    trunk.load_state_dict({k: state[k] for k in expected if k in state}, strict=False)

    c: GeMConfig = build_config(GeMConfig, conf, "gem")
    p_keys = [k for k, v in state.items() if k.split(".")[-1] == "p" and v.numel() == 1]
    overrides: dict[str, Any] = {"feature_dim": trunk.out_dim}
    if p_keys:
        overrides["p"] = float(state[p_keys[0]].reshape(()))
    whitening = None
    if "fc.weight" in state:
        w = state["fc.weight"]
        if w.dim() != 2 or w.shape[1] != trunk.out_dim:
            raise MRNetVLADError(
                f"{path}: parameter 'fc.weight' has shape {tuple(w.shape)}, expected (D, {trunk.out_dim})"
            )
        whitening = nn.Linear(trunk.out_dim, w.shape[0], bias="fc.bias" in state)
        whitening.weight.data.copy_(w)
        if "fc.bias" in state:
            whitening.bias.data.copy_(state["fc.bias"].reshape(-1))
    conf_dict = {**{k: getattr(c, k) for k in GeMConfig.__dataclass_fields__}, **overrides}
    method = GeMMethod(trunk, conf_dict, whitening=whitening)
    method.note = f"AP-GeM (ResNet-101 + GeM p={overrides.get('p', c.p):.3g}" + (
        f" + whitening to {whitening.out_features}" if whitening is not None else ""
    ) + f") loaded from {path}"
    method.fit_info = {"weights": str(path), "whitening": whitening is not None}
    return method
