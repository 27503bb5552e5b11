"""Building a model: from encoder weights (vocabulary still to fit) or from a checkpoint.

The one place that knows both the model (``models``) and where weights come from
(``weights``); everything above asks it for a model.
"""

from __future__ import annotations

import copy
import logging
from pathlib import Path

import torch

from mrnetvlad.config import format_resize, from_dict, to_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.file_cache import file_identity
from mrnetvlad.models.checkpoint import read_checkpoint
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.fingerprint import note_file_source
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.preprocessing import PreprocessingConfig
from mrnetvlad.models.pyramid import parse_scales
from mrnetvlad.models.whitening import PCAWhitening
from mrnetvlad.weights.resolve import resolve_weights

log = logging.getLogger(__name__)

# What a checkpoint fixes (a different value asked is an error) and what a run may change.
FIXED_BY_CHECKPOINT = ("num_clusters", "encoder_dim", "vlad_bias", "backbone")
RUNTIME_SETTINGS = ("scales", "resize", "skip_small_levels", "trainable")
# Where encoder weights came from: a checkpoint holds its encoder, so these mean nothing beside one
# (a dict copied from another model's config holds them).
WEIGHT_RECORDS = ("weights", "weights_resolved")


def _check_overrides(conf: ModelConfig, over: dict, source: str | Path, asked: bool = True) -> None:
    """Refuse what a checkpoint fixes, asked otherwise. ``asked``: ``over`` holds only the fields
    a caller set (a dict; a whole ``ModelConfig`` holds every default too): another field, e.g.
    ``spc_regions``, was dropped without a word."""
    if asked:
        held = to_dict(conf)
        for key, value in over.items():
            if key not in held:
                raise MRNetVLADError(f"config.{key}: unknown field, expected one of {sorted(held)}")
            if key not in (*RUNTIME_SETTINGS, *FIXED_BY_CHECKPOINT, *WEIGHT_RECORDS, "scale_clusters") \
                    and value is not None and value != held[key]:
                raise MRNetVLADError(f"checkpoint {source}: holds {key}={held[key]!r}, but {value!r} was asked (a "
                                     f"checkpoint fixes it; only {', '.join(RUNTIME_SETTINGS)} can be changed)")
    for fixed in FIXED_BY_CHECKPOINT:
        if over.get(fixed) is not None and over[fixed] != getattr(conf, fixed):
            why = "" if asked else " (a new model's setting; give the file as --checkpoint to use it whole)"
            raise MRNetVLADError(f"checkpoint {source}: has {fixed}={getattr(conf, fixed)}, but {over[fixed]} was "
                                 f"asked{why}")
    asked = over.get("scale_clusters")
    if asked is not None and list(asked) != list(conf.scale_clusters or []):
        have = "a shared vocabulary" if conf.scale_clusters is None else f"scale_clusters={conf.scale_clusters}"
        raise MRNetVLADError(f"checkpoint {source}: has {have}, but scale_clusters={list(asked)} was asked")
    if conf.scale_clusters is not None and "scales" in over and parse_scales(over["scales"]) != parse_scales(conf.scales):
        raise MRNetVLADError(
            f"checkpoint {source}: its scale-specific vocabulary is tied to scales {conf.scales!r}, "
            f"but scales {over['scales']!r} were asked"
        )


def _has_non_finite(t: torch.Tensor) -> bool:
    # A finite sum proves every value finite (one cheap pass, no boolean copy); a non-finite one
    # may be an overflow of huge finite values, which the exact test then tells apart.
    return not bool(torch.isfinite(t.sum())) and not bool(torch.isfinite(t).all())


def _size(resize) -> str:
    return format_resize(resize) or "native size"


