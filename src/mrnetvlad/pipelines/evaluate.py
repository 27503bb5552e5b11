"""``mrnetvlad evaluate``: Recall@N of one descriptor variant on a dataset.

Describes the database and the queries, searches with faiss, scores Recall@N with bootstrap
95% intervals, and writes (atomically) a results JSON plus the per-query predictions (top-k
database indices and similarities) so any run can be re-scored and compared later; the
files are described in ``docs/results.md``, the scoring is ``pipelines.score.score_variant``.
Without a trained checkpoint the vocabulary comes from k-means on the database images, or from
``vocabulary`` when that file exists (used as it is, never rebuilt or overwritten).

``features: "Q.h5,DB.h5"`` scores descriptors extracted before (``mrnetvlad extract``) instead
of describing the images: the two files must carry the same model fingerprint, and each
dataset image is found in its file by name (:func:`match_names`). Predictions store the images'
dataset-relative names (relative to the folder holding all of the dataset's images).
"""

from __future__ import annotations

import contextlib
import logging
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from mrnetvlad.config import (
    check_at_least,
    check_variant,
    first_repeat,
    format_resize,
    from_dict,
    parse_resize,
    to_dict,
)
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.data.images import image_file_size
from mrnetvlad.data.registry import absolute_spec, load_dataset
from mrnetvlad.describe import describe_paths
from mrnetvlad.errors import MRNetVLADError, UnusedSetting
from mrnetvlad.evaluation import writer
from mrnetvlad.io import check_not_input, check_writable_dir, write_target
from mrnetvlad.io.feature_parts import resized_since
from mrnetvlad.io.features import FeatureFile
from mrnetvlad.io.names import common_folder, relative_names
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.pipelines.common import (
    ModelSettings,
    check_pyramid_fits,
    ensure_vocabulary,
    load_feature_pair,
    seed_everything,
)
from mrnetvlad.pipelines.loop_closure import (
    LoopClosureConfig,
    check_loop_closure,
    loop_closure_fields,
)
from mrnetvlad.pipelines.methods import BASELINE_METHODS, MethodOutput, check_method, run_baseline
from mrnetvlad.pipelines.rerank import Reranker, make_reranker, model_of_settings
from mrnetvlad.pipelines.rerank_settings import check_k_within
from mrnetvlad.pipelines.score import VariantRun, score_variant
from mrnetvlad.retrieval.search import check_index
from mrnetvlad.training.clustering import ClusterConfig, load_vocabulary_file

log = logging.getLogger(__name__)


@dataclass
class EvaluateConfig(ModelSettings):
    """Settings of ``evaluate`` (and of each variant the demo runs); the model's are :class:`ModelSettings`'s."""

    dataset: str = "corridor"
    variants: list[str] = field(default_factory=lambda: ["BR"])
    method: str = "mrnetvlad"
    vocabulary: str | None = None
    top_k: int = 100
    index: str = "flat"
    index_params: dict = field(default_factory=dict)  # e.g. {"nprobe": 128} (retrieval.search)
    radius: float | None = None
    bootstrap: int = 1000
    features: str | None = None  # "Q.h5,DB.h5": score these extracted descriptors instead
    rerank: str | None = None  # "patches[:KEY=VALUE,...]": re-rank the top K by patches (pipelines.rerank)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    # precision-recall settings, accept threshold, similarity matrix, sequence matching
    loop: LoopClosureConfig = field(default_factory=LoopClosureConfig)

    def validate(self) -> None:
        """:meth:`ModelSettings.validate`, and the evaluation's counts (``top_k`` >= 1,
        ``bootstrap`` >= 0: 0 is no intervals)."""
        super().validate()
        check_at_least(self, top_k=1, bootstrap=0)
        twice = first_repeat(self.variants)
        if twice is not None:  # with --features, `--variant BR --variant BR` was "not used"
            raise MRNetVLADError(f"variants: {twice} given twice")


default_conf = to_dict(EvaluateConfig())


