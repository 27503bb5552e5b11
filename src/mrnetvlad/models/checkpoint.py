"""mrnetvlad checkpoints: config + state dict, loadable with ``torch.load(weights_only=True)``.

Writing and reading the file format; building a model from one is
:func:`mrnetvlad.factory.load_checkpoint`.

Layout (a plain dict of tensors, strings and numbers)::

    {"format": "mrnetvlad-checkpoint", "version": 1,
     "config": ModelConfig as dict, "state_dict": model.state_dict(),
     "whitening": {variant_key: [in_dim, out_dim]}, "fingerprint": model_fingerprint(model),
     "meta": {...}, ...training extras}

``fingerprint`` is the variant-free model identity (:mod:`mrnetvlad.models.fingerprint`) of
the saved state; checkpoints written before it existed lack it.
"""

from __future__ import annotations

from pathlib import Path

import torch

from mrnetvlad.config import from_dict, to_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, load_torch_file
from mrnetvlad.models.backbones import backbone_class
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.preprocessing import PreprocessingConfig

FORMAT = "mrnetvlad-checkpoint"
VERSION = 1


def checkpoint_dict(model: MRNetVLAD, **extra: object) -> dict:
    """The checkpoint content of ``model`` plus ``extra`` entries (epoch, optimiser, ...)."""
    return {
        "format": FORMAT,
        "version": VERSION,
        "config": to_dict(model.config),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "whitening": model.whitening_shapes(),
        **extra,
        # last: the extras of a checkpoint rewritten with a new PCA (fit-pca, train) carried its old one
        "fingerprint": model_fingerprint(model),
    }


def check_replaceable(path: str | Path, model: MRNetVLAD, what: str) -> None:
    """Refuse to write ``model`` over a file at ``path`` that holds another model (``convert`` and
    ``fit-pca --out`` replaced a trained checkpoint, its optimiser and state, without a word); one
    holding this very model (a re-run) may be written again."""
    path = Path(path)
    if not path.exists():
        return
    try:
        held = read_checkpoint(path).get("fingerprint")
    except MRNetVLADError:
        held = None
    if held != model_fingerprint(model):
        what_is = f"another model (fingerprint {held})" if held else "something that is not a checkpoint of this model"
        raise MRNetVLADError(f"{what} {path}: holds {what_is}; give another {what} or delete it first")


_PLAIN = (str, int, float, bool, type(None))
_TORCH = (torch.Tensor, torch.Size, torch.dtype, torch.device)


def check_loadable(obj: object, where: str, path: str | Path) -> None:
    """Refuse content ``torch.load(weights_only=True)`` will not read back (a numpy array or
    scalar, a ``Path``): the file was written, replacing a good one, and then refused on load."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            if type(k) not in _PLAIN:
                raise MRNetVLADError(f"checkpoint {path}: key {k!r} of {where} is a {type(k).__name__}; give a string")
            check_loadable(v, f"{where}.{k}", path)
    elif isinstance(obj, (list, tuple)) and type(obj) in (list, tuple):
        for i, v in enumerate(obj):
            check_loadable(v, f"{where}[{i}]", path)
    elif type(obj) not in _PLAIN and not isinstance(obj, _TORCH):
        raise MRNetVLADError(f"checkpoint {path}: {where} is a {type(obj).__name__}, which a safe load refuses; "
                             "give plain numbers, strings, lists, dicts or tensors")


def save_checkpoint(model: MRNetVLAD, path: str | Path, **extra: object) -> Path:
    """Write a checkpoint atomically (a crash never leaves a half-written file in its place; one
    written again keeps its file mode), refusing first what its safe loader would not read
    (:func:`check_loadable`)."""
    data = checkpoint_dict(model, **extra)
    for key, value in data.items():
        if key != "state_dict":
            check_loadable(value, key, path)
    with atomic_path(path, ".pth.tmp") as tmp:
        torch.save(data, tmp)
    return Path(path)


def read_checkpoint(path: str | Path) -> dict:
    """Load a mrnetvlad checkpoint file with ``weights_only=True``; clear errors otherwise."""
    path = Path(path)
    if path.is_dir():
        raise MRNetVLADError(f"checkpoint {path}: is a folder, expected a checkpoint file (.pth)")
    if not path.is_file():
        raise MRNetVLADError(f"checkpoint {path} does not exist")
    data = load_torch_file(path, "checkpoint")
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise MRNetVLADError(
            f"checkpoint {path}: not a mrnetvlad checkpoint (no format '{FORMAT}'); convert other "
            "projects' checkpoints with `mrnetvlad convert`"
        )
    return data


def encoder_state_from_checkpoint(data: dict, source: str | Path) -> tuple[dict, PreprocessingConfig, str]:
    """The encoder's tensors (named as torchvision names them), preprocessing and backbone name
    of a checkpoint dict."""
    state = data.get("state_dict", {})
    conf = from_dict(ModelConfig, data.get("config"), prefix="config.")
    backbone = backbone_class(conf.backbone)
    own = "encoder.features."
    enc = {backbone.source_key(k[len(own):]): v for k, v in state.items() if k.startswith(own)}
    if not enc:
        raise MRNetVLADError(f"checkpoint {source}: holds no encoder weights")
    return enc, conf.preprocessing, conf.backbone
