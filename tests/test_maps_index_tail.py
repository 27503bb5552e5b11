"""A compressed map's add does not rewrite its index file each time (``maps.index``).

Adding one image to a 50,000-image ``ivfpq-refine`` map wrote its whole 486 MB index file (about
a second beyond describing the image, growing with the map); the file is now rewritten only when
the rows it lacks pass a share of the map, and opening the map adds them from the committed
descriptors. The reopened map must answer exactly as the live one did.
"""

from __future__ import annotations

import json
import sqlite3

import numpy as np
import pytest

import mrnetvlad.maps.index as map_index
from mrnetvlad.cli.main import main
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.maps import store
from mrnetvlad.maps.build import create_map
from mrnetvlad.maps.map import open_map
from mrnetvlad.maps.verify import map_info, verify_map


def _model():
    from mrnetvlad.pipelines.common import make_model

    model = make_model("random", None, "1", "64x48", num_clusters=4)
    rng = np.random.default_rng(0)
    model.pool.init_from_clusters(rng.standard_normal((4, 512)).astype(np.float32),
                                  rng.standard_normal((64, 512)).astype(np.float32))
    return model


def _unit(rng, n: int, dim: int) -> np.ndarray:
    x = rng.standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _state(m) -> dict:
    con = sqlite3.connect(m.root / store.DATABASE)
    try:
        return {k: json.loads(v) for k, v in con.execute("SELECT key, value FROM state")}
    finally:
        con.close()


def test_adds_keep_the_index_file_and_a_reopened_map_answers_alike(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(map_index, "INDEX_TAIL_MIN", 4)
    monkeypatch.setattr(map_index, "INDEX_TAIL_FRACTION", 0.0)
    rng = np.random.default_rng(1)
    model = _model()
    dim = model.descriptor_dim("BR")
    m = create_map(tmp_path / "map", model, "BR", [f"{i:03d}.png" for i in range(200)], _unit(rng, 200, dim),
                   index="IVF4,Flat")
    first = m.snapshot_index_file()
    before = (m.root / first).read_bytes()
    for j in range(3):  # rows past the file, within the tail of 4: the file is left as it is
        with m.writer():
            m.add([f"new{j}.png"], _unit(rng, 1, dim))
    assert m.snapshot_index_file() == first and (m.root / first).read_bytes() == before
    assert _state(m)["index_count"] == 200 and m.count == 203
    queries = _unit(rng, 5, dim)
    live = m.search(queries, 10)
    again = open_map(m.root)  # another process: the file's 200 rows, then the 3 added from the descriptors
    loaded = again.search_index()
    with m.writer():  # and while it is open (a service), one more add by the first
        m.add(["new2b.png"], _unit(rng, 1, dim))
    live = m.search(queries, 10)
    assert again.refresh() and again.count == 204 and again.search_index() is loaded  # the new row joins, no reload
    assert again.search(queries, 10) == live
    assert again.search(m.descriptors()[203:204].astype(np.float32), 1)[0][0][0] == 203  # the last add is found
    assert verify_map(m.root)["images"] == 204 and verify_map(m.root)["index_file_rows"] == 200
    capsys.readouterr()
    assert main(["map", "verify", str(m.root)]) == 0
    assert capsys.readouterr().out == f"map {m.root}: ok, 204 images (its index file holds 200, 4 added since)\n"
    assert map_info(again)["index_file_rows"] == 200  # `map info` says how many rows its file holds
    with m.writer():  # the 5th row past the file: it is rewritten
        m.add(["new3.png"], _unit(rng, 1, dim))
    assert m.snapshot_index_file() != first and _state(m)["index_count"] == 205
    assert again.refresh() and again.search_index() is not loaded  # another file: loaded again
    assert again.search(queries, 10) == m.search(queries, 10)
    assert (m.root / first).exists()  # kept for a reader one commit behind, as every add does
    with m.writer():
        m.add(["new4.png"], _unit(rng, 1, dim))
    assert not (m.root / first).exists() and _state(m)["index_count"] == 205
    assert open_map(m.root).search(queries, 10) == m.search(queries, 10)


def test_an_index_count_the_file_does_not_hold_is_one_error_line(tmp_path):
    rng = np.random.default_rng(2)
    model = _model()
    m = create_map(tmp_path / "map", model, "BR", [f"{i:03d}.png" for i in range(100)],
                   _unit(rng, 100, model.descriptor_dim("BR")), index="IVF2,Flat")
    con = sqlite3.connect(m.root / store.DATABASE)
    con.execute("UPDATE state SET value = '90' WHERE key = 'index_count'")
    con.commit()
    con.close()
    with pytest.raises(MRNetVLADError, match=r"holds 100 vectors, but the state says it holds 90 of the map's 100"):
        open_map(m.root)
