"""Settings a run could not use are refused before any work: no k-means, no image described.

The index name, its parameters and (approximate indexes) faiss's own factory string were once
checked only when the search ran, after every image had been described; counts out of range
(``--top-k 0``, ``--batch-size 0``, a negative seed) failed late or with a traceback, and a
radius was dropped where the dataset's ground truth is given.
"""

from __future__ import annotations

import re

import pytest

import mrnetvlad.pipelines.demo as demo_mod
import mrnetvlad.pipelines.evaluate as evaluate_mod
import mrnetvlad.pipelines.maps as maps_mod
import mrnetvlad.pipelines.methods as methods_mod
import mrnetvlad.pipelines.rank as rank_mod
import mrnetvlad.pipelines.table as table_mod
from conftest import write_scene_traverses
from mrnetvlad.data.registry import load_dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.retrieval.search import check_index

TINY = {"weights": "random", "resize": "64x64", "scales": "1", "num_clusters": 4}
BAD = [  # (index, index_params, what the one line says)
    ("flat", {"nprobe": 4}, "exact search takes no nprobe"),
    ("ivfpq", {"m": 7}, "m=7 must divide the descriptor dimension"),
    ("NotAFaissIndex", {}, "faiss cannot build 'NotAFaissIndex'"),
    ("HNSW8", {"nprobe": 4}, "nprobe applies only to an IVF index"),
    # trained on the database, too small for them: failed after every image was described
    ("ivfpq-refine", {}, "256-D PCA sketch is trained on the database"),
    ("ivfpq", {"nbits": 8}, "256-centroid PQ code books are trained on the database"),
]


@pytest.fixture(scope="module")
def traverses(tmp_path_factory):
    root = tmp_path_factory.mktemp("traverses")
    write_scene_traverses(root, 4)
    return root


def _no_work(*args, **kwargs):
    raise AssertionError("work started before the index was checked")


def test_check_index_builds_the_empty_faiss_index():
    assert check_index("ivfpq", 2000, 64)["factory"].startswith("IVF51,")
    assert check_index("flat", 10, 4)["factory"] == "Flat"
    for index, params, said in BAD:
        with pytest.raises(MRNetVLADError, match=said):
            check_index(index, 100, 512, params)


@pytest.mark.parametrize("index,params,said", BAD)
def test_evaluate_refuses_the_index_before_kmeans(traverses, monkeypatch, index, params, said):
    monkeypatch.setattr(evaluate_mod, "ensure_vocabulary", _no_work)
    monkeypatch.setattr(evaluate_mod, "describe_paths", _no_work)
    conf = {"dataset": f"traverses:{traverses / 'q'},{traverses / 'db'},0", "index": index, "index_params": params,
            "bootstrap": 0, **{k: v for k, v in TINY.items() if k != "num_clusters"}}
    with pytest.raises(MRNetVLADError, match=said):
        evaluate_mod.main(conf, progress=False)


def test_baseline_refuses_the_index_before_reading_images(traverses, monkeypatch):
    monkeypatch.setattr(methods_mod, "load_arrays", _no_work)
    conf = {"dataset": f"traverses:{traverses / 'q'},{traverses / 'db'},0", "method": "hog", "resize": "64x64",
            "index": "ivfpq", "index_params": {"m": 7}, "bootstrap": 0}
    with pytest.raises(MRNetVLADError, match="m=7 must divide"):
        evaluate_mod.main(conf, progress=False)


def test_rank_and_map_build_refuse_the_index_before_kmeans(traverses, tmp_path, monkeypatch):
    monkeypatch.setattr(rank_mod, "ensure_vocabulary", _no_work)
    monkeypatch.setattr(maps_mod, "ensure_vocabulary", _no_work)
    rank_conf = {k: v for k, v in TINY.items() if k != "num_clusters"} | {"index": "flat", "index_params": {"nprobe": 4}}
    with pytest.raises(MRNetVLADError, match="exact search takes no nprobe"):
        rank_mod.main(rank_conf, traverses / "q", traverses / "db", tmp_path / "new" / "ranked", progress=False)
    with pytest.raises(MRNetVLADError, match="faiss cannot build 'NotAFaissIndex'"):
        maps_mod.build(TINY | {"index": "NotAFaissIndex"}, traverses / "db", tmp_path / "maps" / "map", progress=False)
    assert list(tmp_path.iterdir()) == []  # the output folders, once made by the writable check, are not left empty


