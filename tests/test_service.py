"""``mrnetvlad serve``: /health, a 3-image /query equal to ``map query``, bad requests answered
4xx with a JSON error naming the field (the map unchanged), /add, /stats, /docs, thumbnails."""

from __future__ import annotations

import json
import os
import stat
import urllib.request
from pathlib import Path

import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.client import Client, ServiceError
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.maps.locks import file_lock
from tests.maps_fixtures import Server, digest, tiny_checkpoint, write_place_images

pytest.importorskip("fastapi")
pytest.importorskip("multipart")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    root = tmp_path_factory.mktemp("service")
    refs = write_place_images(root / "refs", 8, seed=21)
    queries = write_place_images(root / "queries", 3, seed=22, prefix="q")
    ckpt = tiny_checkpoint(root / "tiny.pth", refs)
    m_dir = root / "map"
    assert main(["map", "build", str(root / "refs"), "--out", str(m_dir), "--checkpoint", str(ckpt),
                 "--resize", "64x48", "--threshold", "0.5"]) == 0
    with Server(m_dir, "--max-upload-mb", "0.05") as server:
        yield {"root": root, "map": m_dir, "refs": refs, "queries": queries, "server": server,
               "client": Client(server.url, timeout=60)}


def test_health_and_three_image_query_equal_map_query(served, tmp_path: Path) -> None:
    c = served["client"]
    assert c.health() == {"status": "ok", "images": 8}
    doc = c.query(served["queries"], top_k=4)
    out = tmp_path / "q.json"
    assert main(["map", "query", str(served["map"]), str(served["root"] / "queries"), "--top-k", "4",
                 "--json", str(out)]) == 0
    cli_doc = json.loads(out.read_text())
    assert [q["name"] for q in doc["queries"]] == ["q000.png", "q001.png", "q002.png"]
    for a, b in zip(doc["queries"], cli_doc["queries"]):
        assert [m["name"] for m in a["matches"]] == [m["name"] for m in b["matches"]]
        assert [m["similarity"] for m in a["matches"]] == pytest.approx([m["similarity"] for m in b["matches"]], abs=1e-5)
        assert a["accepted"] == b["accepted"] == (a["matches"][0]["similarity"] >= 0.5)
    assert doc["model_fingerprint"] == cli_doc["model_fingerprint"] and doc["threshold"] == 0.5
    own = c.query([served["refs"][5]], top_k=1)["queries"][0]["matches"][0]
    assert own["name"] == "005.png" and own["similarity"] > 0.999


def _png(path: Path) -> bytes:
    return path.read_bytes()


def test_bad_requests_are_4xx_json_naming_the_field(served) -> None:
    c, m_dir = served["client"], served["map"]
    before = digest(m_dir)
    img = _png(served["queries"][0])
    cases = [
        ("query", [("notes.txt", b"just some text, not an image")], {}, 400, "images"),
        ("query", [("big.png", img + b"\0" * 60_000)], {}, 413, "images"),
        ("query", [], {}, 400, "images"),
        ("query", [("q.png", img)], {"top_k": "lots"}, 422, "top_k"),
        ("query", [("q.png", img)], {"top_k": "0"}, 422, "top_k"),
        ("add", [("../escape.png", img)], {}, 400, "images"),
        ("add", [("/etc/abs.png", img)], {}, 400, "images"),
        ("add", [("ok.png", img)], {"metadata": "{not json"}, 400, "metadata"),
        ("add", [("ok.png", img)], {"metadata": "[" * 5000 + "]" * 5000}, 400, "metadata"),  # a RecursionError: 500
        ("add", [("ok.png", img)], {"metadata": '[{"frame": 1}, {"frame": 2}]'}, 400, "metadata"),
        ("add", [("ok.png", img)], {"metadata": '[{"colour": "red"}]'}, 400, "metadata"),
        ("add", [("ok.png", img)], {"metadata": '[{"name": "../x.png"}]'}, 400, "metadata"),
        ("add", [("000.png", img)], {}, 409, "images"),
        ("add", [(".", img)], {}, 400, "images"),  # copied over uploads/ itself: every later add answered 500
        ("add", [("y" * 300 + ".png", img)], {}, 400, "images"),  # over a file system's name limit
        ("add", [("ok.png", img)], {"metadata": '[{"name": "a\\nb.png"}]'}, 400, "metadata"),  # split a pairs line
        ("add", [("x.png", img), ("y.png", img)], {"metadata": '[{"name": "x.png"}, {"name": "x.png/y.png"}]'},
         409, "images"),  # one name the folder of the other
        ("add", [("ok.png", img)], {"metadata": json.dumps([{"name": "/".join(["z" * 250] * 5) + ".png"}])},
         400, "metadata"),  # parts under 255 bytes, the whole over the limit: an OSError, a 500
        ("add", [("ok.png", img)], {"metadata": '[{"frame": 99999999999999999999}]'}, 400, "metadata"),  # SQLite's
        ("add", [], {}, 400, "images"),
        ("add", [("", img)], {}, 400, "images"),  # stored as 'upload-0', a name nobody gave
        ("add", [("ok.png", img)], {"metadata": '[{"frame": "7"}]'}, 400, "metadata"),  # stored as 7
        ("add", [("ok.png", img)], {"metadata": '[{"latitude": "45"}]'}, 400, "metadata"),  # stored as 45.0
        ("query", [("q.png", img)], {"rerank": "patches:global_weight=nan"}, 400, "rerank"),  # the global order
        ("query", [("q.png", img)], {"rerank": "patches:iterations=99999999999"}, 400, "rerank"),  # 2.9 TiB: a 500
    ]
    from mrnetvlad.client import encode_multipart

    for path, files, fields, status, field in cases:
        body, kind = encode_multipart(files, fields)
        req = urllib.request.Request(served["server"].url + "/" + path, data=body, method="POST",
                                     headers={"Content-Type": kind})
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(req, timeout=60)
        doc = json.loads(err.value.read())
        assert err.value.code == status and doc["field"] == field and doc["error"], (path, files, fields, doc)
    # /metadata's list sent as a JSON body, not the form field: "not valid JSON" said of valid JSON
    req = urllib.request.Request(served["server"].url + "/metadata", data=b'[{"name": "000.png", "frame": 1}]',
                                 method="POST", headers={"Content-Type": "application/json"})
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=60)
    doc = json.loads(err.value.read())
    assert err.value.code == 422 and doc["field"] == "metadata" and "multipart form field 'metadata'" in doc["error"]
    with pytest.raises(ServiceError) as err:  # the client raises with the service's message
        c.add([("bad.png", b"GIF89a broken")])
    assert err.value.status == 400 and err.value.field == "images" and "bad.png" in err.value.error
    with file_lock(m_dir):  # another process is changing the map: the request is fine, it clashes (409)
        with pytest.raises(ServiceError) as err:
            c.add([("new.png", img)])
    assert err.value.status == 409 and "is locked" in err.value.error
    assert c.health()["images"] == 8
    assert digest(m_dir) == before


