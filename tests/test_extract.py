"""``extract``: hloc-style h5 layout, resumable, refuses another configuration."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
from PIL import Image

from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.io.features import list_names, read_config, read_descriptors
from mrnetvlad.pipelines.extract import ExtractConfig, main
from mrnetvlad.training.clustering import ClusterConfig


@pytest.fixture()
def image_dir(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "imgs"
    (root / "sub").mkdir(parents=True)
    for i in range(5):
        folder = root if i < 3 else root / "sub"
        Image.fromarray(rng.integers(0, 255, (40, 56, 3), dtype=np.uint8)).save(folder / f"im{i}.png")
    (root / "notes.txt").write_text("not an image")  # non-image files are skipped
    return root


def conf(**kw):
    base = dict(variant="BR+MLR", scales="1,2", resize="64x48", batch_size=2, weights="random", seed=0)
    base.update(kw)
    return ExtractConfig(**base)


def test_layout_and_resume(image_dir, tmp_path):
    out = tmp_path / "feats.h5"
    main(conf(), image_dir, out, progress=False)
    names = sorted(list_names(out))
    assert names == ["im0.png", "im1.png", "im2.png", "sub/im3.png", "sub/im4.png"]
    with h5py.File(out) as fh:
        assert fh["sub/im3.png/global_descriptor"].shape == (64 * 512,)
    cfg = read_config(out)
    assert cfg["variant"] == "BR+MLR" and cfg["model"]["scales"] == "1,2"
    first = read_descriptors(out, names)
    assert np.allclose(np.linalg.norm(first, axis=1), 1.0, atol=1e-5)
    assert not (tmp_path / "feats.h5.parts").exists()
    # add an image: the cached vocabulary was fitted on the other five; the file's own re-run uses it
    # as it is (the file's model), describes the new image and keeps the others byte for byte
    Image.fromarray(np.full((40, 56, 3), 90, dtype=np.uint8)).save(image_dir / "im9.png")
    vocab = tmp_path / "feats.h5.vocabulary.npz"
    vocab_bytes = vocab.read_bytes()
    main(conf(), image_dir, out, progress=False)
    assert vocab.read_bytes() == vocab_bytes
    # without the file it made, the cache of other images is refused, never replaced (a new model)
    shutil.copyfile(vocab, tmp_path / "alone.h5.vocabulary.npz")
    with pytest.raises(MRNetVLADError, match="fitted on other images.*--vocabulary"):
        main(conf(), image_dir, tmp_path / "alone.h5", progress=False)
    again = sorted(list_names(out))
    assert again == sorted([*names, "im9.png"])
    assert np.array_equal(read_descriptors(out, names), first)
    # another --batch-size batches the same features: the file's vocabulary serves it (it was refused
    # as "fitted on other conf"); another k-means seed is named in the refusal
    main(conf(batch_size=3), image_dir, out, progress=False)
    assert vocab.read_bytes() == vocab_bytes and np.array_equal(read_descriptors(out, names), first)
    with pytest.raises(MRNetVLADError, match=r"fitted on other cluster\.seed, images;"):
        main(conf(cluster=ClusterConfig(seed=5)), image_dir, tmp_path / "alone.h5", progress=False)


def test_changed_and_removed_images_are_not_kept_as_done(image_dir, tmp_path):
    """A re-run describes an image whose file changed since (its old descriptor was kept as
    done) and drops the descriptor of one removed from the folder; the rest stay byte for byte."""
    out, vocab = tmp_path / "feats.h5", tmp_path / "feats.h5.vocabulary.npz"
    main(conf(), image_dir, out, progress=False)
    kept = ["im1.png", "sub/im3.png", "sub/im4.png"]
    before = read_descriptors(out, kept)
    Image.fromarray(np.full((40, 56, 3), 200, dtype=np.uint8)).save(image_dir / "im0.png")  # another picture
    (image_dir / "im2.png").unlink()
    main(conf(vocabulary=str(vocab)), image_dir, out, progress=False)
    assert sorted(list_names(out)) == ["im0.png", *kept]
    assert np.array_equal(read_descriptors(out, kept), before)
    fresh = tmp_path / "fresh.h5"  # what an extraction of the folder as it is now gives
    main(conf(vocabulary=str(vocab)), image_dir, fresh, progress=False)
    assert np.array_equal(read_descriptors(out, ["im0.png"]), read_descriptors(fresh, ["im0.png"]))
    # the dropped descriptors' space is given back (HDF5 keeps a deleted group's bytes)
    assert out.stat().st_size <= fresh.stat().st_size * 1.05, (out.stat().st_size, fresh.stat().st_size)


def test_refuses_other_configuration(image_dir, tmp_path):
    out = tmp_path / "feats.h5"
    main(conf(), image_dir, out, progress=False)
    before = out.read_bytes()
    with pytest.raises(MRNetVLADError, match="another configuration"):
        main(conf(variant="BR"), image_dir, out, progress=False)
    assert out.read_bytes() == before
    # another folder with the same names (a second traverse's im0.png ...): its images were taken
    # for those already there and skipped ("wrote 0 new descriptors"); refused now
    other = tmp_path / "other"
    other.mkdir()
    Image.fromarray(np.full((40, 56, 3), 200, dtype=np.uint8)).save(other / "im0.png")
    vocab = str(tmp_path / "feats.h5.vocabulary.npz")
    with pytest.raises(MRNetVLADError, match=f"holds the images of {image_dir.resolve()}, not of {other.resolve()}"):
        main(conf(vocabulary=vocab), other, out, progress=False)
    assert out.read_bytes() == before
    names = sorted(list_names(out))
    main(conf(vocabulary=vocab), image_dir / "sub" / "..", out, progress=False)  # the same folder, spelt otherwise
    assert sorted(list_names(out)) == names
    # a file from before the folder was recorded is compared without it
    with h5py.File(out, "a") as fh:
        cfg = read_config(out)
        del cfg["folder"]
        fh.attrs["mrnetvlad_config"] = json.dumps(cfg, sort_keys=True)
    main(conf(vocabulary=vocab), image_dir, out, progress=False)
    # and so are the parts of an extraction interrupted before the folder was recorded
    fresh = tmp_path / "fresh.h5"
    (tmp_path / "fresh.h5.parts").mkdir()
    (tmp_path / "fresh.h5.parts" / "config.json").write_text(json.dumps(cfg, sort_keys=True))
    main(conf(vocabulary=vocab), image_dir, fresh, progress=False)
    assert read_config(fresh)["folder"] == str(image_dir.resolve()) and sorted(list_names(fresh)) == names


def test_float16_and_bad_inputs(image_dir, tmp_path):
    out = tmp_path / "f16.h5"
    main(conf(dtype="float16", variant="BR"), image_dir, out, progress=False)
    with h5py.File(out) as fh:
        assert fh["im0.png/global_descriptor"].dtype == np.float16
    with pytest.raises(MRNetVLADError, match="resize"):
        main(conf(resize="64by48"), image_dir, tmp_path / "x.h5", progress=False)
    with pytest.raises(MRNetVLADError, match="no image files"):
        (tmp_path / "empty").mkdir()
        main(conf(), tmp_path / "empty", tmp_path / "y.h5", progress=False)
    (image_dir / "broken.jpg").write_bytes(b"\xff\xd8\xff\xe0 not really a jpeg")
    with pytest.raises(MRNetVLADError, match="broken.jpg"):
        main(conf(), image_dir, tmp_path / "z.h5", progress=False)
    assert not (tmp_path / "z.h5").exists()


def test_one_encoder_pass_per_image(image_dir, tmp_path, monkeypatch):
    """Without a checkpoint the vocabulary pass's feature maps are aggregated, not encoded again,
    and the descriptors equal those of a second pass (the vocabulary file reused)."""
    from mrnetvlad.models.model import MRNetVLAD

    encoded: list[int] = []
    real = MRNetVLAD.encode_levels

    def counting(self, images, *a, **k):
        encoded.append(len(images))
        return real(self, images, *a, **k)

    monkeypatch.setattr(MRNetVLAD, "encode_levels", counting)
    out = tmp_path / "once.h5"
    main(conf(), image_dir, out, progress=False)
    assert sum(encoded) == 5  # five images, each encoded once (in the vocabulary pass)
    encoded.clear()
    again = tmp_path / "again.h5"
    main(conf(vocabulary=str(out) + ".vocabulary.npz"), image_dir, again, progress=False)
    assert sum(encoded) == 5  # the vocabulary given: one describe pass
    names = list_names(out)
    assert np.abs(read_descriptors(out, names) - read_descriptors(again, names)).max() <= 1e-6


def test_second_extract_to_one_file_is_refused_at_once(image_dir, tmp_path):
    """Two extracts to one file raced (the first's assembly removed the parts the second read);
    the second is refused before its k-means, and the first's parts folder is left alone."""
    from mrnetvlad.io.feature_parts import extraction_lock, parts_dir

    out = tmp_path / "feats.h5"
    with extraction_lock(out):  # the first extract
        with pytest.raises(MRNetVLADError, match=r"feature file .*feats.h5: another extract \(process \d+\) is writing"):
            main(conf(), image_dir, out, progress=False)
        assert parts_dir(out).is_dir() and not out.exists()
        assert not (tmp_path / "feats.h5.vocabulary.npz").exists()  # refused before k-means
    assert not parts_dir(out).exists()  # released with no batch written: removed
    main(conf(), image_dir, out, progress=False)  # the next one goes ahead
    assert len(list_names(out)) == 5 and not parts_dir(out).exists()


def test_a_refused_extract_leaves_no_output_folder(image_dir, tmp_path):
    """The parts folder's lock made `--out new/sub/f.h5`'s folders; a run refused inside it left them empty."""
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a vocabulary")
    with pytest.raises(MRNetVLADError, match="bad.npz"):
        main(conf(vocabulary=str(bad)), image_dir, tmp_path / "new" / "sub" / "feats.h5", progress=False)
    assert not (tmp_path / "new").exists()
