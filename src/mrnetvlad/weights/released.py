"""Convert released checkpoints of other implementations into mrnetvlad checkpoints.

Layouts read (all are ``{"state_dict": {...}, ...}`` pickles, or a bare state dict):

* the paper's MultiRes-NetVLAD release: ``checkpoint.pth.tar`` with ``encoder.N.*`` (torchvision
  VGG-16 ``features`` indices 0..28), ``pool.centroids`` (K, D), ``pool.conv.weight`` (K, D, 1, 1)
  [``pool.conv.bias``]; PCA in ``checkpoint_WPCA_4096.pth.tar`` as ``WPCA.0.weight``
  (out, K*D, 1, 1) and ``WPCA.0.bias`` — a 1x1 conv on the (B, K*D, 1, 1) VLAD, reshaped here to
  the ``nn.Linear`` of :class:`~mrnetvlad.models.whitening.PCAWhitening`; the pyramid from
  ``flags.json``'s ``density_L`` (L -> scales 1..L; a list is taken as the factors);
* the NetVLAD reference (Nanne/pytorch-NetVlad) and Patch-NetVLAD: the same names, possibly
  with ``module.`` inserted by DataParallel (stripped anywhere in a key), WPCA possibly in the
  same file. K is inferred from ``pool.centroids``.

Safety: the files are pickles carrying optimiser state and flags. They are loaded with
``torch.load(weights_only=True)``; only with ``trust=True`` (``--trust-checkpoint``) does a file
that needs more fall back to ``weights_only=False``, which can run code from the file: use it
only for files from a source you trust.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import load_torch_file
from mrnetvlad.models.checkpoint import FORMAT as CHECKPOINT_FORMAT
from mrnetvlad.models.checkpoint import check_replaceable, save_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.whitening import PCAWhitening

log = logging.getLogger(__name__)


def load_foreign(path: str | Path, trust: bool = False) -> dict:
    """The state dict (``module.`` stripped) of a released checkpoint file."""
    path = Path(path)
    if not path.is_file():
        raise MRNetVLADError(f"checkpoint {path} does not exist")
    if trust:
        try:
            data = load_torch_file(path, "checkpoint")
        except MRNetVLADError:
            log.warning("checkpoint %s: loading with weights_only=False (--trust-checkpoint)", path)
            try:
                data = torch.load(str(path), map_location="cpu", weights_only=False)
            except Exception as err2:
                raise MRNetVLADError(f"checkpoint {path}: cannot be loaded ({type(err2).__name__})") from None
    else:
        data = load_torch_file(path, "checkpoint", hint="if you trust its source, pass --trust-checkpoint "
                               "(unpickling can run code from the file)")
    if isinstance(data, dict) and data.get("format") == CHECKPOINT_FORMAT:  # was "missing weight 'features.0...'"
        raise MRNetVLADError(f"checkpoint {path}: is a mrnetvlad checkpoint already (nothing to convert); use it "
                             "as --checkpoint")
    state = data.get("state_dict", data) if isinstance(data, dict) else None
    if not isinstance(state, dict) or not all(isinstance(k, str) for k in state):
        raise MRNetVLADError(f"checkpoint {path}: holds no state dict")
    out = {}
    for k, v in state.items():
        if torch.is_tensor(v):
            out[".".join(p for p in k.split(".") if p != "module")] = v
    return out


def scales_from_flags(flags: str | Path | dict | None) -> str | None:
    """The pyramid of a release's ``flags.json`` (``density_L``), or None when absent."""
    if flags is None:
        return None
    if not isinstance(flags, dict):
        try:
            flags = json.loads(Path(flags).read_text())
        except (OSError, ValueError) as err:
            raise MRNetVLADError(f"flags {flags}: cannot read JSON ({type(err).__name__})") from None
    if not isinstance(flags, dict):  # a JSON list was an AttributeError
        raise MRNetVLADError(f"flags: expected a JSON object (the release's flags.json), got {type(flags).__name__}")
    value = flags.get("density_L")
    if value is None:
        return None

    def level(v: object) -> int:  # 2.7 became 1-2 and true 1-1
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise MRNetVLADError(f"flags: density_L {value!r}: expected an integer L >= 1 or a list of them")
        return v

    if isinstance(value, (list, tuple)):
        return ",".join(str(level(v)) for v in value)
    if isinstance(value, str) and not value.strip().isdecimal():
        return value
    return f"1-{level(int(value) if isinstance(value, str) else value)}"


