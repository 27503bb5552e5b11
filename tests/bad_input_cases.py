"""The rows of the bad-input table, ``CASES`` (``tests/test_bad_inputs.py`` runs them), and the
builders of the later rows (the first ones are in ``tests/bad_input_rows.py``).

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

from bad_input_rows import (
    _append_other,
    _bad_yaml,
    _batch_zero,
    _broken_checkpoint,
    _check_modes,
    _corrupt_jpeg,
    _csv_missing,
    _csv_nan,
    _demo_int8,
    _empty_folder,
    _extract,
    _gt_beyond,
    _gt_rows,
    _inf_weights,
    _k_mismatch,
    _list_vs_gt,
    _modes_folder,
    _nan_predictions,
    _non_utf8_name,
    _readonly,
    _readonly_chmod,
    _rerank_over_top_k,
    _resize,
    _too_small,
    _truncated,
    _unknown_preset,
    _vprbench,
    _yaml_twice,
    _yaml_unknown_field,
    _zero_byte,
    scales_row,
)
from bad_input_world import MODEL, Case, World, save_png
from mrnetvlad.cli.main import main

__all__ = ["CASES"]


def _method_run(method: str, *extra: str) -> Callable[[World, Path], list[str]]:
    """``evaluate`` of ``method`` on Corridor with ``extra`` (refused before any image is read)."""
    return lambda w, d: ["evaluate", "--dataset", "corridor", "--method", method, *extra]


def _table_resize_key(w: World, d: Path) -> list[str]:
    return ["table", "--datasets", "corridor", "--methods", "hog", "--resize", "coridor=160x120", "--out", str(d / "out")]


def _small_vprbench(*extra: str) -> Callable[[World, Path], list[str]]:
    """``evaluate`` on a small VPR-Bench folder with the world's model and ``extra``."""
    def build(w: World, d: Path) -> list[str]:
        folder = _vprbench(d, [[0], [1]])
        return ["evaluate", "--dataset", f"vprbench:{folder}", *w.model(), *extra]

    return build


def _build_map(w: World, d: Path) -> Path:
    assert main(["map", "build", str(w.images), "--out", str(d / "m"), *w.model()]) == 0
    return d / "m"


def _map_files(*names: str) -> tuple[str, ...]:
    return tuple(f"m/{n}" for n in names)


def _map_add_taken(w: World, d: Path) -> list[str]:
    return ["map", "add", str(_build_map(w, d)), str(w.images)]  # the same names again


def _map_add_batch_zero(w: World, d: Path) -> list[str]:
    return ["map", "add", str(_build_map(w, d)), str(w.images), "--prefix", "night/", "--batch-size", "0"]


def _append_other_folder(w: World, d: Path) -> list[str]:
    assert main(_extract(w.images, d / "feats.h5", w)) == 0
    save_png(d / "other" / "00.png", 9)  # a second folder whose 00.png is not the first's
    return _extract(d / "other", d / "feats.h5", w)


def _output_folder(w: World, d: Path) -> list[str]:
    (d / "feats").mkdir()
    return _extract(w.images, d / "feats", w)


def _output_is_image(w: World, d: Path) -> list[str]:
    for i in range(3):
        save_png(d / "in" / f"{i:02d}.png", i)
    return ["extract", str(d / "in"), "--out", str(d / "in" / "00.png"), "--weights", "random", *MODEL]


def _pairs_over_queries(w: World, d: Path) -> list[str]:
    assert main(_extract(w.images, d / "q.h5", w)) == 0
    return ["pairs", "--queries", str(d / "q.h5"), "--db", str(d / "q.h5"), "--out", str(d / "q.h5")]


def _similarity_over_ground_truth(w: World, d: Path) -> list[str]:
    folder = _vprbench(d, [[0], [1]])
    return ["evaluate", "--dataset", f"vprbench:{folder}", *w.model(), "--save-similarity",
            str(folder / "ground_truth_new.npy")]


