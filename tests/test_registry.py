"""load_dataset: spec forms, named datasets, and the errors users see."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from mrnetvlad.data.registry import SPEC_FORMS, list_datasets, load_dataset
from mrnetvlad.errors import MRNetVLADError


def _img(path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.zeros((4, 4, 3), dtype=np.uint8)).save(path)


def _vprbench(root, n=3):
    for i in range(n):
        _img(root / "query" / f"{i}.jpg")
        _img(root / "ref" / f"{i}.jpg")
    gt = np.empty((n, 2), dtype=object)
    for i in range(n):
        gt[i, 0], gt[i, 1] = i, [i]
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)


def test_vprbench_and_traverses_specs(tmp_path):
    _vprbench(tmp_path / "v")
    ds = load_dataset(f"vprbench:{tmp_path / 'v'}")
    assert ds.num_queries == 3 and [list(p) for p in ds.positives] == [[0], [1], [2]]
    for side in ("a", "b"):
        for i in range(4):
            _img(tmp_path / side / f"{i}.png")
    ds = load_dataset(f"traverses:{tmp_path / 'a'},{tmp_path / 'b'},2")
    assert list(ds.positives[0]) == [0, 1, 2]
    ds = load_dataset(f"traverses:{tmp_path / 'a'},{tmp_path / 'b'}")
    assert list(ds.positives[0]) == [0, 1]  # default tolerance 1
    with pytest.raises(MRNetVLADError, match="tolerance 'x' is not an integer"):
        load_dataset(f"traverses:{tmp_path / 'a'},{tmp_path / 'b'},x")


def test_csv_utm_patchnetvlad_specs(tmp_path):
    _img(tmp_path / "q.jpg")
    _img(tmp_path / "d.jpg")
    (tmp_path / "q.csv").write_text("q.jpg,0,0\n")
    (tmp_path / "d.csv").write_text("d.jpg,30,0\n")
    assert list(load_dataset(f"csv:{tmp_path / 'q.csv'},{tmp_path / 'd.csv'}").positives[0]) == []
    ds = load_dataset(f"csv:{tmp_path / 'q.csv'},{tmp_path / 'd.csv'}", radius=31)
    assert list(ds.positives[0]) == [0]
    _img(tmp_path / "uq" / "@10@10@x@.jpg")
    _img(tmp_path / "ud" / "@12@10@x@.jpg")
    assert list(load_dataset(f"utm:{tmp_path / 'uq'},{tmp_path / 'ud'}").positives[0]) == [0]
    (tmp_path / "ql.txt").write_text("q.jpg\n")
    (tmp_path / "dl.txt").write_text("d.jpg\n")
    np.savez(tmp_path / "gt.npz", utmQ=np.zeros((1, 2)), utmDb=np.ones((1, 2)), posDistThr=np.int64(5))
    ds = load_dataset(f"patchnetvlad:{tmp_path / 'ql.txt'},{tmp_path / 'dl.txt'},{tmp_path / 'gt.npz'},{tmp_path}")
    assert list(ds.positives[0]) == [0] and ds.radius == 5.0


def test_bad_specs_name_the_valid_forms(tmp_path):
    with pytest.raises(MRNetVLADError) as exc:
        load_dataset("nosuchthing")
    msg = str(exc.value)
    assert all(form in msg for form in SPEC_FORMS) and "corridor" in msg
    with pytest.raises(MRNetVLADError, match="expected csv:QUERY_CSV,DB_CSV"):
        load_dataset("csv:onlyone.csv")
    with pytest.raises(MRNetVLADError, match="expected patchnetvlad:"):
        load_dataset("patchnetvlad:a,b")


def test_named_dataset_missing_says_where_and_how(tmp_path, monkeypatch):
    with pytest.raises(MRNetVLADError) as exc:
        load_dataset("pitts30k-test", data_root=tmp_path)
    msg = str(exc.value)
    assert str(tmp_path / "pittsburgh" / "datasets" / "pitts30k_test.mat") in msg
    assert "to obtain it" in msg and "NetVLAD" in msg
    with pytest.raises(MRNetVLADError, match="tokyo247.mat"):
        load_dataset("tokyo247", data_root=tmp_path)
    monkeypatch.delenv("MRNETVLAD_DATA", raising=False)
    with pytest.raises(MRNetVLADError, match="MRNETVLAD_DATA"):
        load_dataset("corridor")


def test_named_dataset_under_data_root(tmp_path):
    _vprbench(tmp_path / "corridor", n=2)
    ds = load_dataset("corridor", data_root=tmp_path)
    assert ds.name == "corridor" and ds.num_queries == 2


def test_list_datasets():
    names = list_datasets()
    for n in ("corridor", "nordland64", "pitts30k-test", "pitts250k-test", "tokyo247"):
        assert n in names and names[n]


@pytest.mark.realdata
def test_real_named_datasets(data_dir):
    c = load_dataset("corridor", data_root=data_dir)
    assert (c.num_queries, c.num_database) == (111, 111)
    n = load_dataset("nordland64")  # via $MRNETVLAD_DATA
    assert (n.num_queries, n.num_database) == (3576, 3576)
    assert n.queries[0].parent.name == "winter" and n.database[0].parent.name == "summer"
    assert list(n.positives[10]) == [9, 10, 11]
