"""Every dataset reader on fixtures built here, plus the real reference files."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io
from PIL import Image

from mrnetvlad.data.common import positives_within_radius
from mrnetvlad.data.folders import parse_utm_name, read_csv_pair, read_traverses, read_utm_folders
from mrnetvlad.data.netvlad_mat import parse_dbstruct, read_netvlad_mat
from mrnetvlad.data.patchnetvlad import read_patchnetvlad
from mrnetvlad.data.vprbench import read_vprbench, read_vprbench_gt
from mrnetvlad.errors import MRNetVLADError


def _img(path, value: int = 0) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.full((8, 8, 3), value, dtype=np.uint8)).save(path)


def _gt(rows) -> np.ndarray:
    arr = np.empty((len(rows), 2), dtype=object)
    for i, (q, refs) in enumerate(rows):
        arr[i, 0], arr[i, 1] = q, list(refs)
    return arr


def _vprbench(tmp_path, nq=3, ndb=4, rows=None):
    root = tmp_path / "vpr"
    for i in range(nq):
        _img(root / "query" / f"{i:03d}.jpg", i)
    for i in range(ndb):
        _img(root / "ref" / f"{i:03d}.jpg", i)
    rows = rows if rows is not None else [(i, [i, i + 1]) for i in range(nq)]
    np.save(root / "ground_truth_new.npy", _gt(rows), allow_pickle=True)
    return root


# ---- VPR-Bench ------------------------------------------------------------------------------


def test_vprbench_reads_sorted_folders_and_gt(tmp_path):
    root = _vprbench(tmp_path)
    (root / "ref" / "notes.txt").write_text("not an image")
    ds = read_vprbench(root)
    assert ds.num_queries == 3 and ds.num_database == 4
    assert [p.name for p in ds.database] == ["000.jpg", "001.jpg", "002.jpg", "003.jpg"]
    assert [list(p) for p in ds.positives] == [[0, 1], [1, 2], [2, 3]]
    assert ds.meta["format"] == "vprbench"


def test_vprbench_gt_rows_differ_from_queries(tmp_path):
    root = _vprbench(tmp_path, nq=3, rows=[(0, [0]), (1, [1])])
    with pytest.raises(MRNetVLADError, match="2 ground-truth rows but 3 images"):
        read_vprbench(root)


def test_vprbench_index_beyond_database(tmp_path):
    root = _vprbench(tmp_path, nq=2, ndb=4, rows=[(0, [0]), (1, [1, 4])])
    with pytest.raises(MRNetVLADError, match="ref index 4 .* 4 images"):
        read_vprbench(root)


def test_vprbench_query_index_out_of_order(tmp_path):
    root = _vprbench(tmp_path, nq=2, rows=[(1, [0]), (0, [1])])
    with pytest.raises(MRNetVLADError, match="row 0 has query index 1"):
        read_vprbench(root)


def test_vprbench_empty_folder_and_missing_gt(tmp_path):
    root = _vprbench(tmp_path)
    for f in (root / "query").iterdir():
        f.unlink()
    with pytest.raises(MRNetVLADError, match="no image files"):
        read_vprbench(root)
    (root / "ground_truth_new.npy").unlink()
    with pytest.raises(MRNetVLADError, match="missing ground_truth_new.npy"):
        read_vprbench(root)


def test_vprbench_bad_gt_shape(tmp_path):
    root = _vprbench(tmp_path)
    np.save(root / "ground_truth_new.npy", np.zeros((3, 3), dtype=object), allow_pickle=True)
    with pytest.raises(MRNetVLADError, match="expected \\(num_queries, 2\\)"):
        read_vprbench(root)


@pytest.mark.realdata
def test_real_corridor(data_dir):
    ds = read_vprbench(data_dir / "corridor")
    assert ds.num_queries == 111 and ds.num_database == 111
    assert list(ds.positives[50]) == [48, 49, 50, 51, 52]
    assert list(ds.positives[0]) == [0, 1, 2]
    assert ds.queries[0].name == "0000000.jpg" and ds.database[-1].name == "0000110.jpg"


@pytest.mark.realdata
def test_real_vprbench_gt_files(reference_dir):
    expected_rows = {"Tokyo247": 315, "Pittsburgh": 1000, "Nordland": 2760, "17places": 406}
    for name, n in expected_rows.items():
        pos = read_vprbench_gt(reference_dir / "vprbench-gt" / name / "ground_truth_new.npy")
        assert len(pos) == n
        assert all(p.size > 0 for p in pos)
    pitts = read_vprbench_gt(reference_dir / "vprbench-gt" / "Pittsburgh" / "ground_truth_new.npy")
    assert list(pitts[0][:3]) == [0, 1, 2]


# ---- aligned traverses ----------------------------------------------------------------------


def test_traverses_tolerance(tmp_path):
    for side in ("a", "b"):
        for i in range(5):
            _img(tmp_path / side / f"f{i:02d}.png", i)
    ds = read_traverses(tmp_path / "a", tmp_path / "b", tolerance=1)
    assert [list(p) for p in ds.positives] == [[0, 1], [0, 1, 2], [1, 2, 3], [2, 3, 4], [3, 4]]
    ds0 = read_traverses(tmp_path / "a", tmp_path / "b", tolerance=0)
    assert [list(p) for p in ds0.positives] == [[i] for i in range(5)]


def test_traverses_length_mismatch(tmp_path):
    for i in range(3):
        _img(tmp_path / "a" / f"{i}.png")
    for i in range(4):
        _img(tmp_path / "b" / f"{i}.png")
    with pytest.raises(MRNetVLADError, match="3 images but .* 4"):
        read_traverses(tmp_path / "a", tmp_path / "b")
    with pytest.raises(MRNetVLADError, match="no such directory"):
        read_traverses(tmp_path / "a", tmp_path / "missing")


@pytest.mark.realdata
def test_real_nordland64(data_dir):
    ds = read_traverses(data_dir / "nordland64" / "winter", data_dir / "nordland64" / "summer", 1)
    assert ds.num_queries == ds.num_database == 3576
    assert [q.name for q in ds.queries] == [d.name for d in ds.database]
    assert list(ds.positives[0]) == [0, 1] and list(ds.positives[100]) == [99, 100, 101]


# ---- UTM names and CSV ----------------------------------------------------------------------


def test_utm_folders(tmp_path):
    names_db = ["@0000100.00@0000200.00@17@T@x@.jpg", "@0000130.00@0000200.00@17@T@x@.jpg",
                "@0000100.00@0000224.00@17@T@x@.jpg"]
    for i, n in enumerate(names_db):
        _img(tmp_path / "db" / "sub" / n, i)
    _img(tmp_path / "q" / "@0000100.00@0000200.00@17@T@q@.jpg")
    ds = read_utm_folders(tmp_path / "q", tmp_path / "db")
    assert ds.num_database == 3 and ds.radius == 25.0
    # sorted by name: (100,200), (100,224), (130,200); 0 m and 24 m are in, 30 m is out
    assert [p.name[:24] for p in ds.database][1].startswith("@0000100.00@0000224.00")
    assert list(ds.positives[0]) == [0, 1]
    ds40 = read_utm_folders(tmp_path / "q", tmp_path / "db", radius=40)
    assert list(ds40.positives[0]) == [0, 1, 2]
    assert parse_utm_name("@1.5@2.5@z@.jpg") == (1.5, 2.5)
    with pytest.raises(MRNetVLADError, match="@UTM_east@UTM_north"):
        parse_utm_name("photo.jpg")


def test_csv_pair(tmp_path):
    for i in range(3):
        _img(tmp_path / "img" / f"d{i}.jpg", i)
    _img(tmp_path / "img" / "q0.jpg")
    (tmp_path / "db.csv").write_text("path,easting,northing\nimg/d0.jpg,0,0\nimg/d1.jpg,10,0\nimg/d2.jpg,100,0\n")
    (tmp_path / "q.csv").write_text("img/q0.jpg,5,0\n")
    ds = read_csv_pair(tmp_path / "q.csv", tmp_path / "db.csv", radius=6)
    assert list(ds.positives[0]) == [0, 1]
    assert ds.database[2] == tmp_path / "img" / "d2.jpg"
    (tmp_path / "bad.csv").write_text("img/q0.jpg,5,0\nimg/q0.jpg,five,0\n")
    with pytest.raises(MRNetVLADError, match="line 2"):
        read_csv_pair(tmp_path / "bad.csv", tmp_path / "db.csv")
    (tmp_path / "missing.csv").write_text("img/nothere.jpg,5,0\n")
    with pytest.raises(MRNetVLADError, match="missing: .*nothere.jpg"):
        read_csv_pair(tmp_path / "missing.csv", tmp_path / "db.csv")


def test_positives_within_radius_inclusive():
    q = np.array([[0.0, 0.0]])
    d = np.array([[25.0, 0.0], [25.0001, 0.0], [3.0, 4.0]])
    assert list(positives_within_radius(q, d, 25.0)[0]) == [0, 2]
    with pytest.raises(MRNetVLADError, match="radius"):
        positives_within_radius(q, d, 0)
    # a 15-20-25 m triangle in UTM coordinates: sqrt computed a last bit above 25 was left out
    q2, d2 = np.array([[524279.8, 4299045.2]]), np.array([[524299.8, 4299060.2]])
    assert list(positives_within_radius(q2, d2, 25.0)[0]) == [0]


# ---- NetVLAD dbStruct .mat ------------------------------------------------------------------


def _cell(names):
    arr = np.empty((len(names), 1), dtype=object)
    for i, n in enumerate(names):
        arr[i, 0] = n
    return arr


def _pitts_mat(path, db_names, q_names, utm_db, utm_q, num_images=None):
    struct = {
        "whichSet": "test",
        "dbImageFns": _cell(db_names),
        "utmDb": np.asarray(utm_db, dtype=float).T,
        "qImageFns": _cell(q_names),
        "utmQ": np.asarray(utm_q, dtype=float).T,
        "numImages": float(len(db_names) if num_images is None else num_images),
        "numQueries": float(len(q_names)),
        "posDistThr": 25.0,
        "posDistSqThr": 625.0,
        "nonTrivPosDistSqThr": 100.0,
    }
    scipy.io.savemat(path, {"dbStruct": struct})


def test_netvlad_mat_pittsburgh_order(tmp_path):
    root = tmp_path / "pittsburgh"
    db = ["000/000000_pitch1_yaw1.jpg", "000/000001_pitch1_yaw1.jpg", "000/000002_pitch1_yaw1.jpg"]
    q = ["000/000100_pitch1_yaw1.jpg", "000/000101_pitch1_yaw1.jpg"]
    for n in db:
        _img(root / n)
    for n in q:
        _img(root / "queries_real" / n)
    (root / "datasets").mkdir()
    mat = root / "datasets" / "pitts30k_test.mat"
    _pitts_mat(mat, db, q, [[0, 0], [20, 0], [60, 0]], [[1, 0], [59, 0]])
    s = parse_dbstruct(mat)
    assert s["layout"] == "pittsburgh" and s["dbImageFns"] == db
    ds = read_netvlad_mat(mat)  # image root defaults to the folder above datasets/
    assert ds.database[0] == root / db[0]
    assert ds.queries[1] == root / "queries_real" / q[1]
    assert [list(p) for p in ds.positives] == [[0, 1], [2]]
    assert ds.db_group_size == 1 and ds.radius == 25.0
    ds10 = read_netvlad_mat(mat, radius=10)
    assert [list(p) for p in ds10.positives] == [[0], [2]]


def test_netvlad_mat_tokyo_order_and_groups(tmp_path):
    db = [f"p{i // 12}/crop{i % 12:02d}.png" for i in range(24)]
    q = ["247query_v3/00001.jpg"]
    utm_db = [[0, 0]] * 12 + [[100, 0]] * 12
    struct = {
        "whichSet": "test",
        "dbImageFns": _cell(db),
        "utmDb": np.asarray(utm_db, dtype=float).T,
        "dbTimeStamp": np.zeros((1, 24)),
        "qImageFns": _cell(q),
        "utmQ": np.array([[10.0], [0.0]]),
        "qTimeStamp": np.zeros((1, 1)),
        "numImages": 24.0,
        "numQueries": 1.0,
        "posDistThr": 25.0,
        "posDistSqThr": 625.0,
        "nonTrivPosDistSqThr": 100.0,
    }
    mat = tmp_path / "tokyo247.mat"
    scipy.io.savemat(mat, {"dbStruct": struct})
    ds = read_netvlad_mat(mat, image_root=tmp_path, check_images=False)
    assert ds.meta["layout"] == "tokyo"
    assert ds.db_group_size == 12
    assert list(ds.positives[0]) == list(range(12))
    # Group check: crops of one panorama must share a position.
    struct["utmDb"] = np.asarray([[0, 0]] * 11 + [[100, 0]] * 13, dtype=float).T
    scipy.io.savemat(mat, {"dbStruct": struct})
    with pytest.raises(MRNetVLADError, match="runs of 12"):
        read_netvlad_mat(mat, image_root=tmp_path, check_images=False)


def test_netvlad_mat_mismatches(tmp_path):
    mat = tmp_path / "pitts30k_test.mat"
    _pitts_mat(mat, ["a.jpg", "b.jpg"], ["q.jpg"], [[0, 0], [1, 1]], [[0, 0]], num_images=3)
    with pytest.raises(MRNetVLADError, match="numImages is 3 but the list has 2"):
        read_netvlad_mat(mat, check_images=False)
    _pitts_mat(mat, ["a.jpg", "b.jpg"], ["q.jpg"], [[0, 0], [1, 1]], [[0, 0]])
    with pytest.raises(MRNetVLADError, match="missing"):
        read_netvlad_mat(mat, image_root=tmp_path)
    scipy.io.savemat(tmp_path / "other.mat", {"foo": np.zeros(3)})
    with pytest.raises(MRNetVLADError, match="no 'dbStruct'"):
        read_netvlad_mat(tmp_path / "other.mat")


# ---- Patch-NetVLAD lists + npz --------------------------------------------------------------


def test_patchnetvlad_fixture_and_mismatch(tmp_path):
    (tmp_path / "q.txt").write_text("./q/0.jpg\n./q/1.jpg\n")
    (tmp_path / "db.txt").write_text("./db/0.jpg\n./db/1.jpg\n./db/2.jpg\n")
    np.savez(tmp_path / "gt.npz", utmQ=np.array([[0.0, 0.0], [50.0, 0.0]]),
             utmDb=np.array([[0.0, 0.0], [10.0, 0.0], [50.0, 5.0]]), posDistThr=np.int64(25))
    for n in ("q/0.jpg", "q/1.jpg", "db/0.jpg", "db/1.jpg", "db/2.jpg"):
        _img(tmp_path / "imgs" / n)
    ds = read_patchnetvlad(tmp_path / "q.txt", tmp_path / "db.txt", tmp_path / "gt.npz", tmp_path / "imgs")
    assert [list(p) for p in ds.positives] == [[0, 1], [2]] and ds.radius == 25.0
    (tmp_path / "db2.txt").write_text("./db/0.jpg\n./db/1.jpg\n")
    with pytest.raises(MRNetVLADError, match="2 database names but .* 3 rows"):
        read_patchnetvlad(tmp_path / "q.txt", tmp_path / "db2.txt", tmp_path / "gt.npz", check_images=False)
    np.savez(tmp_path / "bad.npz", utmQ=np.zeros((2, 2)))
    with pytest.raises(MRNetVLADError, match="missing array"):
        read_patchnetvlad(tmp_path / "q.txt", tmp_path / "db.txt", tmp_path / "bad.npz", check_images=False)


@pytest.mark.realdata
def test_real_patchnetvlad_pitts30k(reference_dir):
    g = reference_dir / "patchnetvlad-gt"
    ds = read_patchnetvlad(g / "pitts30k_imageNames_query.txt", g / "pitts30k_imageNames_index.txt",
                           g / "pitts30k_test.npz", check_images=False)
    assert ds.num_queries == 6816 and ds.num_database == 10000 and ds.radius == 25.0
    assert ds.db_group_size == 1
    assert str(ds.queries[0]).endswith("queries_real/000/000546_pitch1_yaw1.jpg")
    # every positive is within 25 m, and the nearest database image is one when close enough
    qi = 17
    d = np.linalg.norm(ds.db_positions[ds.positives[qi]] - ds.query_positions[qi], axis=1)
    assert d.size > 0 and d.max() <= 25.0
    all_d = np.linalg.norm(ds.db_positions - ds.query_positions[qi], axis=1)
    assert int((all_d <= 25.0).sum()) == ds.positives[qi].size


def test_a_traverse_radius_of_zero_is_the_same_frame(tmp_path):
    """`--radius 0` was refused while `traverses:Q,DB,0` ran: both are the same-frame tolerance."""
    from conftest import write_random_images
    from mrnetvlad.data.registry import load_dataset

    write_random_images(tmp_path / "q", 4, seed=1)
    write_random_images(tmp_path / "db", 4, seed=2)
    spec = f"traverses:{tmp_path / 'q'},{tmp_path / 'db'}"
    assert [list(p) for p in load_dataset(spec, radius=0).positives] == [[0], [1], [2], [3]]
    assert [list(p) for p in load_dataset(spec + ",0").positives] == [[0], [1], [2], [3]]
    with pytest.raises(MRNetVLADError, match=r"radius: expected >= 0"):
        load_dataset(spec, radius=-1)