def _copy(src: Path, dst: Path) -> Path:
    dst.parent.mkdir(parents=True, exist_ok=True)
    dst.write_bytes(src.read_bytes())
    return dst


def _vocabulary_not_npz(w: World, d: Path) -> list[str]:
    (d / "v.h5").write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)))
    return ["extract", str(w.images), "--out", str(d / "f.h5"), "--weights", "random", *MODEL, "--vocabulary", str(d / "v.h5")]


def _features_stale(w: World, d: Path) -> list[str]:
    folder = _vprbench(d, [[0], [1]])
    for side in ("query", "ref"):
        assert main(_extract(folder / side, d / f"{side}.h5", w, "--prefix", f"{side}/")) == 0
    save_png(folder / "query" / "01.png", 99, size=(32, 24))  # the image changes after the extract
    return ["evaluate", "--dataset", f"vprbench:{folder}", "--features", f"{d / 'query.h5'},{d / 'ref.h5'}"]


def _features_other_folder(w: World, d: Path) -> list[str]:
    folder, other = _vprbench(d, [[0], [1]]), d / "other" / "query"
    save_png(other / "00.png", 98, size=(32, 24))
    save_png(other / "01.png", 99, size=(32, 24))  # the same names, other images
    assert main(_extract(other, d / "query.h5", w, "--prefix", "query/")) == 0
    assert main(_extract(folder / "ref", d / "ref.h5", w, "--prefix", "ref/")) == 0
    return ["evaluate", "--dataset", f"vprbench:{folder}", "--features", f"{d / 'query.h5'},{d / 'ref.h5'}"]


def _sweep_over_results(w: World, d: Path) -> list[str]:
    _one_run_results(d)  # d/run.json: `--out d/run.png` wrote its numbers over it
    return ["plot", "resolution", "--dataset", f"vprbench:{_vprbench(d, [[0], [1]])}", "--factors", "1", *w.model(),
            "--out", str(d / "run.png")]


def _one_run_results(d: Path) -> Path:
    from mrnetvlad.evaluation.writer import RESULTS_FORMAT

    path = d / "run.json"
    path.write_text(json.dumps({"format": RESULTS_FORMAT, "variant": "BR", "recalls": {"1": 0.5}}))
    return path


def _features_swapped(w: World, d: Path) -> list[str]:
    folder = _vprbench(d, [[0], [1]], n_query=2, n_ref=2)  # same file names on both sides: 00.png, 01.png
    for side in ("query", "ref"):
        assert main(_extract(folder / side, d / f"{side}.h5", w, "--prefix", f"{side}/")) == 0
    return ["evaluate", "--dataset", f"vprbench:{folder}", "--features", f"{d / 'ref.h5'},{d / 'query.h5'}"]


def _map_add_big_frame(w: World, d: Path) -> list[str]:
    m = _build_map(w, d)
    save_png(d / "new" / "n0.png", 7)
    (d / "meta.csv").write_text("name,frame\nn0.png,99999999999999999999\n")
    return ["map", "add", str(m), str(d / "new"), "--metadata", str(d / "meta.csv")]


def _results_fifo(w: World, d: Path) -> list[str]:
    os.mkfifo(d / "run.json")  # renaming over it replaced it (so was `--out /dev/stdout`)
    return _small_vprbench("--json", str(d / "run.json"))(w, d)


def _train_variant_typo(w: World, d: Path) -> list[str]:
    (d / "t.yaml").write_text("model: {num_clusters: 4, resize: [64, 48], weights: random}\n"
                              "dataset: traverses:a,b\ntest_variants: [BRX]\n")
    return ["train", "--config", str(d / "t.yaml"), "--out", str(d / "run")]


def _map_metadata_unknown(w: World, d: Path) -> list[str]:
    m = _build_map(w, d)
    (d / "meta.csv").write_text("name,latitude\n00.png,51.5\n0O.png,51.6\n")  # a misspelt name: nothing changes
    return ["map", "metadata", str(m), str(d / "meta.csv")]