def model_descriptors(dataset: Dataset, conf: EvaluateConfig, progress: bool = True,
                      on_model: Callable[[MRNetVLAD], None] | None = None) -> tuple[dict, dict, dict]:
    """Query and database descriptors of every variant asked, and model information.

    ``conf.method`` ``netvlad`` is the same model with one resolution (L=1). ``on_model`` is
    handed the model once described (the patch re-ranking describes with it too).
    """
    scales = "1" if conf.method == "netvlad" else conf.scales
    seed_everything(conf.seed)  # random weights (--weights random) are drawn from the seed too
    model = conf.build_model(scales=scales)
    seed_everything(conf.seed)
    vocab = Path(conf.vocabulary) if conf.vocabulary else None
    kept, source = None, "checkpoint" if conf.checkpoint else "k-means on database"
    from_file = conf.checkpoint is None and vocab is not None and vocab.is_file()
    if from_file:
        load_vocabulary_file(model, vocab)  # read only: e.g. the vocabulary of another database
        source = f"file {vocab.resolve()}"  # the file used, from anywhere (its name alone named none)
    for v in conf.variants:  # the index is refused before k-means or any image is described
        check_index(conf.index, dataset.num_database, model.descriptor_dim(v), conf.index_params)
    check_pyramid_fits(model, conf.variants)
    if not from_file:
        kept = ensure_vocabulary(model, dataset.database, vocab, conf.cluster, keep_levels=True, progress=progress)
    db = describe_paths(model, dataset.database, conf.variants, conf.batch_size, kept, progress=progress, desc="database")
    q = describe_paths(model, dataset.queries, conf.variants, conf.batch_size, progress=progress, desc="queries")
    if on_model is not None:
        on_model(model)
    return q, db, {"model": to_dict(model.config), "precision": model.precision, "vocabulary": source,
                   "skipped_levels": dict(model.skipped_levels),
                   "fingerprints": {v: model_fingerprint(model, v) for v in conf.variants}}


def method_descriptors(dataset: Dataset, conf: EvaluateConfig, progress: bool = True,
                           on_model: Callable[[MRNetVLAD], None] | None = None) -> dict[str, MethodOutput]:
    """Descriptors of every variant of ``conf.method`` (one encoder pass for model methods)."""
    check_method(conf.method, conf.variants, conf)
    if conf.method in BASELINE_METHODS:
        return {"BR": run_baseline(conf.method, dataset, conf, conf.top_k, progress)}
    t0 = time.perf_counter()
    q, db, extra = model_descriptors(dataset, conf, progress, on_model)
    extra["describe_seconds"] = round(time.perf_counter() - t0, 2)
    return {v: MethodOutput(v, q[v], db[v], extra) for v in conf.variants}


def dataset_names(dataset: Dataset) -> tuple[list[str], list[str]]:
    """Query and database names relative to the folder holding all of the dataset's images
    (Corridor: ``query/0000000.jpg``, ``ref/0000000.jpg``): what predictions store."""
    root = common_folder([*dataset.queries, *dataset.database])
    return relative_names(dataset.queries, root), relative_names(dataset.database, root)


def write_predictions(path: Path, run: VariantRun, dataset: Dataset) -> Path:
    """Per-query top-k indices, similarities, the ground truth used and the images'
    dataset-relative names (``.npz``, atomic)."""
    q_names, db_names = dataset_names(dataset)
    return writer.write_predictions(
        path, run.predictions, run.similarities, positives=dataset.positives,
        db_group_size=dataset.db_group_size, query_names=q_names, database_names=db_names,
    )


def variant_results(run: VariantRun, dataset: Dataset, predictions_file: Path | None, conf: EvaluateConfig, extra: dict,
                    rerank: dict | None = None) -> dict:
    """The results entry of one variant (``predictions_file`` lies beside the results JSON;
    ``rerank``: the re-ranking's fields, see ``pipelines.rerank``)."""
    extra = dict(extra)
    fingerprint = (extra.pop("fingerprints", None) or {}).get(run.variant)
    return writer.variant_entry(
        dataset=dataset.name, variant=run.variant, method=conf.method, recalls=run.recalls,
        intervals=run.intervals, num_queries=dataset.num_queries, num_database=dataset.num_database,
        descriptor_dim=run.dim, index=run.index_info,
        predictions_file=predictions_file.name if predictions_file else None, config={**to_dict(conf), **extra},
        fingerprint=fingerprint, rerank=rerank, pr=run.pr,
        predictions_sha256=writer.file_sha256(predictions_file) if predictions_file else None,
    )


