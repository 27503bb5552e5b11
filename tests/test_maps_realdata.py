"""On Corridor: ``map query`` of the 111 queries against a map built from the 111 references gives
the same top-5 and Recall@1 as ``evaluate`` with the same settings (random VGG-16 weights from
the seed, K=64 fitted on the references, BR, at 80x60: the equality holds at any size, and a
quarter of the native 160x120 pixels took this test from 38 to 15 s). And
``serve`` answers /health and a 3-image /query on that map."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.client import Client
from mrnetvlad.data.registry import load_dataset
from tests.maps_fixtures import Server

SETTINGS = ["--weights", "random", "--scales", "1", "--resize", "80x60", "--variant", "BR", "--seed", "0"]


@pytest.mark.realdata
@pytest.mark.slow
def test_map_query_equals_evaluate_on_corridor(data_dir: Path, tmp_path: Path) -> None:
    corridor = load_dataset("corridor")
    results = tmp_path / "eval.json"
    assert main(["evaluate", "--dataset", "corridor", *SETTINGS, "--bootstrap", "0", "--json", str(results)]) == 0
    doc = json.loads(results.read_text())
    pred = np.load(results.with_name("eval.BR.predictions.npz"))
    m_dir = tmp_path / "corridor.map"
    ref_dir = corridor.database[0].parent
    assert main(["map", "build", str(ref_dir), "--out", str(m_dir), *SETTINGS]) == 0
    out = tmp_path / "q.json"
    assert main(["map", "query", str(m_dir), str(corridor.queries[0].parent), "--top-k", "5", "--json", str(out)]) == 0
    queries = json.loads(out.read_text())["queries"]
    assert [q["name"] for q in queries] == [p.name for p in corridor.queries]
    db_names = [p.name for p in corridor.database]
    top5 = np.array([[db_names.index(m["name"]) for m in q["matches"]] for q in queries])
    np.testing.assert_array_equal(top5, pred["indices"][:, :5])
    np.testing.assert_allclose([[m["similarity"] for m in q["matches"]] for q in queries],
                               pred["similarities"][:, :5], atol=2e-3)  # float16 storage
    r1 = np.mean([top5[i, 0] in set(corridor.positives[i].tolist()) for i in range(len(queries))])
    assert r1 == pytest.approx(doc["recalls"]["1"], abs=1e-12)

    with Server(m_dir) as server:
        c = Client(server.url)
        assert c.health() == {"status": "ok", "images": 111}
        three = c.query(corridor.queries[:3], top_k=5)["queries"]
        assert [[m["name"] for m in q["matches"]] for q in three] == [[m["name"] for m in q["matches"]] for q in queries[:3]]
