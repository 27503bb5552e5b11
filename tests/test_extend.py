"""The docs/extend recipes, followed literally: each recipe's new file and registration line are
taken from the markdown, written to a temporary module and registered, then used."""

from __future__ import annotations

import importlib
import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from mrnetvlad.cli.main import build_parser, main
from mrnetvlad.errors import MRNetVLADError

DOCS = Path(__file__).resolve().parents[1] / "docs" / "extend"


def recipe(name: str) -> tuple[str, str, str]:
    """(module stem, new file source, registration line) of ``docs/extend/NAME.md``."""
    text = (DOCS / f"{name}.md").read_text()
    blocks = re.findall(r"```python\n(.*?)```", text, flags=re.S)
    stem = Path(re.search(r"`src/mrnetvlad/[\w/]+/(\w+)\.py`", text).group(1)).stem
    return stem, blocks[0], blocks[1].strip()


def follow(name: str, tmp_path: Path, monkeypatch, request, registry: dict, **names) -> object:
    """Write the recipe's file as a module, run its registration line; undone after the test."""
    stem, source, line = recipe(name)
    saved = dict(registry)
    request.addfinalizer(lambda: (registry.clear(), registry.update(saved)))
    (tmp_path / f"{stem}.py").write_text(source)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.delitem(sys.modules, stem, raising=False)
    module = importlib.import_module(stem)
    namespace = {**names, **vars(module)}
    exec(line.replace(f"mrnetvlad.{_package(name)}.{stem}", stem), namespace)
    return module


def _package(name: str) -> str:
    return {"dataset": "data", "baseline": "baselines", "index": "retrieval"}[name]


def _png(path: Path, colour: tuple[int, int, int], size=(32, 24)) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(sum(colour))
    img = np.clip(np.array(colour)[None, None] + rng.integers(-3, 4, (size[1], size[0], 3)), 0, 255)
    Image.fromarray(img.astype(np.uint8)).save(path)
    return path


def test_dataset_recipe(tmp_path, monkeypatch, request):
    from mrnetvlad.data.registry import DATASET_FORMATS, load_dataset, register_format

    follow("dataset", tmp_path, monkeypatch, request, DATASET_FORMATS, register_format=register_format)
    for i in range(3):
        _png(tmp_path / "img" / f"q{i}.png", (80 * i, 0, 0))
        _png(tmp_path / "img" / f"d{i}.png", (80 * i, 0, 0))
    places = tmp_path / "places.txt"
    places.write_text("".join(f"img/q{i}.png img/d{i}.png\n" for i in range(3)))
    ds = load_dataset(f"toy:{places}")
    assert (ds.num_queries, ds.num_database) == (3, 3)
    assert [p.tolist() for p in ds.positives] == [[0], [1], [2]]
    assert ds.queries[2] == tmp_path / "img" / "q2.png"
    with pytest.raises(MRNetVLADError, match="expected toy:FILE"):
        load_dataset(f"toy:{places},extra")
    with pytest.raises(MRNetVLADError, match="no such file"):
        load_dataset(f"toy:{tmp_path / 'missing.txt'}")
    with pytest.raises(MRNetVLADError, match="--radius 5 is not used"):  # it was recorded, and ignored
        load_dataset(f"toy:{places}", radius=5)
    from mrnetvlad.data.dataset import Dataset

    def takes_radius(path: str, radius: float | None = None) -> Dataset:  # takes it, uses it not
        return Dataset("t", [tmp_path / "img" / "q0.png"], [tmp_path / "img" / "d0.png"], [np.array([0])])

    register_format("toyr", "toyr:FILE", takes_radius)
    assert load_dataset(f"toyr:{places}").num_queries == 1
    with pytest.raises(MRNetVLADError, match=r"reader made its ground truth with radius None .*--radius 5 is not used"):
        load_dataset(f"toyr:{places}", radius=5)
    evaluate = next(a for a in build_parser()._actions if a.dest == "command").choices["evaluate"]
    assert "toy:FILE" in evaluate.format_help()


def test_dataset_reader_output_is_checked(tmp_path):
    from mrnetvlad.data.registry import DATASET_FORMATS, load_dataset, register_format

    saved = dict(DATASET_FORMATS)
    try:
        register_format("notads", "notads:FILE", lambda path: {"queries": [path]})
        with pytest.raises(MRNetVLADError, match="dataset format 'notads': its reader returned dict"):
            load_dataset("notads:x")

        def beyond(path):
            from mrnetvlad.data.dataset import Dataset

            ds = Dataset("b", [Path(path)], [Path(path)], [np.array([0])])
            ds.positives = [np.array([3])]  # changed after construction: must still be caught
            return ds

        register_format("beyond", "beyond:FILE", beyond)
        with pytest.raises(MRNetVLADError, match="names database index 3, expected 0..0"):
            load_dataset("beyond:x")
    finally:
        DATASET_FORMATS.clear()
        DATASET_FORMATS.update(saved)