def score_outputs(dataset: Dataset, outputs: dict[str, MethodOutput], conf: EvaluateConfig,
                  predictions_path: Callable[[str], Path] | None = None,
                  reranker: Reranker | None = None) -> tuple[dict[str, dict], dict[str, VariantRun]]:
    """Score each variant's descriptors (or ranking) and write its predictions to
    ``predictions_path(variant)`` when given. Returns the results entries and the runs.
    With ``reranker`` the runs are re-ranked ones; the global run's predictions go beside."""
    entries, runs = {}, {}
    for out in outputs.values():  # before any file is written
        check_loop_closure(conf.loop, dataset, conf.method if out.ranked is not None else None)
    for v, out in outputs.items():
        runs[v] = run = score_variant(dataset, v, out.queries, out.database, conf, out.ranked)
        fields = None
        if reranker is not None:
            runs[v], fields = rerank_variant(reranker, dataset, run, out, conf, predictions_path)
        pred_file = None if predictions_path is None else write_predictions(predictions_path(v), runs[v], dataset)
        entries[v] = variant_results(runs[v], dataset, pred_file, conf, out.info, fields)
        entries[v].update(loop_closure_fields(dataset, v, out.queries, out.database, conf.loop, conf.top_k, conf.bootstrap,
                                              conf.seed, predictions_path, len(outputs) > 1, dataset_names(dataset)))
    return entries, runs


def rerank_variant(reranker: Reranker, dataset: Dataset, run: VariantRun, out: MethodOutput, conf: EvaluateConfig,
                   predictions_path: Callable[[str], Path] | None) -> tuple[VariantRun, dict]:
    """The re-ranked run of ``run`` and its results fields; the global predictions are written
    to ``predictions_path("VARIANT.global")``."""
    q_names, db_names = dataset_names(dataset)
    fingerprint = (out.info.get("fingerprints") or {}).get(run.variant)
    new, fields = reranker.apply(dataset, run, fingerprint, q_names, db_names, conf.bootstrap,
                                 build_model=lambda: model_of_settings(conf, run.variant, fingerprint),
                                 global_descriptors=(out.queries, out.database))
    pred = None
    if predictions_path is not None:
        pred = write_predictions(predictions_path(f"{run.variant}.global"), run, dataset)
        fields["global_predictions_file"] = pred.name
    reranker.global_entries[run.variant] = variant_results(run, dataset, pred, conf, out.info)
    return new, fields


def check_results_name(json_path: Path) -> None:
    """A results file's name ends in ``.json``: its predictions and patch files are named from
    what comes before (``r.json`` -> ``r.BR.predictions.npz``), so ``run.txt`` and ``run.json``
    (or ``run``) overwrote each other's predictions."""
    if json_path.suffix.lower() != ".json" or json_path.stem == ".":  # `.`, `..` and `.json` have no suffix
        example = f", e.g. {json_path.with_name(json_path.name + '.json')}" if json_path.name not in ("", "..") else ""
        raise MRNetVLADError(f"results file {str(json_path)!r}: expected a file name ending in .json (the predictions "
                             f"beside it are named from it){example}")


def predictions_beside(json_path: Path) -> Callable[[str], Path]:
    """``r.json`` -> ``r.<VARIANT>.predictions.npz`` next to it (``+`` written ``_``)."""
    stem = Path(json_path).with_suffix("")
    return lambda v: stem.with_name(f"{stem.name}.{v.replace('+', '_')}.predictions.npz")


def score_and_write(dataset: Dataset, outputs: dict[str, MethodOutput], conf: EvaluateConfig,
                    json_path: Path | None = None, reranker: Reranker | None = None) -> dict:
    """The results document of described ``outputs``; written to ``json_path`` (with the
    predictions beside it) when given. One variant: its entry at the top level; several:
    ``{"variants": {...}, "config": ...}`` (``docs/results.md``)."""
    entries, _ = score_outputs(dataset, outputs, conf, None if json_path is None else predictions_beside(json_path),
                               reranker)
    body = next(iter(entries.values())) if len(entries) == 1 else {"variants": entries, "config": to_dict(conf)}
    if json_path is not None and reranker is not None:  # the global run alone, for `mrnetvlad compare`
        glob = reranker.global_entries
        writer.write_results(global_results_path(json_path),
                             next(iter(glob.values())) if len(glob) == 1 else {"variants": glob, "config": to_dict(conf)})
    return writer.results_document(body) if json_path is None else writer.write_results(json_path, body)


def global_results_path(json_path: Path) -> Path:
    """``r.json`` -> ``r.global.json``: a re-ranked run's global run, as its own results file."""
    json_path = Path(json_path)
    return json_path.with_name(f"{json_path.stem}.global{json_path.suffix or '.json'}")


