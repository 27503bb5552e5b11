"""``Dataset.subset``: the one selection of queries and database rows (frame ranges, every N-th)."""

from __future__ import annotations

import numpy as np
import pytest

from mrnetvlad.data.common import dataset_from_positions, positives_within_radius
from mrnetvlad.data.dataset import Dataset
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.pipelines import train as train_pipeline


def test_every_nth_keeps_aligned_positives(tmp_path):
    ds = Dataset("t", [tmp_path / f"q{i}" for i in range(10)], [tmp_path / f"d{i}" for i in range(10)],
                 [np.array([max(0, i - 1), i, min(9, i + 1)]) for i in range(10)], db_group_size=1, meta={"a": 1})
    sub = ds.subset(range(0, 10, 3), range(0, 10, 3), name="t/every3", meta={"subsample": 3})
    assert sub.num_queries == 4 and sub.num_database == 4
    assert [p.tolist() for p in sub.positives] == [[0], [1], [2], [3]]
    assert sub.name == "t/every3" and sub.meta == {"a": 1, "subsample": 3}
    assert [p.name for p in sub.database] == ["d0", "d3", "d6", "d9"]


def test_subset_remaps_positives_and_carries_positions(tmp_path):
    rng = np.random.default_rng(0)
    qpos, dpos = rng.uniform(0, 100, (30, 2)), rng.uniform(0, 100, (40, 2))
    ds = dataset_from_positions("utm", [tmp_path / f"q{i}" for i in range(30)], [tmp_path / f"d{i}" for i in range(40)],
                                qpos, dpos, 20.0, {})
    qi, di = np.arange(5, 25), np.arange(3, 40, 2)
    sub = ds.subset(qi, di)
    assert np.array_equal(sub.query_positions, qpos[qi]) and np.array_equal(sub.db_positions, dpos[di])
    assert sub.radius == 20.0 and sub.name == "utm"
    # the re-indexed positives are the ground truth recomputed on the selection
    expected = positives_within_radius(qpos[qi], dpos[di], 20.0)
    assert [p.tolist() for p in sub.positives] == [p.tolist() for p in expected]
    assert any(len(p) for p in sub.positives)


def test_subset_refuses_bad_indices(tmp_path):
    ds = Dataset("t", [tmp_path / "q"], [tmp_path / "d0", tmp_path / "d1"], [np.array([1])])
    with pytest.raises(MRNetVLADError, match="database subset names index 2"):
        ds.subset(database=[0, 2])
    with pytest.raises(MRNetVLADError, match="twice"):
        ds.subset(database=[1, 1])
    with pytest.raises(MRNetVLADError, match="no query images"):
        ds.subset(queries=[])
    assert ds.subset(database=[1]).positives[0].tolist() == [0]
    assert ds.subset(database=[0]).positives[0].tolist() == []


def test_frames_select_both_sides_of_a_traverse(tmp_path, monkeypatch):
    n = 50
    frames = np.arange(n, dtype=np.float64)[:, None]
    ds = Dataset("trav", [tmp_path / f"q{i}" for i in range(n)], [tmp_path / f"d{i}" for i in range(n)],
                 [np.arange(max(0, i - 1), min(n, i + 2)) for i in range(n)], frames, frames.copy(), radius=1.0)
    monkeypatch.setattr(train_pipeline, "load_dataset", lambda spec: ds)
    sub = train_pipeline.load_split("trav", [10, 60, 1])  # clipped to the 50 frames
    assert sub.name == "trav[10:60:1]" and sub.meta["frames"] == [10, 60, 1]
    assert sub.num_queries == sub.num_database == 40 and sub.queries[0].name == "q10"
    assert [p.tolist() for p in sub.positives[:2]] == [[0, 1], [0, 1, 2]]
    # the same as recomputing the ground truth from the positions within the radius
    assert [p.tolist() for p in sub.positives] == [
        p.tolist() for p in positives_within_radius(frames[10:], frames[10:], 1.0)]
    with pytest.raises(MRNetVLADError, match="select no image"):
        train_pipeline.load_split("trav", [60, 70])
    with pytest.raises(MRNetVLADError, match="frames: expected"):
        train_pipeline.load_split("trav", [1])