COUNTS = [  # (settings, the one line)
    ({"top_k": 0}, "top_k: expected >= 1, got 0"),
    ({"bootstrap": -1}, "bootstrap: expected >= 0, got -1"),  # was: no intervals, silently
    ({"batch_size": 0}, "batch_size: expected >= 1, got 0"),  # was: a traceback (range step 0)
    ({"seed": -1}, "seed: expected >= 0, got -1"),  # was: numpy's traceback
    ({"cluster": {"seed": -1}}, "cluster.seed: expected >= 0, got -1"),
    ({"radius": -1}, "radius: expected >= 0"),
    ({"radius": 2.5, "tolerance": None}, "tolerance is in frames; expected an integer, got 2.5"),  # was: cut to 2
    ({"radius": 3}, "sets the tolerance (0 frames), so --radius 3 is not used"),  # was: dropped
]


@pytest.mark.parametrize("settings,said", COUNTS)
def test_evaluate_refuses_counts_and_radius_before_work(traverses, monkeypatch, settings, said):
    monkeypatch.setattr(evaluate_mod, "ensure_vocabulary", _no_work)
    settings = dict(settings)
    tolerance = settings.pop("tolerance", 0)  # in the spec; None: left to --radius
    conf = {"dataset": f"traverses:{traverses / 'q'},{traverses / 'db'}" + ("" if tolerance is None else f",{tolerance}"),
            "bootstrap": 0, **{k: v for k, v in TINY.items() if k != "num_clusters"}, **settings}
    with pytest.raises(MRNetVLADError, match=re.escape(said)):
        evaluate_mod.main(conf, progress=False)


def test_radius_where_the_ground_truth_is_given_is_refused(traverses, tmp_path):
    (tmp_path / "bench").mkdir()
    with pytest.raises(MRNetVLADError, match=r"radius: dataset format 'vprbench' has its ground truth given, so "
                                             r"--radius 5 is not used"):
        load_dataset(f"vprbench:{tmp_path / 'bench'}", radius=5)
    assert load_dataset(f"traverses:{traverses / 'q'},{traverses / 'db'}", radius=2).positives[0].tolist() == [0, 1, 2]


def test_rank_demo_and_table_refuse_counts_before_work(traverses, tmp_path, monkeypatch):
    monkeypatch.setattr(rank_mod, "ensure_vocabulary", _no_work)
    rank_conf = {k: v for k, v in TINY.items() if k != "num_clusters"}
    for bad, said in (({"top_k": 0}, "top_k: expected >= 1"), ({"grid_queries": -1}, "grid_queries: expected >= 0")):
        with pytest.raises(MRNetVLADError, match=said):
            rank_mod.main(rank_conf | bad, traverses / "q", traverses / "db", tmp_path / "ranked", progress=False)
    with pytest.raises(MRNetVLADError, match="batch_size: expected >= 1, got 0"):
        demo_mod.main({"batch_size": 0}, out=tmp_path / "demo", progress=False)
    with pytest.raises(MRNetVLADError, match="bootstrap: expected >= 0, got -1"):
        table_mod.main({"bootstrap": -1, "datasets": ["corridor"]}, tmp_path / "table", progress=False)
    made = [p.relative_to(tmp_path).as_posix() for p in tmp_path.rglob("*")]
    assert made == [], made  # nothing half-written, no empty output folder


def test_map_build_refuses_threshold_and_dtype_before_kmeans(traverses, tmp_path, monkeypatch):
    monkeypatch.setattr(maps_mod, "ensure_vocabulary", _no_work)  # the threshold was checked after describing
    for bad, said in (({"threshold": 2}, "threshold: expected a cosine similarity in [-1, 1], got 2"),
                      ({"dtype": "float8"}, "dtype: expected one of")):
        with pytest.raises(MRNetVLADError, match=re.escape(said)):
            maps_mod.build(TINY | bad, traverses / "db", tmp_path / "map", progress=False)
    assert not (tmp_path / "map").exists()


def test_map_add_and_query_refuse_a_batch_of_zero(traverses, tmp_path):
    """They crashed with "range() arg 3 must not be zero"; describe_paths refuses it too."""
    from mrnetvlad.describe import describe_paths
    from mrnetvlad.pipelines.common import make_model

    m = maps_mod.build(TINY, traverses / "db", tmp_path / "map", progress=False)
    new = traverses / "q" / "00.png"
    for call in (lambda: maps_mod.add({"batch_size": 0}, m.root, [new]),
                 lambda: maps_mod.query({"batch_size": 0}, m.root, [new]),
                 lambda: describe_paths(make_model("random", None, "1", "64x64"), [new], batch_size=0)):
        with pytest.raises(MRNetVLADError, match="batch_size: expected >= 1, got 0"):
            call()
    assert maps_mod.open_map(m.root).count == 4