def main(conf: EvaluateConfig | dict, json_path: Path | None = None, progress: bool = True) -> dict:
    """Evaluate every variant of ``conf`` (an :class:`EvaluateConfig` or a dict of its fields);
    writes ``json_path`` (see :func:`score_and_write`). Returns the results document."""
    conf = from_dict(EvaluateConfig, conf)
    conf.validate()  # here too: a baseline builds no model (build_model checks the rest)
    conf.dataset = absolute_spec(conf.dataset)  # as recorded: recall, plot read it from any folder
    for v in conf.variants:
        check_variant(v)
    parse_resize(conf.resize)
    check_method(conf.method, conf.variants, conf)
    check_loop_closure(conf.loop)
    if json_path is not None:
        check_results_name(Path(json_path))
        check_writable_dir(Path(json_path), "results file")
        # through a symlink: the predictions go beside the file it names, which records them relative to itself
        json_path = write_target(Path(json_path), "results file")
    if conf.checkpoint:  # recorded as the dataset is: readable from another folder
        conf.checkpoint = os.path.abspath(conf.checkpoint)
    reranker = make_reranker(conf, json_path, progress) if conf.rerank else None
    dataset = load_dataset(conf.dataset, radius=conf.radius)
    check_loop_closure(conf.loop, dataset)
    if conf.rerank:  # k counts the entries kept: top_k x db_group_size (Tokyo's 12 crops per place)
        check_k_within(conf.rerank, conf.top_k * dataset.db_group_size)
    read = [*dataset.queries, *dataset.database, *dataset.meta.get("files", []),
            *(str(conf.features).split(",") if conf.features else [])]
    for out, flag in ((json_path, "--json"), (conf.loop.save_similarity, "--save-similarity")):
        if out:  # --save-similarity DS/ground_truth_new.npy replaced the dataset's ground truth
            check_not_input(Path(out), read, flag)
    # the patch files' locks before describing (a feature file's run describes nothing first)
    held = (reranker.writing([n for side in dataset_names(dataset) for n in side], conf.variants)
            if reranker is not None and not conf.features else contextlib.nullcontext())
    with held:
        outputs = (feature_file_descriptors(dataset, conf) if conf.features else
                   method_descriptors(dataset, conf, progress, reranker.keep_model if reranker else None))
        return score_and_write(dataset, outputs, conf, json_path, reranker)


def check_unchanged(paths: list[Path], features: FeatureFile, rows: list[int]) -> None:
    """Refuse descriptors made from files of another size than the images now there (images
    replaced since the extract were scored with their old descriptors: R@1 40.0 against 100.0
    re-described). Sizes only: a copy (new modification times) of the same files is fine."""
    changed = resized_since(features.path, ((features.names[row], path) for path, row in zip(paths, rows, strict=True)),
                            image_file_size)
    if changed:
        _, path, then, now = changed[0]
        folder, side = (features.config or {}).get("folder"), common_folder(paths).resolve()
        if folder and Path(folder) != side and Path(folder) not in side.parents:  # not "changed since": other images
            raise MRNetVLADError(f"feature file {features.path}: holds the images of {folder}, not those of {side} "
                                 f"({len(changed)} differ, e.g. {path}: {now} bytes, {then} there); extract {side}")
        raise MRNetVLADError(f"feature file {features.path}: {len(changed)} of its descriptors were made from files that "
                             f"changed since (e.g. {path}: {then} bytes then, {now} now); extract them again")


def match_names(paths: list[Path], features: FeatureFile, side: str, root: Path | None = None,
                real_root: Path | None = None) -> list[int]:
    """The row of ``features`` holding each of ``paths`` (one side of a dataset).

    Names are tried in this order, the first rule that finds every image of the side wins:
    the file's prefix (``extract --prefix``) + the image's path relative to the folder holding
    all images of its side (what ``extract SIDE_FOLDER --prefix P`` names it), then prefix +
    the path relative to ``root`` (the folder of all the dataset's images: what ``extract
    ROOT`` names it, e.g. ``query/0001.jpg``), as given and with symlinks resolved (``real_root``). Otherwise each
    image is looked up by the one name that is, or ends in ``/`` +, its path relative to ``root``
    (a file of a parent folder: ``ds/query/0001.jpg``), else its side-relative path.
    """
    index = {n: i for i, n in enumerate(features.names)}
    rel = relative_names(paths)
    rules = [[features.prefix + r for r in rel]]
    under_root = []
    if root is not None:
        under_root = relative_names([os.path.realpath(p) for p in paths], real_root or os.path.realpath(root))
        rules += [[features.prefix + r for r in relative_names(paths, root)], [features.prefix + r for r in under_root]]
    for names in rules:
        rows = [index.get(n) for n in names]
        if None not in rows:
            return [int(r) for r in rows]
    by_tail: dict[str, set[int]] = {}
    for i, n in enumerate(features.names):
        parts = n.split("/")
        for k in range(len(parts)):
            by_tail.setdefault("/".join(parts[k:]), set()).add(i)
    hits = []
    for j in range(len(paths)):  # the path under the dataset's folder first, then the side-relative one
        tried = [sorted(by_tail.get(c, ())) for c in (*under_root[j:j + 1], rel[j])]
        hits.append(next((h for h in tried if len(h) == 1), tried[-1]))
    bad = next((j for j, h in enumerate(hits) if len(h) != 1), None)
    if bad is not None:
        what = "has no descriptor named" if not hits[bad] else "has several descriptors ending in"
        raise MRNetVLADError(
            f"feature file {features.path}: {what} {rules[0][bad]!r} ({side} image {paths[bad]}; its names look like "
            f"{features.names[0]!r}); extract the {side} folder of the dataset"
        )
    return [h[0] for h in hits]