def test_baseline_recipe(tmp_path, monkeypatch, request, capsys):
    from mrnetvlad.baselines import BASELINES, get_method, register_method
    from mrnetvlad.pipelines.methods import method_names, table_rows

    module = follow("baseline", tmp_path, monkeypatch, request, BASELINES, register_method=register_method)
    assert "gridcolour" in method_names()
    assert ("gridcolour", "BR", "Grid colour") in table_rows()
    assert get_method("gridcolour", {"grid": 2}).describe([np.zeros((8, 8, 3), np.uint8)]).shape == (1, 12)
    for conf, msg in (({"grid": 0}, "grid expected >= 1"), ({"grid": "2"}, "grid: expected a number")):
        with pytest.raises(MRNetVLADError, match=msg):  # a ZeroDivisionError and a TypeError before
            get_method("gridcolour", conf)
    colours = [(200, 20, 20), (20, 200, 20), (20, 20, 200), (200, 200, 20)]
    data = tmp_path / "vpr"
    for i, c in enumerate(colours):
        _png(data / "query" / f"{i}.png", c)
        _png(data / "ref" / f"{i}.png", tuple(v + 5 for v in c))
    gt = np.empty((4, 2), dtype=object)
    for i in range(4):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(data / "ground_truth_new.npy", gt, allow_pickle=True)
    out = tmp_path / "run.json"
    code = main(["evaluate", "--dataset", f"vprbench:{data}", "--method", "gridcolour", "--resize", "32x24",
                 "--json", str(out), "--bootstrap", "0"])
    assert code == 0, capsys.readouterr().err
    res = json.loads(out.read_text())
    assert res["method"] == "gridcolour" and res["descriptor_dim"] == 48
    assert res["recalls"]["1"] == 1.0  # each query's colour is its reference's
    evaluate = next(a for a in build_parser()._actions if a.dest == "command").choices["evaluate"]
    assert "gridcolour (mean RGB of a 4x4 grid)" in " ".join(evaluate.format_help().split())

    class Float64(module.GridColourMethod):
        name = "float64"

        def describe(self, images):
            return np.zeros((len(images), self.dim))

    with pytest.raises(MRNetVLADError, match="float64: describe returned dtype float64, expected float32"):
        Float64().describe([np.zeros((8, 8, 3), np.uint8)])

    class WrongRows(module.GridColourMethod):
        name = "rows"

        def describe(self, images):
            return np.zeros((len(images) + 1, self.dim), np.float32)

    with pytest.raises(MRNetVLADError, match=r"rows: describe returned shape \(2, 48\), expected \(1, 48\)"):
        WrongRows().describe([np.zeros((8, 8, 3), np.uint8)])

    class NaNs(module.GridColourMethod):
        name = "nans"

        def describe(self, images):
            return np.full((len(images), self.dim), np.nan, np.float32)

    with pytest.raises(MRNetVLADError, match="nans: describe returned NaN or inf"):
        NaNs().fit_describe([np.zeros((8, 8, 3), np.uint8)])


def test_index_recipe(tmp_path, monkeypatch, request):
    from mrnetvlad.retrieval.search import INDEX_TYPES, register_index, search, search_with_info

    follow("index", tmp_path, monkeypatch, request, INDEX_TYPES, register_index=register_index)
    rng = np.random.default_rng(0)
    db = rng.standard_normal((300, 32)).astype(np.float32)
    queries = db[:25] + 0.01 * rng.standard_normal((25, 32)).astype(np.float32)
    _, exact = search(db, queries, 5)
    _, idx, cfg = search_with_info(db, queries, 5, index="sq8")
    assert cfg["factory"] == "SQ8" and cfg["index"] == "sq8"
    assert np.array_equal(idx[:, 0], exact[:, 0])
    _, _, cfg4 = search_with_info(db, queries, 5, index="sq8", index_params={"bits": 4})
    assert cfg4["factory"] == "SQ4"
    with pytest.raises(MRNetVLADError, match="bits=5, expected 4, 6 or 8"):
        search(db, queries, 5, index="sq8", index_params={"bits": 5})
    with pytest.raises(MRNetVLADError, match=r"index 'sq8': unknown parameter\(s\) colour"):
        search(db, queries, 5, index="sq8", index_params={"colour": 1})
    with pytest.raises(MRNetVLADError, match=r"index 'sq8': its plan \(SQ8\) sets none, so --index-param nprobe=4 "
                                             "is not used"):  # it ran without, recorded as asked
        search(db, queries, 5, index="sq8", index_params={"nprobe": 4})
    evaluate = next(a for a in build_parser()._actions if a.dest == "command").choices["evaluate"]
    assert "sq8 (scalar-quantised vectors" in " ".join(evaluate.format_help().split())


def test_index_plan_is_checked():
    from mrnetvlad.retrieval.indexes import IndexPlan
    from mrnetvlad.retrieval.search import INDEX_TYPES, register_index, resolve_index_config

    saved = dict(INDEX_TYPES)
    try:
        register_index(lambda n, d, params, nprobe=None, k_factor=None: "SQ8", "text")
        with pytest.raises(MRNetVLADError, match="index 'text': its index type returned str, expected an IndexPlan"):
            resolve_index_config("text", 100, 8)
        register_index(lambda n, d, params, nprobe=None, k_factor=None: IndexPlan("IVF4,Flat", nprobe=0), "noprobe")
        with pytest.raises(MRNetVLADError, match="index 'noprobe': nprobe=0, expected an integer >= 1"):
            resolve_index_config("noprobe", 100, 8)
    finally:
        INDEX_TYPES.clear()
        INDEX_TYPES.update(saved)