def test_docs_stats_and_thumbnails(served) -> None:
    url = served["server"].url
    with urllib.request.urlopen(url + "/openapi.json", timeout=30) as r:
        spec = json.loads(r.read())
    assert {"/health", "/query", "/add", "/stats"} <= set(spec["paths"])
    with urllib.request.urlopen(url + "/docs", timeout=30) as r:
        assert b"swagger" in r.read().lower()
    with urllib.request.urlopen(url + "/image/003.png", timeout=30) as r:
        assert r.read() == served["refs"][3].read_bytes()
    for name, status in (("nope.png", 404), ("..%2F..%2Fetc%2Fpasswd", 400)):
        with pytest.raises(urllib.error.HTTPError) as err:
            urllib.request.urlopen(f"{url}/image/{name}", timeout=30)
        assert err.value.code == status and json.loads(err.value.read())["field"] == "name"
    stats = served["client"].stats()
    assert stats["images"] == 8 and stats["model"]["num_clusters"] == 4 and stats["index"]["factory"] == "Flat"
    q = stats["latency_ms_per_image"]["query"]
    assert q["count"] >= 4 and 0 < q["p50"] <= q["p99"]


def test_add_then_query_finds_it(served) -> None:
    c = served["client"]
    new = write_place_images(served["root"] / "added", 2, seed=23, prefix="a")
    m_dir = served["map"]
    os.chmod(m_dir, 0o770)  # shared with a group after it was built: what the service writes follows
    try:
        res = c.add(new, metadata=[{"sequence": "run2", "frame": 7}, {"name": "sub/renamed.png", "latitude": 48.1}])
    finally:
        os.chmod(m_dir, 0o755)
    assert res == {"added": 2, "images": 10}
    kept = m_dir / "uploads"
    assert {stat.S_IMODE(p.stat().st_mode) for p in [kept / "a000.png", kept / "sub/renamed.png"]} == {0o660}
    assert stat.S_IMODE((kept / "sub").stat().st_mode) == 0o770
    hits = c.query(new, top_k=1)["queries"]
    assert hits[0]["matches"][0] == {**hits[0]["matches"][0], "name": "a000.png", "sequence": "run2", "frame": 7}
    assert hits[1]["matches"][0]["name"] == "sub/renamed.png" and hits[1]["matches"][0]["latitude"] == 48.1
    with urllib.request.urlopen(served["server"].url + "/image/sub/renamed.png", timeout=30) as r:
        assert r.read() == new[1].read_bytes()  # kept in the map for thumbnails
    assert main(["map", "verify", str(served["map"])]) == 0
    cli = write_place_images(served["root"] / "cli", 1, seed=24, prefix="cli")
    assert main(["map", "add", str(served["map"]), str(cli[0])]) == 0  # another process adds
    assert c.health()["images"] == 11 and c.stats()["images"] == 11  # seen without a query first
    assert main(["map", "remove", str(served["map"]), "sub/renamed.png"]) == 0  # its kept upload goes too
    assert not (served["map"] / "uploads" / "sub").exists() and c.health()["images"] == 10