def model_from_checkpoint_dict(data: dict, source: str | Path, overrides: ModelConfig | dict | None = None,
                               own_tensors: bool = False) -> MRNetVLAD:
    """Rebuild a model from checkpoint content; ``overrides`` may change run-time settings only.

    The model's parameters become the checkpoint's tensors (``own_tensors``: ``data`` is the
    caller's to give away, as a freshly read file is) or copies of them; nothing is randomly
    initialised first (measured: VGG-16's random init and copy were 0.09 s of a 0.13 s load).
    """
    conf = from_dict(ModelConfig, data.get("config"), prefix="config.")
    if overrides is not None:
        over = to_dict(overrides) if isinstance(overrides, ModelConfig) else dict(overrides)
        _check_overrides(conf, over, source, asked=not isinstance(overrides, ModelConfig))
        if "resize" in over and conf.resize and over["resize"] != conf.resize:  # allowed (a test-time setting), said
            log.info("checkpoint %s: made at %s; describing at %s (--resize; give --resize %s to describe at its "
                     "size)", source, _size(conf.resize), _size(over["resize"]), _size(conf.resize))
        for key in RUNTIME_SETTINGS:
            if key in over and (over[key] is not None or key == "resize"):
                setattr(conf, key, over[key])
    model = MRNetVLAD(conf, empty=True)
    with torch.device("meta"):
        for key, (in_dim, out_dim) in (data.get("whitening") or {}).items():
            model.whitening[key] = PCAWhitening(int(in_dim), int(out_dim))
    state = data.get("state_dict")
    if not isinstance(state, dict):
        raise MRNetVLADError(f"checkpoint {source}: has no state_dict")
    expected = model.state_dict()
    tensors = {}
    for k, v in state.items():
        if torch.is_tensor(v) and v.is_floating_point() and _has_non_finite(v):
            raise MRNetVLADError(f"checkpoint {source}: '{k}' contains NaN or inf")
        want = expected.get(k)
        if torch.is_tensor(v) and want is not None:
            v = v.to(want.dtype, copy=not own_tensors and v.dtype == want.dtype)
        tensors[k] = v
    try:
        missing, unexpected = model.load_state_dict(tensors, strict=False, assign=True)
    except RuntimeError as err:  # shape mismatch: K or D differ from the config
        first = str(err).split("size mismatch for ")[-1].splitlines()[0].strip()
        raise MRNetVLADError(f"checkpoint {source}: tensors do not fit its config ({first})") from None
    if missing or unexpected:
        what = f"missing {missing[:3]}" if missing else f"unexpected {unexpected[:3]}"
        raise MRNetVLADError(f"checkpoint {source}: does not fit the model ({what})")
    left = [n for n, t in [*model.named_parameters(), *model.named_buffers()] if t.is_meta]
    if left:  # a non-persistent buffer of a backbone: not in any checkpoint
        raise MRNetVLADError(f"checkpoint {source}: the model's {left[:3]} are not filled by a checkpoint")
    model.encoder.finish()  # channels-last kernels (a no-op for the checkpoints mrnetvlad writes)
    return model


def load_checkpoint(path: str | Path, overrides: ModelConfig | dict | None = None) -> MRNetVLAD:
    """Load a model from a mrnetvlad checkpoint file."""
    before = file_identity(path)
    model = model_from_checkpoint_dict(read_checkpoint(path), path, overrides, own_tensors=True)
    if before is not None and file_identity(path) == before:  # the file did not change while read
        note_file_source(model, path, before)
    return model


def load_model(
    weights: str | Path | None = "auto",
    checkpoint: str | Path | None = None,
    config: ModelConfig | dict | None = None,
    fold_preprocessing: bool = False,
    device: str | torch.device = "cpu",
) -> MRNetVLAD:
    """Build a model from a mrnetvlad checkpoint, or from encoder weights (vocabulary to fit).

    Args:
        weights: encoder weights (see :func:`mrnetvlad.weights.resolve.resolve_weights`):
            a file, ``"auto"`` (search order) or ``"random"``.
        checkpoint: a mrnetvlad checkpoint (config, encoder, vocabulary, PCA); wins over weights.
        config: model settings, ``backbone`` among them (for a checkpoint only the run-time
            ones: scales, resize, skip_small_levels, trainable).
        fold_preprocessing: fold Caffe-style preprocessing of Keras weights into conv1_1.
        device: torch device.

    The model comes back in eval mode (a ResNet-50's batch-norm statistics moved with every
    ``model(x)`` in training mode); training switches it to train mode itself.
    """
    device = check_device(device)
    if checkpoint is not None:
        return load_checkpoint(checkpoint, overrides=config).to(device).eval()
    conf = from_dict(ModelConfig, config) if not isinstance(config, ModelConfig) else copy.deepcopy(config)
    resolved = resolve_weights(weights, fold=fold_preprocessing, backbone=conf.backbone)
    if resolved.checkpoint is not None:
        return model_from_checkpoint_dict(resolved.checkpoint, resolved.path, overrides=config).to(device).eval()
    asked = conf.preprocessing if (config.get("preprocessing") is not None if isinstance(config, dict)
                                   else conf.preprocessing != PreprocessingConfig()) else None
    if asked is not None and asked != resolved.preprocessing:  # replaced without a word before
        raise MRNetVLADError(f"config.preprocessing: the weights {resolved.label()} are read with "
                             f"{resolved.preprocessing.to_dict()}, but {asked.to_dict()} was asked (it belongs to the weights)")
    conf.preprocessing = resolved.preprocessing
    conf.weights = "random" if resolved.path is None else (str(weights) if weights not in (None, "") else "auto")
    conf.weights_resolved = resolved.label()
    model = MRNetVLAD(conf)
    if resolved.state_dict is not None:
        model.encoder.load_features_state_dict(resolved.state_dict, str(resolved.path))
    log.info("encoder weights: %s", resolved.label())
    return model.to(device).eval()


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a torch device this machine has, else one line (torch raised an
    AssertionError for ``cuda`` without CUDA and a RuntimeError for ``gpu0``)."""
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise MRNetVLADError(f"device: unknown {device!r}, expected e.g. 'cpu' or 'cuda:0'") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise MRNetVLADError(f"device: {device!r} asked, but this machine has no CUDA device (use 'cpu')")
    if dev.type == "cuda" and dev.index is not None and dev.index >= torch.cuda.device_count():
        raise MRNetVLADError(f"device: {device!r} asked, but this machine has {torch.cuda.device_count()} CUDA device(s)")
    return dev
