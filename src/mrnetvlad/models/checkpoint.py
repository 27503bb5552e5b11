"""mrnetvlad checkpoints: config + state dict, loadable with ``torch.load(weights_only=True)``.

Layout (a plain dict of tensors, strings and numbers)::

    {"format": "mrnetvlad-checkpoint", "version": 1,
     "config": ModelConfig as dict, "state_dict": model.state_dict(),
     "whitening": {variant_key: [in_dim, out_dim]}, "meta": {...}, ...training extras}
"""

from __future__ import annotations

from pathlib import Path

import torch

from mrnetvlad.config import ModelConfig, from_dict, to_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, load_torch_file
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.preprocessing import PreprocessingConfig
from mrnetvlad.models.whitening import PCAWhitening

FORMAT = "mrnetvlad-checkpoint"
VERSION = 1


def checkpoint_dict(model: MRNetVLAD, **extra) -> dict:
    """The checkpoint content of ``model`` plus ``extra`` entries (epoch, optimiser, ...)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": to_dict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "whitening": model.whitening_shapes(),
        **extra,
    }


def save_checkpoint(model: MRNetVLAD, path: str | Path, **extra) -> Path:
    """Write a checkpoint atomically (a crash never leaves a half-written file in its place)."""
    data = checkpoint_dict(model, **extra)
    with atomic_path(path, ".pth.tmp") as tmp:
        torch.save(data, tmp)
    return Path(path)


def read_checkpoint(path: str | Path) -> dict:
    """Load a mrnetvlad checkpoint file with ``weights_only=True``; clear errors otherwise."""
    path = Path(path)
    if not path.is_file():
        raise MRNetVLADError(f"checkpoint {path} does not exist")
    data = load_torch_file(path, "checkpoint")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MRNetVLADError(
            f"checkpoint {path}: not a mrnetvlad checkpoint (no format '{FORMAT}'); convert other "
            "projects' checkpoints with `mrnetvlad convert`"
        )
    return data


def encoder_state_from_checkpoint(data: dict, source: str | Path) -> tuple[dict, PreprocessingConfig]:
    """The encoder's ``features.N.*`` tensors and preprocessing of a checkpoint dict."""
    state = data.get("state_dict", {})
    enc = {k[len("encoder."):]: v for k, v in state.items() if k.startswith("encoder.")}
    if not enc:
        raise MRNetVLADError(f"checkpoint {source}: holds no encoder weights")
    conf = from_dict(ModelConfig, data.get("config"), prefix="config.")
    return enc, conf.preprocessing


def model_from_checkpoint_dict(data: dict, source: str | Path, overrides: ModelConfig | dict | None = None) -> MRNetVLAD:
    """Rebuild a model from checkpoint content; ``overrides`` may change run-time settings only."""
    conf = from_dict(ModelConfig, data.get("config"), prefix="config.")
    if overrides is not None:
        over = to_dict(overrides) if isinstance(overrides, ModelConfig) else dict(overrides)
        for fixed in ("num_clusters", "encoder_dim", "vlad_bias"):
            if fixed in over and over[fixed] != getattr(conf, fixed):
                raise MRNetVLADError(
                    f"checkpoint {source}: has {fixed}={getattr(conf, fixed)}, but {over[fixed]} was asked"
                )
        asked = over.get("scale_clusters")
        if asked is not None and list(asked) != list(conf.scale_clusters or []):
            have = "a shared vocabulary" if conf.scale_clusters is None else f"scale_clusters={conf.scale_clusters}"
            raise MRNetVLADError(f"checkpoint {source}: has {have}, but scale_clusters={list(asked)} was asked")
        if conf.scale_clusters is not None and "scales" in over:
            from mrnetvlad.models.pyramid import parse_scales

            if parse_scales(over["scales"]) != parse_scales(conf.scales):
                raise MRNetVLADError(
                    f"checkpoint {source}: its scale-specific vocabulary is tied to scales {conf.scales!r}, "
                    f"but scales {over['scales']!r} were asked"
                )
        for key in ("scales", "resize", "skip_small_levels", "trainable"):
            if key in over:
                setattr(conf, key, over[key])
    model = MRNetVLAD(conf)
    for key, (in_dim, out_dim) in (data.get("whitening") or {}).items():
        model.whitening[key] = PCAWhitening(int(in_dim), int(out_dim))
    state = data.get("state_dict")
    if not isinstance(state, dict):
        raise MRNetVLADError(f"checkpoint {source}: has no state_dict")
    for k, v in state.items():
        if torch.is_tensor(v) and v.is_floating_point() and not torch.isfinite(v).all():
            raise MRNetVLADError(f"checkpoint {source}: '{k}' contains NaN or inf")
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatch: K or D differ from the config
        first = str(err).split("size mismatch for ")[-1].splitlines()[0].strip()
        raise MRNetVLADError(f"checkpoint {source}: tensors do not fit its config ({first})") from None
    if missing or unexpected:
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise MRNetVLADError(f"checkpoint {source}: does not fit the model ({what})")
    return model


def load_checkpoint(path: str | Path, overrides: ModelConfig | dict | None = None) -> MRNetVLAD:
    """Load a model from a mrnetvlad checkpoint file."""
    return model_from_checkpoint_dict(read_checkpoint(path), path, overrides)