def test_metadata_changes_in_place_all_or_none(served) -> None:
    """POST /metadata sets the given fields of named images (null clears one, others stay); a name
    the map does not hold is 404 and changes nothing; `map metadata` of another process is seen."""
    c, m_dir = served["client"], served["map"]
    q = served["refs"][:2]
    assert c.set_metadata([{"name": "000.png", "latitude": 35.5, "sequence": "day"},
                           {"name": "001.png", "frame": 3}]) == {"changed": 2, "images": c.health()["images"]}
    first = [h["matches"][0] for h in c.query(q, top_k=1)["queries"]]
    assert (first[0]["name"], first[0]["latitude"], first[0]["sequence"]) == ("000.png", 35.5, "day")
    assert (first[1]["name"], first[1]["frame"]) == ("001.png", 3)
    assert c.set_metadata([{"name": "000.png", "latitude": None}])["changed"] == 1
    hit = c.query(q[:1], top_k=1)["queries"][0]["matches"][0]
    assert "latitude" not in hit and hit["sequence"] == "day"
    before = digest(m_dir)
    for records, status, msg in [([{"name": "000.png", "frame": 1}, {"name": "nope.png", "frame": 2}], 404, "'nope.png'"),
                                 ([{"name": "000.png", "colour": "red"}], 400, "unknown field 'colour'"),
                                 ([{"name": "000.png"}], 400, "no field to set"),
                                 ([{"name": "000.png", "latitude": 91}], 400, "out of range"), ([], 400, "JSON list")]:
        with pytest.raises(ServiceError) as err:
            c.set_metadata(records)
        assert (err.value.status, err.value.field) == (status, "metadata") and msg in err.value.error, records
    assert digest(m_dir) == before
    csv = served["root"] / "fix.csv"
    csv.write_text("name,sequence\n000.png,night\n")
    assert main(["map", "metadata", str(m_dir), str(csv)]) == 0  # another process
    assert c.query(q[:1], top_k=1)["queries"][0]["matches"][0]["sequence"] == "night"


def test_query_names_apart_and_map_state_errors_as_json(served, tmp_path: Path) -> None:
    """Uploads a/x.png and b/x.png both came back as x.png; a map with no images answered a
    text 500 (409 JSON now), and a broken map 500 (503 JSON, no field blamed)."""
    c, img = served["client"], _png(served["queries"][0])
    names = [q["name"] for q in c.query([("a/x.png", img), ("b/x.png", img), ("x.png", img), ("x.png", img)])["queries"]]
    assert names == ["a/x.png", "b/x.png", "x.png", "x.png#2"]
    import shutil

    empty = tmp_path / "empty"
    shutil.copytree(served["map"], empty)
    from mrnetvlad.maps.build import open_data_only

    assert main(["map", "remove", str(empty), *open_data_only(empty).names()]) == 0
    with Server(empty) as server:
        client = Client(server.url, timeout=60)
        with pytest.raises(ServiceError) as err:
            client.query([("q.png", img)])
        assert err.value.status == 409 and "holds no images" in err.value.error
        (empty / "meta.sqlite").write_bytes(b"not a database" * 100)
        for call in (client.health, lambda: client.add([("n.png", img)])):
            with pytest.raises(ServiceError) as err:
                call()
            assert err.value.status == 503 and err.value.field is None and "meta.sqlite" in err.value.error
        # the map rebuilt or copied anew at its path: the service answered from the old one, and its
        # /add wrote the old model's descriptors into the new map
        rebuilt = tmp_path / "rebuilt"  # the same images and model, another build
        assert main(["map", "build", str(served["root"] / "refs"), "--out", str(rebuilt), "--checkpoint",
                     str(served["root"] / "tiny.pth"), "--resize", "64x48"]) == 0
        for how in ("copied over its files", "removed and copied anew"):
            if how == "copied over its files":  # meta.sqlite keeps its inode: the manifest tells
                for f in rebuilt.iterdir():
                    shutil.copyfile(f, empty / f.name)
            else:
                shutil.rmtree(empty)
                shutil.copytree(served["map"], empty)
            before = digest(empty)
            for call in (client.health, lambda: client.add([("n.png", img)]), lambda: client.query([("q.png", img)])):
                with pytest.raises(ServiceError) as err:
                    call()
                assert err.value.status == 503 and "was replaced since it was opened" in err.value.error, how
            assert digest(empty) == before
    with pytest.raises(MRNetVLADError, match="quotes, backslashes or control characters"):
        c.add([('x.png"; name="top_k', img)])  # rewrote the form: 400 "no image uploaded"
