"""``mrnetvlad table`` and ``evaluate --method`` on a tiny real set."""

from __future__ import annotations

import json

import pytest

from mrnetvlad.cli.main import main as cli
from mrnetvlad.evaluation.reader import load_all_results
from mrnetvlad.models.precision import resolve_precision
from mrnetvlad.pipelines.table import TableConfig, format_markdown, main


def test_markdown_marks_best_and_second():
    cells = {"d": {
        "A": {"recalls": {"1": 0.5, "5": 0.9, "20": 1.0}, "intervals": {"1": [0.4, 0.6]}, "descriptor_dim": 8, "describe_seconds": 1.0, "num_queries": 4, "num_database": 4},
        "B": {"recalls": {"1": 0.7, "5": 0.8, "20": 1.0}, "intervals": {"1": [0.6, 0.8]}, "descriptor_dim": 8, "describe_seconds": 1.0, "num_queries": 4, "num_database": 4},
        "C": {"recalls": {"1": 0.1, "5": 0.2, "20": 0.3}, "intervals": {}, "descriptor_dim": 8, "describe_seconds": 1.0, "num_queries": 4, "num_database": 4},
    }}
    md = format_markdown(cells, TableConfig(datasets=["d"]), ["A", "B", "C"])
    row_a = next(line for line in md.splitlines() if line.startswith("| A "))
    row_b = next(line for line in md.splitlines() if line.startswith("| B "))
    assert "*50.0*" in row_a and "**90.0**" in row_a and "**70.0**" in row_b and "*80.0*" in row_b
    assert "**100.0**" in row_a and "**100.0**" in row_b  # ties share the mark
    # a dimension that differs between datasets (DenseVLAD's follows the database) is shown per dataset
    cells["e"] = {lb: {**c, "descriptor_dim": 8 if lb != "C" else 5} for lb, c in cells["d"].items()}
    md = format_markdown(cells, TableConfig(datasets=["d", "e"]), ["A", "B", "C"])
    assert "| A | 8 |" in md and "| C | 8 / 5 |" in md
    cells["f"] = {"C": {**cells["e"]["C"], "descriptor_dim": 3}}  # A and B not run on f: its place says so
    md = format_markdown(cells, TableConfig(datasets=["d", "e", "f"]), ["A", "B", "C"])
    assert "| A | 8 |" in md and "| C | 8 / 5 / 3 |" in md
    cells["f"] = {"B": cells["d"]["B"]}
    cells["d"].pop("B")
    assert "| B | – / 8 / 8 |" not in (md := format_markdown(cells, TableConfig(datasets=["d", "e", "f"]), ["A", "B", "C"]))
    assert "| B | 8 |" in md


@pytest.mark.realdata
def test_table_writes_every_cell(data_dir, tmp_path, monkeypatch):
    """HOG and random-weights NetVLAD/MR-NetVLAD on a subsampled Corridor: every cell present."""
    monkeypatch.setenv("MRNETVLAD_DATA", str(data_dir))
    conf = TableConfig(datasets=["corridor"], methods=["hog", "netvlad", "mrnetvlad"], weights="random",
                       resize={"corridor": "240x180"}, subsample={"corridor": 8}, bootstrap=50, precision="auto")
    cells = main(conf, tmp_path, progress=False)
    labels = {"HOG", "NetVLAD (NV)", "NV + SPC", "MR-NetVLAD BR", "MR-NetVLAD BR + SPC", "MR-NetVLAD BR + MLR"}
    assert set(cells["corridor"]) == labels
    md = (tmp_path / "table.md").read_text()
    for label in labels:
        assert f"| {label} |" in md
    assert "paper corridor R@1/R@5" in md and "82.9 / 98.2" in md
    png = tmp_path / "table.png"
    assert png.read_bytes()[:4] == b"\x89PNG" and png.stat().st_size > 5000
    data = json.loads((tmp_path / "table.json").read_text())
    assert data["cells"]["corridor"]["HOG"]["num_queries"] == 14
    # each cell names the precision its method ran in: HOG has no encoder, the model methods auto's choice
    assert data["cells"]["corridor"]["HOG"]["config"]["precision"] == "fp32"
    assert data["cells"]["corridor"]["MR-NetVLAD BR"]["config"]["precision"] == resolve_precision("auto")
    # a model's cells name it, as evaluate's results do (they were null); HOG is no mrnetvlad model
    assert len(data["cells"]["corridor"]["MR-NetVLAD BR"]["fingerprint"]) == 16
    assert data["cells"]["corridor"]["HOG"]["fingerprint"] is None
    assert (data["format"], data["version"]) == ("mrnetvlad-results", 1)
    runs = {r.label: r for r in load_all_results(tmp_path / "table.json")}
    assert runs["table corridor/HOG"].recalls == cells["corridor"]["HOG"]["recalls"]
    # a second run reuses the cached descriptors and gives the same numbers
    again = main(conf, tmp_path, progress=False)
    assert again["corridor"]["HOG"]["recalls"] == cells["corridor"]["HOG"]["recalls"]


@pytest.mark.realdata
def test_evaluate_method_hog_beats_random(data_dir, tmp_path, capsys):
    code = cli(["evaluate", "--dataset", f"vprbench:{data_dir / 'corridor'}", "--method", "hog",
                "--json", str(tmp_path / "hog.json"), "--bootstrap", "50"])
    assert code == 0
    res = json.loads((tmp_path / "hog.json").read_text())
    assert res["method"] == "hog" and res["recalls"]["1"] > 0.3  # random ranking: ~0.045
    assert (res["format"], res["version"]) == ("mrnetvlad-results", 1)


@pytest.mark.parametrize("argv,msg", [
    (["--method", "alexnet"], "Caffe weights"),
    (["--method", "netvlad", "--variant", "BR+MLR"], "L=1"),
    (["--method", "hog", "--variant", "BR+SPC"], "no descriptor variants"),
    (["--method", "nope"], "unknown 'nope'"),
])
def test_method_errors(tmp_path, capsys, argv, msg):
    code = cli(["evaluate", "--dataset", "vprbench:" + str(tmp_path), *argv])
    assert code == 2 and msg in capsys.readouterr().err


@pytest.mark.parametrize("conf,msg", [
    ({"precision": "int8"}, r"BR\+SPC is not exported to int8"),  # the API too; the CLI's choices refuse it
    ({"methods": ["hog", "gem"], "checkpoint": "ck.pth", "precision": "bf16", "weights": "random"}, "holds its encoder"),
])
def test_table_refuses_before_any_method_runs(tmp_path, conf, msg):
    from mrnetvlad.errors import MRNetVLADError

    with pytest.raises(MRNetVLADError, match=msg):
        main(conf, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_the_cache_key_holds_the_implementation(request):
    """A baseline registered again under its name (other class, other defaults) reused the old
    one's cached descriptors and printed its numbers."""
    import dataclasses

    from mrnetvlad.baselines import BASELINES, register_method
    from mrnetvlad.baselines.hog import HOGMethod
    from mrnetvlad.pipelines.table import implementation

    saved = dict(BASELINES)
    request.addfinalizer(lambda: (BASELINES.clear(), BASELINES.update(saved)))
    before = implementation("hog", None)
    assert "HOGMethod" in before and implementation("mrnetvlad", None).endswith("vgg16:VGG16")

    @dataclasses.dataclass
    class Coarser(HOGMethod.config_class):
        cell_size: int = 64

    class MyHOG(HOGMethod):
        config_class = Coarser

    register_method("hog", MyHOG, "HOG")
    assert implementation("hog", None) != before
