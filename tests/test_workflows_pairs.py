"""Pairs between two described folders, read by hloc's own rules: names, prefixes, the model
fingerprint, self-pairs and the pair file formats."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.features import FINGERPRINT_ATTR, check_prefix, list_names
from mrnetvlad.io.pairs import format_pairs, read_pairs
from mrnetvlad.pipelines import pairs
from workflow_world import MODEL, N, run_cli


@pytest.mark.parametrize("prefix", ["/abs/", "a//b/", "../x/", "q uery/", "a,b/"])
def test_bad_prefix_refused(prefix):
    with pytest.raises(MRNetVLADError, match="prefix"):
        check_prefix(prefix)


def _hloc_list_h5_names(path: Path) -> list[str]:
    """hloc ``utils.io.list_h5_names``: the parent group of every dataset, '/' stripped, as a set."""
    names = []
    with h5py.File(path, "r") as fd:
        fd.visititems(lambda _, obj: names.append(obj.parent.name.strip("/")) if isinstance(obj, h5py.Dataset) else None)
    return list(set(names))


def _hloc_pairs(query_file: Path, db_files: list[Path], k: int, query_prefix=None, db_prefix=None) -> list[tuple[str, str]]:
    """hloc ``pairs_from_retrieval.main`` as its source reads: names from the files (prefix
    selection by ``str.startswith``), ``fd[name]['global_descriptor']``, inner products, every
    equal name masked, top-k with ``min_score=0``."""
    name2db = {n: i for i, p in enumerate(db_files) for n in _hloc_list_h5_names(p)}
    db_names = [n for n in name2db if db_prefix is None or n.startswith(db_prefix)]
    q_names = [n for n in _hloc_list_h5_names(query_file) if query_prefix is None or n.startswith(query_prefix)]

    def desc(names, paths):
        out = []
        for n in names:
            with h5py.File(paths[name2db[n]] if paths is not None else query_file, "r") as fd:
                out.append(fd[n]["global_descriptor"].__array__())
        return torch.from_numpy(np.stack(out)).float()

    sim = torch.einsum("id,jd->ij", desc(q_names, None), desc(db_names, db_files))
    invalid = torch.from_numpy(np.array(q_names)[:, None] == np.array(db_names)[None]) | (sim < 0)
    sim = sim.masked_fill(invalid, float("-inf"))
    top = torch.topk(sim, k, dim=1)
    return [(q_names[i], db_names[int(top.indices[i, j])]) for i in range(len(q_names)) for j in range(k)
            if torch.isfinite(top.values[i, j])]


def test_our_files_read_by_hlocs_rules(two_files, places, tmp_path):
    q, db = two_files["q"], two_files["db"]
    hloc = _hloc_pairs(q, [db], 2)
    ours = pairs.main({"top_k": 2}, q, db, tmp_path / "pairs.txt")
    assert ours["num_pairs"] == 2 * N and ours["colliding_names"] == 0
    got = read_pairs(tmp_path / "pairs.txt")
    assert set(hloc) == set(got)  # the same pairs
    assert sum(a.split("/")[1] == b.split("/")[1] for a, b in got[::2]) == N  # every top-1 its own place
    # one file holding both (query/ and db/ names): hloc's prefix selection finds the same pairs
    both = tmp_path / "both.h5"
    with h5py.File(both, "w") as fh:
        for src in (q, db):
            with h5py.File(src, "r") as s:
                for n in list_names(src):
                    fh.create_group(n).create_dataset("global_descriptor", data=s[f"{n}/global_descriptor"][()])
    assert set(_hloc_pairs(both, [both], 2, "query/", "db/")) == set(hloc)
    # the trap the prefixes avoid: unprefixed query and database files share names, and hloc's
    # self mask then drops every true match
    plain_q, plain_db = tmp_path / "pq.h5", tmp_path / "pdb.h5"
    for src, dst in ((q, plain_q), (db, plain_db)):
        with h5py.File(src, "r") as s, h5py.File(dst, "w") as d:
            for n in list_names(src):
                d.create_group(n.split("/", 1)[1]).create_dataset("global_descriptor", data=s[f"{n}/global_descriptor"][()])
    assert not any(a == b for a, b in _hloc_pairs(plain_q, [plain_db], 2))


def test_pairs_self_and_fingerprint_rules(two_files, places, tmp_path, caplog):
    db = two_files["db"]
    # the same file: a query is never paired with itself
    pairs.main({"top_k": 3}, db, db, tmp_path / "self.txt")
    rows = read_pairs(tmp_path / "self.txt")
    assert len(rows) == 3 * N and not any(a == b for a, b in rows)
    # a copy is another file: equal names are true matches there, kept
    copy = tmp_path / "copy.h5"
    copy.write_bytes(db.read_bytes())
    res = pairs.main({"top_k": 1}, copy, db, tmp_path / "copy.txt")
    assert res["colliding_names"] == N and all(a == b for a, b in read_pairs(tmp_path / "copy.txt"))
    assert "described in" not in caplog.text
    # the same model in another precision: paired, and said
    with h5py.File(copy, "a") as fh:
        fh.attrs["mrnetvlad_config"] = json.dumps(json.loads(fh.attrs["mrnetvlad_config"]) | {"precision": "bf16"})
    pairs.main({"top_k": 1}, copy, db, tmp_path / "copy.txt")
    assert "described in bf16, database" in caplog.text
    # another model (vocabulary fitted on the queries): refused with one line
    other = tmp_path / "other.h5"
    assert run_cli(["extract", str(places / "query"), "--out", str(other), *MODEL])[0] == 0
    code, _, err = run_cli(["pairs", "--queries", str(other), "--db", str(db), "--top-k", "2", "--out", str(tmp_path / "x.txt")])
    assert code == 2 and "made by different models" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.txt").exists()
    with h5py.File(copy, "a") as fh:
        del fh.attrs[FINGERPRINT_ATTR]
    code, _, err = run_cli(["pairs", "--queries", str(copy), "--db", str(db), "--out", str(tmp_path / "x.txt")])
    assert code == 2 and "carries no model fingerprint" in err


def test_pair_formats():
    rows = [("query/a b.jpg", "db/1.jpg", 0.5)]
    with pytest.raises(MRNetVLADError, match="hloc pairs file cannot hold it"):
        format_pairs(rows, "hloc")
    ok = [("query/0.jpg", "db/1.jpg", 0.5), ("query/0.jpg", "db/2.jpg", 0.25)]
    assert format_pairs(ok, "hloc") == "query/0.jpg db/1.jpg\nquery/0.jpg db/2.jpg\n"
    assert format_pairs(ok, "patchnetvlad").splitlines() == [
        "# kapture format: 1.0", "# query_image, map_image", "query/0.jpg, db/1.jpg", "query/0.jpg, db/2.jpg"]
    assert format_pairs(ok, "kapture").splitlines()[:3] == [
        "# kapture format: 1.1", "# query_image, map_image, score", "query/0.jpg, db/1.jpg, 0.500000"]
    with pytest.raises(MRNetVLADError, match="kapture pairs file"):
        format_pairs([("a,b.jpg", "c.jpg", 1.0)], "kapture")
    assert format_pairs(rows, "kapture").count("a b.jpg") == 1  # spaces are fine in comma files