def _empty(folder: Path) -> Path:
    folder.mkdir(parents=True)
    return folder


def _npz(path: Path) -> Path:
    np.savez(path, predictions=np.zeros((2, 3), dtype=np.int64))
    return path


def _cluster_over_checkpoint(w: World, d: Path) -> list[str]:
    (d / "m.pth").write_bytes(w.checkpoint.read_bytes())
    return ["cluster", "--dataset", "corridor", "--out", str(d / "new.npz"), "--checkpoint-out", str(d / "m.pth"),
            "--weights", "random", *MODEL]


CASES: list[Case] = [
    Case("corrupt-jpeg", "corrupt JPEG in the image folder", _corrupt_jpeg, ("01.jpg", "not a readable image")),
    Case("zero-byte", "zero-byte image file", _zero_byte, ("01.png", "empty (0 bytes)")),
    Case("listed-missing", "CSV lists an image that does not exist", _csv_missing, ("q.csv", "missing.png")),
    Case("nan-position", "NaN easting in a CSV of positions", _csv_nan, ("NaN",)),
    Case("modes-and-non-image", "RGBA, greyscale, palette, 16-bit PNG and a .txt / .db in the folder (works: "
         "converted to RGB; files without an image suffix are skipped)", _modes_folder, works=True, check=_check_modes),
    Case("too-small", "--resize too small for the pyramid (24x24, BR+MLR with scales 1,2; refused before k-means)",
         _too_small, ("resize: 24x24", "too small for pyramid level 2")),
    Case("gt-rows", "VPR-Bench gt with 3 rows for 2 queries", _gt_rows, ("ground_truth_new.npy", "3 ground-truth rows", "2 images")),
    Case("gt-beyond-db", "VPR-Bench gt names ref index 7, database has 3", _gt_beyond,
         ("ground_truth_new.npy", "ref index 7", "0..2")),
    Case("list-vs-gt", "image list and gt .npz of different datasets (3 vs 5 queries)", _list_vs_gt,
         ("q.txt", "3 query names", "5 rows")),
    Case("empty-folder", "empty image folder", _empty_folder, ("in", "no image files")),
    Case("non-utf8-name", "an image whose file name is not valid UTF-8 (b'bad\\xff.png')", _non_utf8_name,
         ("in", "not valid UTF-8", "b'bad\\xff.png'")),
    Case("table-resize-key", "table --resize key that names no dataset of the run", _table_resize_key,
         ("coridor", "not a dataset of this run")),
    Case("unknown-dataset", "unknown dataset spec", lambda w, d: ["evaluate", "--dataset", "foo:bar", *w.model()],
         ("unknown dataset 'foo:bar'", "vprbench:DIR")),
    Case("hog-checkpoint", "evaluate --method hog with a checkpoint (HOG runs no encoder)",
         lambda w, d: ["evaluate", "--dataset", "corridor", "--method", "hog", "--checkpoint", str(w.checkpoint)],
         ("checkpoint", "hog runs no encoder", "ck.pth", "is not used")),
    Case("hog-bf16", "evaluate --method hog --precision bf16", _method_run("hog", "--precision", "bf16"),
         ("precision", "hog runs no encoder", "--precision bf16")),
    Case("gem-scales", "evaluate --method gem --scales 1,2 (GeM pools one resolution)",
         _method_run("gem", "--scales", "1,2"), ("scales", "gem describes one resolution")),
    Case("cohog-index", "evaluate --method cohog --index ivfpq (CoHOG ranks by its own similarity)",
         _method_run("cohog", "--index", "ivfpq"), ("index", "cohog ranks by its own similarity", "--index ivfpq")),
    Case("netvlad-scales", "evaluate --method netvlad --scales 1,2 (NetVLAD is L=1)",
         _method_run("netvlad", "--scales", "1,2"), ("scales", "netvlad has one resolution")),
    Case("table-checkpoint-weights", "table --checkpoint with --weights (refused before any method runs)",
         lambda w, d: ["table", "--datasets", "corridor", "--checkpoint", str(w.checkpoint), "--weights", "random",
                       "--out", str(d / "out")], ("weights", "ck.pth holds its encoder", "--weights random")),
    Case("export-no-checkpoint", "export without --checkpoint (the graph needs a fitted model)",
         lambda w, d: ["export", "--resize", "64x48", "--out", str(d / "m.onnx")], ("checkpoint", "is required")),
    Case("demo-int8", "demo with precision: int8 in its YAML (no checkpoint, so no int8 graphs)", _demo_int8,
         ("precision", "demo fits its own vocabulary", "got 'int8'")),
    Case("features-precision", "evaluate --features with --precision bf16 (the files hold descriptors made already)",
         lambda w, d: ["evaluate", "--dataset", "corridor", "--features", f"{d / 'q.h5'},{d / 'db.h5'}", "--precision",
                       "bf16"], ("precision", "hold descriptors made already", "--precision bf16")),
    Case("checkpoint-weights", "extract with a checkpoint and --weights (the checkpoint holds its encoder)",
         lambda w, d: _extract(w.images, d / "f.h5", w, "--weights", "random"),
         ("weights", "ck.pth holds its encoder", "--weights random")),
    Case("checkpoint-vocabulary", "extract with a fitted checkpoint and --vocabulary FILE",
         lambda w, d: _extract(w.images, d / "f.h5", w, "--vocabulary", str(d / "v.npz")),
         ("vocabulary", "ck.pth holds its vocabulary", "v.npz")),
    Case("checkpoint-vocabulary-seed", "extract with a fitted checkpoint and --vocabulary-seed",
         lambda w, d: _extract(w.images, d / "f.h5", w, "--vocabulary-seed", "5"),
         ("cluster", "no k-means runs", "--vocabulary-seed 5")),
    Case("scales-zero", "--scales 0", scales_row("0"), ("scales", ">= 1, got 0")),
    Case("scales-negative", "--scales=-2,1", scales_row("-2,1"), ("scales", ">= 1, got -2")),
    Case("scales-duplicate", "--scales 1,2,2", scales_row("1,2,2"), ("scales", "factor 2 appears twice")),
    Case("scales-non-integer", "--scales 1,1.5", scales_row("1,1.5"), ("scales", "'1.5' is not an integer")),
    Case("resize-malformed", "--resize 64by48", _resize("64by48"), ("resize", "WIDTHxHEIGHT")),
    Case("resize-zero", "--resize 0x48", _resize("0x48"), ("resize", "0x48", "out of range")),
    Case("nan-checkpoint", "NaN in a checkpoint's tensors", _broken_checkpoint("nan.pth", "nan"), ("nan.pth", "pool.centroids", "NaN or inf")),
    Case("inf-weights", "inf in a --weights VGG-16 state dict", _inf_weights, ("vgg16_inf.pth", "NaN or inf")),
    Case("nan-predictions", "NaN in predictions given to the scorer (recall)", _nan_predictions,
         ("tokyo247_recall.json", "integer indices")),
    Case("k-mismatch", "checkpoint with K=8 where K=64 is asked (--weights)", _k_mismatch, ("ck.pth", "num_clusters=8", "64")),
    Case("d-mismatch", "checkpoint whose centroids are K x 256, not K x 512",
         _broken_checkpoint("d256.pth", "dim"), ("d256.pth", "pool.centroids")),
    Case("truncated-checkpoint", "truncated checkpoint (first half of the file)", _truncated, ("trunc.pth", "cannot be loaded")),
    Case("append-other-config", "appending to an h5 made with other scales", _append_other,
         ("feats.h5", "another configuration"), keep=("feats.h5",)),
    Case("append-other-folder", "extract appending another folder's images to a feature file", _append_other_folder,
         ("feats.h5", "holds the images of", "not of", "another --out"), keep=("feats.h5", "other/00.png")),
    Case("seed-negative", "evaluate --seed -1", _small_vprbench("--seed", "-1"), ("seed", ">= 0, got -1")),
    Case("top-k-zero", "evaluate --top-k 0 (refused before any image is described)", _small_vprbench("--top-k", "0"), ("top_k", ">= 1, got 0")),
    Case("bootstrap-negative", "evaluate --bootstrap -1", _small_vprbench("--bootstrap", "-1"), ("bootstrap", ">= 0, got -1")),
    Case("radius-given-gt", "evaluate --radius on a VPR-Bench folder (its ground truth is given)",
         _small_vprbench("--radius", "5"), ("radius", "ground truth given", "--radius 5 is not used")),
    Case("index-param-flat", "evaluate --index flat --index-param nprobe=4 (refused before any image is described)",
         _small_vprbench("--index", "flat", "--index-param", "nprobe=4"), ("index 'flat'", "takes no nprobe")),
    Case("map-threshold", "map build --threshold 2 (a cosine is in [-1, 1]; refused before any image is described)",
         lambda w, d: ["map", "build", str(w.images), "--out", str(d / "m"), *w.model(), "--threshold", "2"],
         ("threshold", "[-1, 1]", "got 2.0")),
    Case("map-add-name-taken", "map add of images named like the map's own", _map_add_taken,
         ("name '00.png'", "already in map", "--prefix"), keep=_map_files("manifest.json", "meta.sqlite", "descriptors.0.f16")),
    Case("map-add-batch-zero", "map add --batch-size 0", _map_add_batch_zero, ("batch_size", ">= 1, got 0"), keep=_map_files("manifest.json", "meta.sqlite", "descriptors.0.f16")),
    Case("output-under-file", "output location not writable (its folder is a regular file)", _readonly,
         ("somefile", "cannot write")),
    Case("output-readonly", "read-only output folder (chmod 0o500; as root: a /proc path)", _readonly_chmod,
         ("cannot write",)),
    Case("batch-size-zero", "--batch-size 0", _batch_zero, ("batch_size", ">= 1, got 0")),
    Case("features-swapped", "evaluate --features DATABASE.h5,QUERIES.h5 (swapped: its names matched, R@1 was wrong)",
         _features_swapped, ("ref.h5", "the dataset's database side", "given as its query descriptors",
                             "QUERIES.h5,DATABASE.h5")),
    Case("results-name", "evaluate --json run.txt (its predictions were named like run.json's, and replaced them)",
         lambda w, d: _small_vprbench("--json", str(d / "run.txt"))(w, d), ("run.txt", "expected a file name ending in .json")),
    Case("map-metadata-range", "map add --metadata with a frame SQLite cannot store (a traceback before)",
         _map_add_big_frame, ("meta.csv", "frame", "out of range"), keep=_map_files("manifest.json", "meta.sqlite")),
    Case("output-fifo", "evaluate --json naming a FIFO (the results replaced it; --out /dev/stdout replaced the link)",
         _results_fifo, ("run.json", "is a FIFO, not a regular file")),
    Case("fit-pca-dim-zero", "fit-pca --dim 0 (it made an empty PCA; evaluate of it was a ZeroDivisionError)",
         lambda w, d: ["fit-pca", "--checkpoint", str(w.checkpoint), "--dim", "0", "--out", str(d / "p.pth")],
         ("dim", ">= 1, got 0")),
    Case("train-variant-typo", "train with test_variants: [BRX] in its YAML (refused only after training, unnamed)",
         _train_variant_typo, ("test_variants", "unknown 'BRX'"), keep=("t.yaml",)),
    Case("map-build-int8", "map build --precision int8 (the map was built, then every query and add failed)",
         lambda w, d: ["map", "build", str(w.images), "--out", str(d / "m"), *w.model(), "--precision", "int8"],
         ("precision", "keeps no int8 graph")),
    Case("convert-own-checkpoint", "convert of a mrnetvlad checkpoint (\"missing weight 'features.0.weight'\" before)",
         lambda w, d: ["convert", str(w.checkpoint), "--out", str(d / "c.pth")], ("is a mrnetvlad checkpoint already",)),
    Case("map-metadata-unknown", "map metadata with a CSV naming an image the map does not hold",
         _map_metadata_unknown, ("meta.csv", "line 3", "'0O.png'", "not among the images of map"),
         keep=_map_files("manifest.json", "meta.sqlite")),
    Case("results-dot", "evaluate --json . (no file name: a traceback before)",
         lambda w, d: _small_vprbench("--json", ".")(w, d), ("results file '.'", "a file name ending in .json")),
    Case("export-calibration-empty", "export --int8-calibration of a folder without images (refused before the .onnx is written)",
         lambda w, d: ["export", "--checkpoint", str(w.checkpoint), "--resize", "64x48", "--int8-calibration",
                       str(_empty(d / "cal")), "--out", str(d / "new" / "m.onnx")], ("calibration folder", "no image files")),
    Case("output-is-folder", "extract --out an existing folder (refused before any work, not at the final rename)",
         _output_folder, ("feats: is a folder", "give a file name")),
    Case("output-is-image", "extract --out one of the images it describes (k-means ran and its vocabulary was left)",
         _output_is_image, ("in/00.png", "not a readable h5 file"), keep=("in/00.png",)),
    Case("pairs-out-is-input", "pairs --out the query feature file it reads (replaced by a text file)",
         _pairs_over_queries, ("--out", "q.h5", "which this command reads"), keep=("q.h5",)),
    Case("export-out-not-onnx", "export --out m.pth (the trained checkpoint was replaced by the graph)",
         lambda w, d: ["export", "--checkpoint", str(w.checkpoint), "--resize", "64x48", "--out", str(d / "m.pth")],
         ("--out", "m.pth", "expected an .onnx file name")),
    Case("extract-variant-twice", "extract --variant BR+SPC --variant BR (the last was kept, only BR written)",
         lambda w, d: _extract(w.images, d / "f.h5", w, "--variant", "BR+SPC", "--variant", "BR"),
         ("--variant", "given twice")),
    Case("vocabulary-not-npz", "extract --vocabulary of a file that is not a .npz (numpy spoke of unsafe pickles)",
         _vocabulary_not_npz, ("vocabulary", "v.h5", "not a .npz file"), keep=("v.h5",)),
    Case("features-stale", "evaluate --features whose images changed since the extract (scored with the old descriptors)",
         _features_stale, ("query.h5", "changed since", "extract them again"), keep=("query.h5", "ref.h5")),
    Case("features-other-folder", "evaluate --features of another folder's images of the same names (said 'changed "
         "since')", _features_other_folder, ("query.h5", "holds the images of", "other/query", "not those of"),
         keep=("query.h5", "ref.h5")),
    Case("sweep-over-results", "plot resolution --out run.png beside a results file run.json (its numbers replaced it)",
         _sweep_over_results, ("run.json", "holds something else"), keep=("run.json",)),
    Case("similarity-over-ground-truth", "evaluate --save-similarity DS/ground_truth_new.npy (replaced the dataset's "
         "ground truth)", _similarity_over_ground_truth, ("--save-similarity", "which this command reads"),
         keep=("in/vpr/ground_truth_new.npy",)),
    Case("convert-out-is-source", "convert SRC --out SRC (the released checkpoint was replaced)",
         lambda w, d: ["convert", str(_copy(w.checkpoint, d / "src.pth")), "--out", str(d / "src.pth")],
         ("--out", "src.pth", "which this command reads"), keep=("src.pth",)),
    Case("calibration-images-negative", "export --calibration-images -5 (calibrated on all but the last five)",
         lambda w, d: ["export", "--checkpoint", str(w.checkpoint), "--resize", "64x48", "--int8-calibration",
                       str(w.images), "--calibration-images", "-5", "--out", str(d / "m.onnx")],
         ("calibration_images", "expected >= 1")),
    Case("calibration-images-unused", "export --calibration-images 5 without --int8-calibration (nothing calibrated)",
         lambda w, d: ["export", "--checkpoint", str(w.checkpoint), "--resize", "64x48", "--calibration-images", "5",
                       "--out", str(d / "m.onnx")], ("calibration_images", "--calibration-images 5 is not used")),
    Case("export-br-scales", "export --variant BR --scales 1,2,4 (BR's graph has no pyramid)",
         lambda w, d: ["export", "--checkpoint", str(w.checkpoint), "--resize", "64x48", "--variant", "BR", "--scales",
                       "1,2,4", "--out", str(d / "m.onnx")], ("scales", "--scales 1,2,4 is not used")),
    Case("fit-pca-out-other-model", "fit-pca --out over another model's checkpoint (replaced, its training lost)",
         lambda w, d: ["fit-pca", "--checkpoint", str(w.checkpoint), "--dataset", f"vprbench:{_vprbench(d, [[0], [1]])}",
                       "--dim", "2", "--variant", "BR", "--out", str(_copy(w.checkpoint, d / "trained.pth"))],
         ("--out", "trained.pth", "holds another model"), keep=("trained.pth",)),
    Case("threshold-seqmatch-window", "map threshold --seq-method seqmatch --seq-window 7 (stored as if used)",
         lambda w, d: ["map", "threshold", str(_build_map(w, d)), "--sequence", "2", "--seq-method", "seqmatch",
                       "--seq-window", "7", "--score", "1"], ("seq_window", "enhances no contrast")),
    Case("output-slash", "extract --out new/ (a folder's name for a file)",
         lambda w, d: ["extract", str(w.images), "--out", f"{d / 'new'}/", *w.model()],
         ("--out", "ends with '/'", "give a file name")),
    Case("results-not-json", "recall of a predictions .npz instead of its results .json",
         lambda w, d: ["recall", str(_npz(d / "run.BR.predictions.npz"))], ("not a results file", "results .json")),
    Case("results-variant", "recall FILE#BR+MLR of a one-run (BR) results file",
         lambda w, d: ["recall", f"{_one_run_results(d)}#BR+MLR"], ("run.json", "holds variant BR, not BR+MLR"),
         keep=("run.json",)),
    Case("recall-json-is-input", "recall run.json --json run.json (replaced the run's own results with its scores)",
         lambda w, d: ["recall", str(_one_run_results(d)), "--json", str(d / "run.json")],
         ("--json", "run.json", "which this command reads"), keep=("run.json",)),
    Case("cluster-checkpoint-out", "cluster --checkpoint-out over an existing checkpoint with a new vocabulary",
         _cluster_over_checkpoint, ("checkpoint-out", "m.pth: exists", "new.npz is a new vocabulary"), keep=("m.pth",)),
    Case("unknown-preset", "unknown training preset", _unknown_preset, ("preset", "no-such-preset", "nordland64-smoke")),
    Case("malformed-yaml", "malformed YAML training config", _bad_yaml, ("train.yaml", "not valid YAML")),
    Case("yaml-unknown-field", "YAML config with an unknown field", _yaml_unknown_field, ("num_clusterz", "unknown field")),
    Case("yaml-key-twice", "YAML config with a key given twice (the later one ran)", _yaml_twice,
         ("train.yaml", "'num_clusters' given twice (line 3)")),
    Case("rerank-k-over-top-k", "evaluate --rerank patches:k=3 with --top-k 2 (re-ranked 2, silently)",
         _rerank_over_top_k, ("--rerank k=3", "the 2 predictions kept", "raise --top-k")),
]
