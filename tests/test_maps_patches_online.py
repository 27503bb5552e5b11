"""A map's patches online: the service's ``/query`` with ``rerank`` equal to ``map query --rerank``,
``/add`` to a map with patches, and ``map merge`` keeping the parts' patches (tiny images)."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from mrnetvlad.cli.main import main
from mrnetvlad.client import Client, ServiceError
from mrnetvlad.maps import open_map, verify_map
from mrnetvlad.maps.patches import has_patches
from tests.maps_fixtures import Server, digest, query_json


def _names(doc: dict) -> list[list[str]]:
    return [[h["name"] for h in q["matches"]] for q in doc["queries"]]


def test_service_reranks_and_adds_with_patches(patch_map, tmp_path: Path) -> None:
    pytest.importorskip("fastapi")
    m_dir = tmp_path / "map"
    shutil.copytree(patch_map["map"], m_dir)
    queries = sorted(patch_map["q"].iterdir())
    want = query_json(m_dir, patch_map["q"], tmp_path / "w.json", "--rerank", "patches:k=4", "--top-k", "3")
    with Server(m_dir, "--max-rerank-k", "4") as server:
        c = Client(server.url, timeout=60)
        got = c.query(queries, top_k=3, rerank="patches:k=4")
        assert _names(got) == _names(want)
        assert got["rerank"]["k"] == 4 and got["rerank"]["sizes"] == [2, 3]
        assert _names(c.query(queries, top_k=3)) == _names(query_json(m_dir, patch_map["q"], tmp_path / "g.json",
                                                                  "--top-k", "3"))
        before = digest(m_dir)
        for spec, status, msg in [("patches:sizes=5", 400, "patch size 5 is not stored"),
                                  ("patches:k=5", 422, "rerank k: expected 1..4"),
                                  ("sift", 400, "sift"), ("patches:cache=x.h5", 400, "keeps its patches itself")]:
            with pytest.raises(ServiceError) as err:
                c.query(queries[:1], rerank=spec)
            assert err.value.status == status and err.value.field == "rerank" and msg in str(err.value), spec
            assert "--rerank" not in str(err.value), spec  # the form field, not the CLI flag
        assert digest(m_dir) == before
        # /add on a map with patches: the image commits with its patches, and re-ranked queries find it
        new = tmp_path / "n02.png"
        shutil.copy(queries[2], new)
        assert c.add([new]) == {"added": 1, "images": 7}
        assert c.query([new], top_k=1, rerank="patches:k=4")["queries"][0]["matches"][0]["name"] == "n02.png"
    info = verify_map(m_dir)
    assert info["images"] == 7 and info["patch_images"] == 7 and info["patch_segments"] == 2


def test_merge_keeps_patches_of_one_pca(patch_map, tmp_path: Path, caplog) -> None:
    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(patch_map["map"], a)
    shutil.copytree(patch_map["map"], b)
    names = open_map(a).names()
    assert main(["map", "remove", str(a), *names[3:]]) == 0
    assert main(["map", "remove", str(b), *names[:3]]) == 0
    assert main(["map", "merge", str(a), str(b), "--out", str(tmp_path / "ab")]) == 0
    info = verify_map(tmp_path / "ab")
    assert info["images"] == 6 and info["patch_images"] == 6
    # the merged map re-ranks as the map it was split from
    args = ("--rerank", "patches:k=4", "--top-k", "4")
    assert _names(query_json(tmp_path / "ab", patch_map["q"], tmp_path / "m.json", *args)) == \
        _names(query_json(patch_map["map"], patch_map["q"], tmp_path / "o.json", *args))
    # parts whose patch PCAs differ: the merge keeps the descriptors, says why the patches go
    with np.load(b / "patch_pca.npz") as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(b / "patch_pca.npz", **{**arrays, "pca_weight": arrays["pca_weight"] * 2})
    with caplog.at_level(logging.WARNING):
        assert main(["map", "merge", str(a), str(b), "--out", str(tmp_path / "ab2")]) == 0
    assert "another patch PCA" in caplog.text
    merged = open_map(tmp_path / "ab2")
    assert merged.count == 6 and not has_patches(merged)
