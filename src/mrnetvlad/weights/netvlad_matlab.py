"""The original NetVLAD models (Arandjelovic et al., MATLAB/MatConvNet) as mrnetvlad checkpoints.

These are the trained VGG-16 NetVLAD models that hloc uses by default (``VGG16-NetVLAD-Pitts30K``,
``VGG16-NetVLAD-TokyoTM``), exported as plain MATLAB structs (``*_struct.mat``, MatConvNet layer
objects turned into structs so that ``scipy.io.loadmat(struct_as_record=False,
squeeze_me=True)`` reads them). Layout read here (names as in the files, shapes after squeezing):

* ``net.layers``: a cell of layer structs with ``name``, ``type`` and ``weights``. The 13 layers
  of type ``conv`` other than ``WPCA`` are conv1_1 ... conv5_3, in order: ``weights{1}`` is
  ``(kh, kw, in, out)`` (MatConvNet's HWIO; torch wants ``(out, in, kh, kw)``: permute 3, 2, 0,
  1), ``weights{2}`` the ``(out,)`` bias. ReLU and pool layers carry no weights (the MATLAB
  order conv -> pool -> relu equals torchvision's conv -> relu -> pool: ReLU and max-pool
  commute).
* the VLAD layer ``vlad:core``: ``weights{1}`` the ``(D, K)`` soft-assignment (a 1x1 conv, no
  bias), ``weights{2}`` the ``(D, K)`` centres stored *negated* (MATLAB adds them).
* ``WPCA`` (type ``conv``): ``weights{1}`` ``(D*K, out)``, ``weights{2}`` ``(out,)``; its input
  is the VLAD flattened D-major (index ``d*K + k``, as hloc and the TensorFlow port flatten
  their (D, K) VLAD); ours is K-major (``k*D + d``), so the columns are permuted here.
* ``net.meta.normalization.averageImage``: the RGB mean subtracted from 0..255 input (its first
  pixel, as hloc and the TensorFlow port take it); no division.

The forward is then exactly ours with L=1: per-position L2 normalisation, soft-assignment,
residuals, intra-normalisation, L2, PCA-whitening, L2. The whitening (4096-D in the released
files) is attached to ``BR`` and ``BR+MLR``; ``BR+SPC`` (21 regions, 688128-D) has none.

Names: ``netvlad-pitts30k`` and ``netvlad-tokyotm`` are found where hloc keeps them,
``$TORCH_HOME/hub/netvlad/VGG16-NetVLAD-<Pitts30K|TokyoTM>.mat``, and downloaded there from
hloc's URLs where the internet is reachable (never with ``MRNETVLAD_OFFLINE=1``).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.backbones.vgg16 import CONV_INDICES, CONV_NAMES
from mrnetvlad.models.checkpoint import checkpoint_dict
from mrnetvlad.models.config import ModelConfig
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.preprocessing import PreprocessingConfig
from mrnetvlad.models.whitening import PCAWhitening

log = logging.getLogger(__name__)

#: ``--weights`` name -> (hloc's model name, hloc's download URL).
NETVLAD_MODELS: dict[str, tuple[str, str]] = {
    "netvlad-pitts30k": ("VGG16-NetVLAD-Pitts30K", "https://cvg-data.inf.ethz.ch/hloc/netvlad/Pitts30K_struct.mat"),
    "netvlad-tokyotm": ("VGG16-NetVLAD-TokyoTM", "https://cvg-data.inf.ethz.ch/hloc/netvlad/TokyoTM_struct.mat"),
}
VLAD_LAYER = "vlad:core"
WPCA_LAYER = "WPCA"


def is_netvlad_name(spec: str | Path | None) -> bool:
    """Whether ``spec`` names one of :data:`NETVLAD_MODELS` (case-insensitive)."""
    return spec is not None and str(spec).lower() in NETVLAD_MODELS


def is_matlab_file(path: Path) -> bool:
    """A MATLAB ``.mat`` file, by suffix or by its ``MATLAB`` text header."""
    if path.suffix.lower() == ".mat":
        return True
    try:
        with open(path, "rb") as fh:
            return fh.read(6) == b"MATLAB"
    except OSError:
        return False


def named_model_path(name: str) -> Path:
    """Where the named model's file is kept (hloc's place, so a file hloc fetched is reused)."""
    model_name, _ = NETVLAD_MODELS[name.lower()]
    return Path(torch.hub.get_dir()) / "netvlad" / f"{model_name}.mat"


def fetch_named_model(name: str) -> Path:
    """The named model's file: in the torch hub cache, else downloaded there from hloc's URL.

    Raises:
        MRNetVLADError: not there and not downloadable (offline), naming the path and the URL.
    """
    path = named_model_path(name)
    if path.is_file():
        return path
    _, url = NETVLAD_MODELS[name.lower()]
    why = "MRNETVLAD_OFFLINE is set"
    if os.environ.get("MRNETVLAD_OFFLINE", "") in ("", "0"):
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            log.info("weights %s: downloading %s to %s", name, url, path)
            torch.hub.download_url_to_file(url, str(path), progress=True)  # temporary file, then rename
            return path
        except Exception as err:  # offline, proxy, disk: say where the file must go instead
            why = f"download failed: {type(err).__name__}"
    raise MRNetVLADError(
        f"weights {name}: expected the NetVLAD MATLAB model at {path} ({why}); download {url} to that path, "
        "or pass --weights FILE_struct.mat"
    )


# -- reading the struct -------------------------------------------------------------------------
def _field(obj, name: str, source: str):
    if not hasattr(obj, name):
        raise MRNetVLADError(f"{source}: expected a field '{name}' in the MATLAB struct (a NetVLAD *_struct.mat)")
    return getattr(obj, name)


def _weights(layer, count: int, source: str) -> list[np.ndarray]:
    w = _field(layer, "weights", source)
    items = list(w) if isinstance(w, np.ndarray) and w.dtype == object else [w]
    if len(items) < count:
        raise MRNetVLADError(f"{source}: layer '{layer.name}' has {len(items)} weight arrays, expected {count}")
    out = [np.asarray(a, dtype=np.float32) for a in items[:count]]
    for a in out:
        if not np.isfinite(a).all():
            raise MRNetVLADError(f"{source}: layer '{layer.name}' contains NaN or inf")
    return out


def read_netvlad_struct(path: str | Path) -> dict[str, np.ndarray | list]:
    """The arrays of a NetVLAD ``*_struct.mat``, in our layout (see the module docstring).

    Returns ``{"convs": [(weight (out, in, kh, kw), bias)] * 13, "assignment": (K, D),
    "centroids": (K, D), "wpca": (weight (out, K*D), bias) or None, "mean": (3,)}``.
    """
    import scipy.io

    path = Path(path)
    source = str(path)
    try:
        mat = scipy.io.loadmat(str(path), struct_as_record=False, squeeze_me=True)
    except NotImplementedError:  # v7.3 files are HDF5
        raise MRNetVLADError(f"{source}: a MATLAB v7.3 (HDF5) file; save the struct with -v7") from None
    except Exception as err:
        raise MRNetVLADError(f"{source}: not a readable .mat file ({type(err).__name__})") from None
    if "net" not in mat:
        raise MRNetVLADError(f"{source}: no variable 'net' (expected a NetVLAD *_struct.mat)")
    net = mat["net"]
    layers = list(np.atleast_1d(_field(net, "layers", source)))
    for i, layer in enumerate(layers):
        if not hasattr(layer, "type") or not hasattr(layer, "name"):
            raise MRNetVLADError(f"{source}: layer {i + 1} is not a struct with 'name' and 'type' "
                                 "(MatConvNet objects must be saved as structs)")
    convs = [ly for ly in layers if str(ly.type) == "conv" and str(ly.name) != WPCA_LAYER]
    if len(convs) != len(CONV_NAMES):
        raise MRNetVLADError(f"{source}: has {len(convs)} conv layers before the VLAD, expected VGG-16's {len(CONV_NAMES)}")
    out_convs = []
    for expected, layer in zip(CONV_NAMES, convs):
        if str(layer.name).startswith("conv") and str(layer.name) != expected:
            raise MRNetVLADError(f"{source}: conv layer '{layer.name}' found where {expected} was expected")
        w, b = _weights(layer, 2, source)
        if w.ndim != 4:
            raise MRNetVLADError(f"{source}: layer '{layer.name}' weights have shape {w.shape}, expected (kh, kw, in, out)")
        out_convs.append((np.ascontiguousarray(w.transpose(3, 2, 0, 1)), b.reshape(-1)))
    vlad = [ly for ly in layers if str(ly.name) == VLAD_LAYER]
    if not vlad:
        raise MRNetVLADError(f"{source}: no '{VLAD_LAYER}' layer (expected a NetVLAD model)")
    assign, neg_centres = _weights(vlad[0], 2, source)
    if assign.ndim != 2 or assign.shape != neg_centres.shape:
        raise MRNetVLADError(f"{source}: '{VLAD_LAYER}' weights have shapes {assign.shape} and {neg_centres.shape}, "
                             "expected two (D, K)")
    d, k = assign.shape
    wpca = None
    found = [ly for ly in layers if str(ly.name) == WPCA_LAYER]
    if found:
        w, b = _weights(found[0], 2, source)
        if w.size % (d * k) or w.shape[-1] * d * k != w.size:  # (1, 1, D*K, out) squeezed: (D*K, out)
            raise MRNetVLADError(f"{source}: '{WPCA_LAYER}' weights have shape {w.shape}, expected ({d * k}, out)")
        w = w.reshape(d * k, -1)
        out_dim = w.shape[1]
        # input d*K + k (D-major) -> ours k*D + d: weight[o, k, d] = w[d, k, o]
        weight = np.ascontiguousarray(w.reshape(d, k, out_dim).transpose(2, 1, 0).reshape(out_dim, k * d))
        wpca = (weight, b.reshape(-1))
    norm = _field(_field(net, "meta", source), "normalization", source)
    average = np.asarray(_field(norm, "averageImage", source), dtype=np.float64)
    if average.size < 3 or average.shape[-1] != 3:
        raise MRNetVLADError(f"{source}: averageImage has shape {average.shape}, expected an RGB mean (..., 3)")
    mean = average.reshape(-1, 3)[0]
    return {"convs": out_convs, "assignment": np.ascontiguousarray(assign.T),
            "centroids": np.ascontiguousarray(-neg_centres.T), "wpca": wpca, "mean": mean}


def netvlad_checkpoint(path: str | Path, name: str | None = None) -> dict:
    """A mrnetvlad checkpoint dict (``models.checkpoint`` layout) of a NetVLAD ``*_struct.mat``.

    ``name``: the ``--weights`` name it was asked by (recorded as the config's ``weights``).
    """
    path = Path(path)
    arrays = read_netvlad_struct(path)
    assign = arrays["assignment"]
    k, d = assign.shape
    prep = PreprocessingConfig(channel_order="RGB", scale=255.0, mean=[float(v) for v in arrays["mean"]], std=[1.0, 1.0, 1.0])
    conf = ModelConfig(num_clusters=int(k), vlad_bias=False, preprocessing=prep, weights=name or str(path),
                       weights_resolved=f"netvlad-matlab: {path}")
    model = MRNetVLAD(conf)
    if model.encoder.out_dim != d:
        raise MRNetVLADError(f"{path}: the VLAD layer has D={d}, VGG-16 conv5_3 gives {model.encoder.out_dim}")
    state = {}
    for layer_name, (w, b) in zip(CONV_NAMES, arrays["convs"]):
        idx = CONV_INDICES[layer_name]
        state[f"features.{idx}.weight"], state[f"features.{idx}.bias"] = torch.from_numpy(w), torch.from_numpy(b)
    model.encoder.load_features_state_dict(state, str(path))
    with torch.no_grad():
        model.pool.conv.weight.copy_(torch.from_numpy(assign)[:, :, None, None])
        model.pool.centroids.copy_(torch.from_numpy(arrays["centroids"]))
        model.pool.initialised.fill_(True)
    if arrays["wpca"] is not None:
        weight, bias = arrays["wpca"]
        layer = PCAWhitening(int(k * d), int(weight.shape[0]))
        with torch.no_grad():
            layer.proj.weight.copy_(torch.from_numpy(weight))
            layer.proj.bias.copy_(torch.from_numpy(bias))
        # one layer object for both: the checkpoint dict then holds its tensors once
        model.set_whitening("BR", layer)
        model.set_whitening("BR+MLR", layer)
    log.info("weights: NetVLAD MATLAB model %s (K=%d, PCA %s)", path, k,
             f"{arrays['wpca'][0].shape[0]}-D" if arrays["wpca"] is not None else "none")
    return checkpoint_dict(model, meta={"converted_from": str(path)})