def convert_state(state: dict, wpca: dict | None = None, scales: str | None = None, source: str = "checkpoint",
                  resize: list[int] | None = None) -> MRNetVLAD:
    """A :class:`MRNetVLAD` holding a foreign state dict (and its WPCA) exactly."""
    if "pool.centroids" not in state or "pool.conv.weight" not in state:
        raise MRNetVLADError(f"{source}: no pool.centroids / pool.conv.weight: not a NetVLAD checkpoint")
    k, d = state["pool.centroids"].shape
    bias = "pool.conv.bias" in state
    conf = ModelConfig(num_clusters=int(k), encoder_dim=int(d), scales=scales or "1", resize=resize, trainable="none",
                       vlad_bias=bias, weights=f"converted:{source}")
    model = MRNetVLAD(conf)
    features = {f"features.{key[len('encoder.'):]}": v for key, v in state.items() if key.startswith("encoder.")}
    model.encoder.load_features_state_dict(features, source)
    with torch.no_grad():
        model.pool.centroids.copy_(state["pool.centroids"].float())
        w = state["pool.conv.weight"].float()
        model.pool.conv.weight.copy_(w.reshape(model.pool.conv.weight.shape))
        if bias:
            model.pool.conv.bias.copy_(state["pool.conv.bias"].float())
        model.pool.initialised.fill_(True)
    pca = {**{k2: v for k2, v in state.items() if k2.startswith("WPCA.")}, **(wpca or {})}
    if pca:
        if "WPCA.0.weight" not in pca or "WPCA.0.bias" not in pca:
            raise MRNetVLADError(f"{source}: WPCA needs WPCA.0.weight and WPCA.0.bias")
        weight = pca["WPCA.0.weight"].float()
        weight = weight.reshape(weight.shape[0], -1)
        if weight.shape[1] != k * d:
            raise MRNetVLADError(f"{source}: WPCA expects {weight.shape[1]} inputs, the VLAD has {k * d}")
        layer = PCAWhitening(int(k * d), int(weight.shape[0]))
        with torch.no_grad():
            layer.proj.weight.copy_(weight)
            layer.proj.bias.copy_(pca["WPCA.0.bias"].float().reshape(-1))
        # The release applies its PCA to the BR+MLR descriptor as to BR: attach to both.
        for v in ("BR", "BR+MLR"):
            model.set_whitening(v, layer if v == "BR" else _copy_layer(layer))
    return model


def _copy_layer(layer: PCAWhitening) -> PCAWhitening:
    new = PCAWhitening(layer.in_dim, layer.out_dim)
    new.load_state_dict(layer.state_dict())
    return new


def convert(src: str | Path, out: str | Path, wpca: str | Path | None = None, flags: str | Path | None = None,
            trust: bool = False, scales: str | None = None, resize: list[int] | None = None) -> MRNetVLAD:
    """Convert ``src`` (+ optional WPCA file and flags.json) into the mrnetvlad checkpoint ``out``."""
    state = load_foreign(src, trust)
    pca = load_foreign(wpca, trust) if wpca is not None else None
    model = convert_state(state, pca, scales or scales_from_flags(flags), str(src), resize)
    check_replaceable(out, model, "--out")
    save_checkpoint(model, out, meta={"converted_from": os.path.abspath(src), "wpca": os.path.abspath(wpca) if wpca else ""})
    return model
