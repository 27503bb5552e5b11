"""The first builders of the bad-input table's rows (the rest and the rows, ``CASES``, are in
``tests/bad_input_cases.py``; ``tests/test_bad_inputs.py`` runs them).

Each :class:`Case` builds one CLI command line from the shared :class:`World` (images, a
checkpoint, datasets) and says what its error line must name; working rows say what to check
instead. ``scripts/bad_inputs_table.py`` prints ``docs/bad_inputs.md`` from these rows and the
real messages, so the documentation is never hand-written.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from bad_input_world import MODEL, SIZE, World, build_checkpoint, save_png
from mrnetvlad.cli.main import main

__all__ = [
    "_append_other",
    "_bad_yaml",
    "_batch_zero",
    "_broken_checkpoint",
    "_check_modes",
    "_corrupt_jpeg",
    "_csv_missing",
    "_csv_nan",
    "_demo_int8",
    "_empty_folder",
    "_extract",
    "_gt_beyond",
    "_gt_rows",
    "_inf_weights",
    "_k_mismatch",
    "_list_vs_gt",
    "_modes_folder",
    "_nan_predictions",
    "_non_utf8_name",
    "_readonly",
    "_readonly_chmod",
    "_rerank_over_top_k",
    "_resize",
    "_too_small",
    "_truncated",
    "_unknown_preset",
    "_vprbench",
    "_yaml_twice",
    "_yaml_unknown_field",
    "_zero_byte",
    "scales_row",
]


# -- the rows ------------------------------------------------------------------------------------
def _extract(folder_or_images, out: Path, w: World, *extra: str) -> list[str]:
    return ["extract", str(folder_or_images), "--out", str(out), *w.model(), *extra]


def _corrupt_jpeg(w: World, d: Path) -> list[str]:
    imgs = d / "in"
    save_png(imgs / "00.png", 0)
    (imgs / "01.jpg").write_bytes(b"\xff\xd8\xff\xe0\x00\x10JFIF\x00" + bytes(range(256)) * 2)
    return _extract(imgs, d / "feats.h5", w)


def _zero_byte(w: World, d: Path) -> list[str]:
    imgs = d / "in"
    save_png(imgs / "00.png", 0)
    (imgs / "01.png").write_bytes(b"")
    return _extract(imgs, d / "feats.h5", w)


def _write_csv(path: Path, rows: list[tuple[str, float, float]]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("path,easting,northing\n" + "".join(f"{p},{e},{n}\n" for p, e, n in rows))
    return path


def _csv_missing(w: World, d: Path) -> list[str]:
    q = _write_csv(d / "in" / "q.csv", [(str(w.images / "00.png"), 0, 0), (str(d / "in" / "missing.png"), 5, 0)])
    db = _write_csv(d / "in" / "db.csv", [(str(w.images / f"{i:02d}.png"), i, 0) for i in range(4)])
    return ["evaluate", "--dataset", f"csv:{q},{db}", "--json", str(d / "run.json"), *w.model()]


def _csv_nan(w: World, d: Path) -> list[str]:
    q = _write_csv(d / "in" / "q.csv", [(str(w.images / "00.png"), float("nan"), 0)])
    db = _write_csv(d / "in" / "db.csv", [(str(w.images / f"{i:02d}.png"), i, 0) for i in range(4)])
    return ["evaluate", "--dataset", f"csv:{q},{db}", "--json", str(d / "run.json"), *w.model()]


def _modes_folder(w: World, d: Path) -> list[str]:
    imgs = d / "in"
    imgs.mkdir(parents=True)
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, (SIZE[1], SIZE[0], 3), dtype=np.uint8)
    alpha = rng.integers(0, 256, (SIZE[1], SIZE[0], 1), dtype=np.uint8)
    Image.fromarray(np.concatenate([rgb, alpha], axis=2), "RGBA").save(imgs / "rgba.png")
    Image.fromarray(rgb).save(imgs / "rgb.png")
    grey8 = rng.integers(0, 256, (SIZE[1], SIZE[0]), dtype=np.uint8)
    Image.fromarray(grey8, "L").save(imgs / "grey8.png")
    Image.fromarray(grey8.astype(np.uint16) * 257).save(imgs / "grey16.png")  # 16-bit PNG (I;16)
    Image.fromarray(rgb).quantize(16).save(imgs / "palette.png")
    (imgs / "notes.txt").write_text("not an image")
    (imgs / "Thumbs.db").write_bytes(b"\x00\x01garbage")
    return _extract(imgs, d / "feats.h5", w)


def _check_modes(w: World, d: Path) -> None:
    from mrnetvlad.io.features import list_names, read_descriptors

    out = d / "feats.h5"
    names = sorted(list_names(out))
    assert names == ["grey16.png", "grey8.png", "palette.png", "rgb.png", "rgba.png"]  # .txt/.db skipped
    with Image.open(d / "in" / "grey16.png") as im:
        assert im.mode.startswith("I")  # really a 16-bit file
    desc = read_descriptors(out, names)
    assert np.isfinite(desc).all() and desc.shape[1] == 8 * 512
    g16, g8 = desc[0], desc[1]
    np.testing.assert_allclose(g16, g8, atol=1e-5)  # 16-bit equals its 8-bit version
    rgb, rgba = desc[3], desc[4]
    np.testing.assert_allclose(rgba, rgb, atol=1e-5)  # alpha dropped


def _too_small(w: World, d: Path) -> list[str]:
    return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--checkpoint", str(w.checkpoint),
            "--variant", "BR+MLR", "--scales", "1,2", "--resize", "24x24"]


def _vprbench(d: Path, gt_rows: list, n_query: int = 2, n_ref: int = 3) -> Path:
    folder = d / "in" / "vpr"
    for i in range(n_query):
        save_png(folder / "query" / f"{i:02d}.png", 10 + i)
    for i in range(n_ref):
        save_png(folder / "ref" / f"{i:02d}.png", 20 + i)
    gt = np.empty((len(gt_rows), 2), dtype=object)
    for i, refs in enumerate(gt_rows):
        gt[i, 0], gt[i, 1] = i, list(refs)
    np.save(folder / "ground_truth_new.npy", gt, allow_pickle=True)
    return folder


def _gt_rows(w: World, d: Path) -> list[str]:
    folder = _vprbench(d, [[0], [1], [2]], n_query=2)
    return ["evaluate", "--dataset", f"vprbench:{folder}", "--json", str(d / "run.json"), *w.model()]


def _gt_beyond(w: World, d: Path) -> list[str]:
    folder = _vprbench(d, [[0], [7]], n_query=2, n_ref=3)
    return ["evaluate", "--dataset", f"vprbench:{folder}", "--json", str(d / "run.json"), *w.model()]


def _list_vs_gt(w: World, d: Path) -> list[str]:
    root = d / "in"
    root.mkdir(parents=True)
    for i in range(3):
        save_png(root / f"q{i}.png", 30 + i)
        save_png(root / f"db{i}.png", 40 + i)
    (root / "q.txt").write_text("".join(f"q{i}.png\n" for i in range(3)))
    (root / "db.txt").write_text("".join(f"db{i}.png\n" for i in range(3)))
    with open(root / "other_gt.npz", "wb") as fh:  # ground truth of another dataset: 5 queries
        np.savez(fh, utmQ=np.zeros((5, 2)), utmDb=np.zeros((3, 2)), posDistThr=np.array(25.0))
    spec = f"patchnetvlad:{root / 'q.txt'},{root / 'db.txt'},{root / 'other_gt.npz'},{root}"
    return ["evaluate", "--dataset", spec, "--json", str(d / "run.json"), *w.model()]


def _empty_folder(w: World, d: Path) -> list[str]:
    (d / "in").mkdir(parents=True)
    return _extract(d / "in", d / "feats.h5", w)


def scales_row(spec: str) -> Callable[[World, Path], list[str]]:
    def build(w: World, d: Path) -> list[str]:
        return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--checkpoint", str(w.checkpoint),
                f"--scales={spec}", "--resize", "64x48"]

    return build


def _resize(spec: str) -> Callable[[World, Path], list[str]]:
    def build(w: World, d: Path) -> list[str]:
        return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--checkpoint", str(w.checkpoint),
                "--scales", "1,2", f"--resize={spec}"]

    return build


def _broken_checkpoint(name: str, break_with: str) -> Callable[[World, Path], list[str]]:
    def build(w: World, d: Path) -> list[str]:
        (d / "in").mkdir(parents=True)
        ck = build_checkpoint(d / "in" / name, break_with=break_with)
        return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--checkpoint", str(ck), *MODEL]

    return build


def _inf_weights(w: World, d: Path) -> list[str]:
    from mrnetvlad.models.backbones.vgg16 import VGG16

    (d / "in").mkdir(parents=True)
    state = {f"features.{k}": v.clone() for k, v in VGG16().features.state_dict().items()}
    state["features.0.weight"][0, 0, 0, 0] = float("inf")
    torch.save(state, d / "in" / "vgg16_inf.pth")
    return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--weights", str(d / "in" / "vgg16_inf.pth"),
            "--vocabulary", str(d / "vocab.npz"), *MODEL]


def _nan_predictions(w: World, d: Path) -> list[str]:
    (d / "in").mkdir(parents=True)
    doc = {"recalls": [0.5, 1.0], "predictions": [[float("nan"), 1], [1, 0]], "gt": [[0], [1]]}
    (d / "in" / "tokyo247_recall.json").write_text(json.dumps(json.dumps(doc)))
    return ["recall", str(d / "in" / "tokyo247_recall.json"), "--json", str(d / "scores.json"), "--bootstrap", "0"]


def _k_mismatch(w: World, d: Path) -> list[str]:
    # a K=8 checkpoint given as --weights: the run asks for the default K=64
    return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--weights", str(w.checkpoint), *MODEL]


def _truncated(w: World, d: Path) -> list[str]:
    (d / "in").mkdir(parents=True)
    data = w.checkpoint.read_bytes()
    (d / "in" / "trunc.pth").write_bytes(data[: len(data) // 2])
    return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--checkpoint", str(d / "in" / "trunc.pth"), *MODEL]


def _append_other(w: World, d: Path) -> list[str]:
    assert main(_extract(w.images, d / "feats.h5", w)) == 0  # made with scales 1,2
    return ["extract", str(w.images), "--out", str(d / "feats.h5"), "--checkpoint", str(w.checkpoint),
            "--scales", "1,3", "--resize", "64x48"]


def _readonly(w: World, d: Path) -> list[str]:
    # Tests run as root, where chmod 0o500 does not stop writes: the output's folder is a FILE.
    (d / "in").mkdir(parents=True)
    (d / "in" / "somefile").write_text("a regular file, not a folder")
    return _extract(w.images, d / "in" / "somefile" / "feats.h5", w)


def _readonly_chmod(w: World, d: Path) -> list[str]:
    ro = d / "in" / "readonly"
    ro.mkdir(parents=True)
    target = ro / "feats.h5" if os.geteuid() != 0 else Path("/proc/mrnetvlad-test/feats.h5")
    ro.chmod(0o500)
    return _extract(w.images, target, w)


def _batch_zero(w: World, d: Path) -> list[str]:
    return _extract(w.images, d / "feats.h5", w, "--batch-size", "0")


def _unknown_preset(w: World, d: Path) -> list[str]:
    return ["train", "--preset", "no-such-preset", "--out", str(d / "run")]


def _bad_yaml(w: World, d: Path) -> list[str]:
    (d / "in").mkdir(parents=True)
    (d / "in" / "train.yaml").write_text("model:\n  scales: [1, 2\n  resize: : x\n")
    return ["train", "--config", str(d / "in" / "train.yaml"), "--out", str(d / "run")]


def _yaml_unknown_field(w: World, d: Path) -> list[str]:
    (d / "in").mkdir(parents=True)
    (d / "in" / "train.yaml").write_text("model:\n  num_clusterz: 8\n")
    return ["train", "--config", str(d / "in" / "train.yaml"), "--out", str(d / "run")]


def _yaml_twice(w: World, d: Path) -> list[str]:
    (d / "in").mkdir(parents=True)
    (d / "in" / "train.yaml").write_text("model:\n  num_clusters: 8\n  num_clusters: 16\n")
    return ["train", "--config", str(d / "in" / "train.yaml"), "--out", str(d / "run")]


def _rerank_over_top_k(w: World, d: Path) -> list[str]:
    folder = _vprbench(d, [[0], [1]], n_query=2, n_ref=3)
    return ["evaluate", "--dataset", f"vprbench:{folder}", "--json", str(d / "run.json"), *w.model(),
            "--top-k", "2", "--rerank", "patches:k=3"]


def _demo_int8(w: World, d: Path) -> list[str]:
    (d / "demo.yaml").write_text("precision: int8\n")
    return ["demo", "--config", str(d / "demo.yaml"), "--out", str(d / "demo")]


def _non_utf8_name(w: World, d: Path) -> list[str]:
    imgs = d / "in"
    save_png(imgs / "00.png", 0)
    save_png(Path(os.fsdecode(bytes(imgs) + b"/bad\xff.png")), 1)  # a Latin-1 name: not UTF-8
    return _extract(imgs, d / "feats.h5", w)