def check_sides(dataset: Dataset, qf: FeatureFile, dbf: FeatureFile) -> None:
    """Refuse files given for the wrong side: a file extracted from the dataset's query folder
    given as its database (or both files of one side) was matched by name (``query/`` +
    ``0000000.jpg`` is also what ``ref/0000000.jpg`` looks like with that prefix) and scored
    R@1 100. A file of the whole dataset serves both sides; a file whose folder is neither
    (the dataset was moved since) is matched by name as before."""
    sides = {"query": common_folder(dataset.queries).resolve(), "database": common_folder(dataset.database).resolve()}
    for side, other, f in (("query", "database", qf), ("database", "query", dbf)):
        folder = (f.config or {}).get("folder")
        if not folder:
            continue  # files older than the `folder` key
        folder = Path(folder)
        if folder != sides[other] and folder not in sides[other].parents:
            continue
        if folder == sides[side] or folder in sides[side].parents:
            continue  # holds both sides' folders
        raise MRNetVLADError(f"feature file {f.path}: holds the images of {folder} (the dataset's {other} side), given "
                             f"as its {side} descriptors ({sides[side]}); give --features QUERIES.h5,DATABASE.h5, "
                             "in that order")


def feature_file_descriptors(dataset: Dataset, conf: EvaluateConfig) -> dict[str, MethodOutput]:
    """The descriptors of ``conf.features`` ("Q.h5,DB.h5") for the dataset's queries and
    database, refused unless both files carry the same model fingerprint."""
    parts = [p.strip() for p in str(conf.features).split(",")]
    if len(parts) != 2 or not all(parts):
        raise MRNetVLADError(f"features {conf.features!r}: expected QUERIES.h5,DATABASE.h5")
    qf, dbf = load_feature_pair(*parts)
    variant = str((dbf.config or {}).get("variant", "BR"))
    check_variant(variant)
    if conf.variants not in (EvaluateConfig().variants, [variant]):
        raise UnusedSetting("variant", f"feature file {dbf.path} holds {variant} descriptors",
                            " ".join("--variant " + v for v in conf.variants))
    check_sides(dataset, qf, dbf)
    root = common_folder([*dataset.queries, *dataset.database])
    real_root = common_folder([os.path.realpath(p) for p in [*dataset.queries, *dataset.database]])  # symlinks resolved
    q_rows = match_names(dataset.queries, qf, "query", root, real_root)
    db_rows = match_names(dataset.database, dbf, "database", root, real_root)
    check_unchanged(dataset.queries, qf, q_rows)
    check_unchanged(dataset.database, dbf, db_rows)
    q, db = qf.descriptors[q_rows], dbf.descriptors[db_rows]
    model = (dbf.config or {}).get("model") or {}
    info = {"features": [str(Path(p).resolve()) for p in parts], "model": model or None, "vocabulary": (dbf.config or {}).get("vocabulary"),
            "precision": dbf.precision, "fingerprints": {variant: dbf.fingerprint},
            # the settings the files were made with, not this command's defaults (nothing was described here)
            "weights": model.get("weights"), "checkpoint": (dbf.config or {}).get("checkpoint"),
            "backbone": model.get("backbone"), "scales": model.get("scales"),
            "resize": format_resize(model.get("resize"))}
    if qf.precision != dbf.precision:  # allowed and said (load_feature_pair); recorded
        info["query_precision"] = qf.precision
    conf.variants = [variant]
    return {variant: MethodOutput(variant, q, db, info)}
