"""Writes and reads at the edges, each once a traceback or a silent loss (a newcomer's probe): a
full disk, an output reached through a symlink, the digest cache under a group's umask, an
export over another checkpoint's graph, a feature file holding NaN."""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

import h5py
import numpy as np
import pytest

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io import atomic_path, file_cache
from mrnetvlad.io.feature_parts import parts_dir
from mrnetvlad.io.features import read_descriptors


def test_a_full_disk_is_one_line_and_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    out = tmp_path / "x.npz"
    with pytest.raises(MRNetVLADError, match=f"output {out}: no space left on device in {tmp_path}; it was not written"):
        with atomic_path(out):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))  # np.savez's Errno 28
    # torch.save's own writer says only "unexpected pos 455232 vs 455120": the folder's free space tells
    monkeypatch.setattr(os, "statvfs", lambda _: os.statvfs_result((4096, 4096, 10, 0, 0, 10, 0, 0, 0, 255)))
    with pytest.raises(MRNetVLADError, match="no space left on device"):
        with atomic_path(out):
            raise RuntimeError("[enforce fail at inline_container.cc:672] unexpected pos 455232 vs 455120")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    with pytest.raises(RuntimeError, match="something else"):  # another error, with space left, stays itself
        with atomic_path(out):
            raise RuntimeError("something else")


def test_an_output_through_a_symlink_is_locked_as_its_target(tmp_path: Path) -> None:
    """`extract --out link.h5` and `--out x.h5` at once took two locks; the second's assembly
    replaced the first's descriptors."""
    (tmp_path / "x.h5").touch()
    (tmp_path / "link.h5").symlink_to(tmp_path / "x.h5")
    assert parts_dir(tmp_path / "link.h5") == parts_dir(tmp_path / "x.h5") == tmp_path / "x.h5.parts"
    (tmp_path / "dangling.h5").symlink_to(tmp_path / "later.h5")
    assert parts_dir(tmp_path / "dangling.h5") == tmp_path / "later.h5.parts"


def test_the_digest_cache_is_made_in_the_umasks_mode(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setenv("MRNETVLAD_CACHE_DIR", str(tmp_path / "cache"))
    (tmp_path / "a.pth").touch()  # the cache forgets files that are gone
    old = os.umask(0o002)
    try:
        file_cache.store(tmp_path / "a.pth", "id", "tensor-digest", "abc")
    finally:
        os.umask(old)
    made = next(p for p in (tmp_path / "cache").iterdir() if p.suffix == ".sqlite3")
    assert stat.S_IMODE(made.stat().st_mode) == 0o664  # SQLite's own 0644 shut a group out
    assert file_cache.lookup(tmp_path / "a.pth", "id", "tensor-digest") == "abc"


def test_an_export_over_another_models_graph_is_refused(tmp_path: Path) -> None:
    import onnx
    from onnx import TensorProto, helper

    from mrnetvlad.pipelines.export import check_graph_replaceable

    def graph(path: Path, **meta: str) -> None:
        node = helper.make_node("Identity", ["x"], ["y"])
        g = helper.make_graph([node], "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
        model = helper.make_model(g)
        for key, value in meta.items():
            model.metadata_props.add(key=f"mrnetvlad.{key}", value=value)
        onnx.save(model, str(path))

    out, pth = tmp_path / "m.BR.64x48.onnx", str(tmp_path / "m.pth")
    graph(out, checkpoint=pth, **{"fingerprint.BR": "aaaa"})
    check_graph_replaceable(out, pth, "bbbb", "BR")  # a re-fit of that checkpoint: its graph is stale
    check_graph_replaceable(out, str(tmp_path / "moved.pth"), "aaaa", "BR")  # the same model moved or linked
    with pytest.raises(MRNetVLADError, match=f"holds the graph of another model \\(fingerprint aaaa, from {pth}"):
        check_graph_replaceable(out, str(tmp_path / "m.pt"), "bbbb", "BR")  # one default name for m.pt and m.pth
    graph(out)
    check_graph_replaceable(out, str(tmp_path / "m.pt"), "bbbb", "BR")  # an earlier release's: no record to tell
    out.write_bytes(b"not onnx")
    with pytest.raises(MRNetVLADError, match="holds something that is not an ONNX graph"):
        check_graph_replaceable(out, pth, "aaaa", "BR")


def test_a_feature_files_nan_names_the_file_and_the_image(tmp_path: Path) -> None:
    path = tmp_path / "q.h5"
    with h5py.File(path, "w") as fh:
        for i, name in enumerate(["query/a.jpg", "query/b.jpg"]):
            fh.create_dataset(f"{name}/global_descriptor", data=np.full(4, np.nan if i else 0.5, np.float32))
    with pytest.raises(MRNetVLADError, match=f"feature file {path}: the descriptor of 'query/b.jpg' holds NaN"):
        read_descriptors(path, ["query/a.jpg", "query/b.jpg"])
    assert read_descriptors(path, ["query/a.jpg"]).shape == (1, 4)
