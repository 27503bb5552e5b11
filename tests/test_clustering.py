"""Vocabulary k-means: sampling from the multi-resolution union, the cache, alpha."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import write_random_images
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.models.fingerprint import model_fingerprint
from mrnetvlad.models.model import MRNetVLAD
from mrnetvlad.models.netvlad import MultiResNetVLAD
from mrnetvlad.training.clustering import ClusterConfig, build_vocabulary, sample_features


def _images(tmp_path, n=6):
    return write_random_images(tmp_path, n)


def test_cached_vocabulary_gives_the_same_layer(tmp_path):
    """Regression: a reloaded cache once lost the descriptors alpha is computed from (NaN)."""
    paths = _images(tmp_path)
    conf = ClusterConfig(max_descriptors=400, min_per_image=20, niter=5, batch_size=3)
    a = MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48]})
    alpha, _ = build_vocabulary(a, paths, conf, cache_file=tmp_path / "v.npz", progress=False)
    assert np.isfinite(alpha) and alpha > 0
    b = MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48]})
    alpha_b, _ = build_vocabulary(b, paths, conf, cache_file=tmp_path / "v.npz", progress=False)
    assert alpha_b == pytest.approx(alpha)
    assert torch.equal(a.pool.centroids, b.pool.centroids)
    assert torch.allclose(a.pool.conv.weight, b.pool.conv.weight)
    # another setting (scales) does not reuse the cache, nor replace it: refused
    before = (tmp_path / "v.npz").read_bytes()
    c = MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [64, 48]})
    with pytest.raises(MRNetVLADError, match="fitted on other scales; it is never replaced: pass it as --vocabulary"):
        build_vocabulary(c, paths, conf, cache_file=tmp_path / "v.npz", progress=False)
    # the way out is the command's own (cluster has no --vocabulary: it writes its cache to --out)
    with pytest.raises(MRNetVLADError, match="never replaced: write the new one to another --out"):
        build_vocabulary(c, paths, conf, cache_file=tmp_path / "v.npz", progress=False,
                         hint="write the new one to another --out, or delete it")
    assert (tmp_path / "v.npz").read_bytes() == before
    # fitted on other images: refused too
    with pytest.raises(MRNetVLADError, match="fitted on other images"):
        build_vocabulary(MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48]}), paths[:-1], conf,
                         cache_file=tmp_path / "v.npz", progress=False)
    with np.load(tmp_path / "v.npz") as data:  # what the cache records beside the vocabulary
        assert str(data["fingerprint"]) == model_fingerprint(a) and str(data["backbone"]) == "vgg16"
        assert int(data["num_images"]) == len(paths)


def test_keep_levels_returns_encoded_pyramids(tmp_path):
    paths = _images(tmp_path, 4)
    model = MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [64, 48]})
    _, kept = build_vocabulary(model, paths, ClusterConfig(max_descriptors=200, min_per_image=10, niter=3),
                               keep_levels=True, progress=False)
    assert sorted(kept) == [0, 1, 2, 3]
    assert [tuple(lv.shape) for lv in kept[0]] == [(1, 512, 3, 4), (1, 512, 1, 2)]
    assert kept[0][0].dtype == torch.float32  # as encoded: aggregating them equals a second pass
    from mrnetvlad.describe import KeptLevels, describe_paths

    reused = describe_paths(model, paths, ["BR", "BR+MLR"], encoded=KeptLevels(kept, model), progress=False)
    fresh = describe_paths(model, paths, ["BR", "BR+MLR"], progress=False)
    for v in ("BR", "BR+MLR"):
        assert np.abs(reused[v] - fresh[v]).max() <= 1e-6


def test_sample_features_from_union_is_normalised():
    levels = [torch.randn(2, 8, 4, 4), torch.randn(2, 8, 2, 2)]
    out = sample_features(levels, per_image=10, generator=torch.Generator().manual_seed(0))
    assert out.shape == (20, 8)
    assert torch.allclose(out.norm(dim=1), torch.ones(20), atol=1e-5)
    everything = sample_features(levels, per_image=1000, generator=torch.Generator().manual_seed(0))
    assert everything.shape == (2 * 20, 8)  # all 16 + 4 positions of both levels


def test_alpha_needs_descriptors():
    layer = MultiResNetVLAD(4, 8)
    with pytest.raises(MRNetVLADError, match="alpha needs sampled descriptors"):
        layer.init_from_clusters(np.ones((4, 8), np.float32), np.zeros((0, 8), np.float32))
    with pytest.raises(MRNetVLADError, match="positive"):
        layer.init_from_clusters(np.ones((4, 8), np.float32), alpha=float("nan"))
    assert layer.init_from_clusters(np.eye(4, 8, dtype=np.float32), alpha=5.0) == 5.0


def test_image_and_per_image_counts_default_to_the_netvlad_reference():
    conf = ClusterConfig()
    assert conf.images_and_per_image(10_000) == (500, 100)  # 50k = 500 images x 100 (the reference)
    assert conf.images_and_per_image(40) == (40, 1250)  # a small database: more per image
    assert ClusterConfig(per_image=7, max_images=30).images_and_per_image(40) == (30, 7)
    assert "per_image" not in conf.key_fields()  # caches made before the setting still match
    assert ClusterConfig(per_image=7).key_fields()["per_image"] == 7
    with pytest.raises(MRNetVLADError, match="cluster.per_image"):
        ClusterConfig(per_image=0).validate()


@pytest.mark.parametrize("conf,expected", [
    (ClusterConfig(max_descriptors=160, min_per_image=20, max_images=4, niter=2), 160),  # 4 images x ceil(160 / 4)
    (ClusterConfig(max_descriptors=40, min_per_image=20, max_images=4, niter=2), 40),  # 4 x 20, then <= 40
    (ClusterConfig(max_descriptors=400, max_images=4, per_image=7, niter=2), 28),  # 4 images x 7
    (ClusterConfig(max_descriptors=20, max_images=4, per_image=7, niter=2), 20),  # capped by max_descriptors
])
def test_sampling_settings_decide_how_many_features_are_clustered(tmp_path, monkeypatch, conf, expected):
    import mrnetvlad.training.clustering as clustering

    seen = []

    def fake_kmeans(features, k, niter=100, seed=123):
        seen.append(features.shape)
        return np.ascontiguousarray(features[:k])

    monkeypatch.setattr(clustering, "kmeans", fake_kmeans)
    paths = _images(tmp_path, 6)
    model = MRNetVLAD({"num_clusters": 4, "scales": "1,2", "resize": [128, 96]})  # 6x8 + 3x4 = 60 positions
    build_vocabulary(model, paths, conf, progress=False)
    assert seen == [(expected, 512)]


def test_cluster_command_refuses_its_own_cache_of_other_settings(tmp_path, capsys):
    """``cluster --out v.npz`` again with other settings: refused with cluster's own way out."""
    from mrnetvlad.cli.main import main

    write_random_images(tmp_path / "q", 4)
    write_random_images(tmp_path / "d", 4, seed=1)
    base = ["cluster", "--dataset", f"traverses:{tmp_path / 'q'},{tmp_path / 'd'},0", "--out", str(tmp_path / "v.npz"),
            "--weights", "random", "--resize", "64x48", "--num-clusters", "4", "--niter", "3"]
    assert main([*base, "--scales", "1,2"]) == 0
    before = (tmp_path / "v.npz").read_bytes()
    assert main([*base, "--scales", "1"]) == 2
    err = capsys.readouterr().err
    assert "fitted on other scales; it is never replaced: write the new one to another --out" in err
    assert (tmp_path / "v.npz").read_bytes() == before


def test_cluster_twice_keeps_its_checkpoint_and_refuses_another_model(tmp_path, capsys):
    """The same ``cluster --checkpoint-out`` twice: the random encoder is drawn from the seed, so the
    re-run (reusing its vocabulary) makes the same model and leaves the file; another model
    (other resize, same vocabulary file name) never replaces it."""
    from mrnetvlad.cli.main import main

    write_random_images(tmp_path / "q", 3)
    write_random_images(tmp_path / "d", 3, seed=1)
    base = ["cluster", "--dataset", f"traverses:{tmp_path / 'q'},{tmp_path / 'd'},0", "--out", str(tmp_path / "v.npz"),
            "--checkpoint-out", str(tmp_path / "m.pth"), "--weights", "random", "--num-clusters", "4", "--niter", "3",
            "--scales", "1"]
    assert main([*base, "--resize", "64x48"]) == 0
    before = (tmp_path / "m.pth").read_bytes()
    assert main([*base, "--resize", "64x48"]) == 0  # unseeded, its random encoder was another one
    assert (tmp_path / "m.pth").read_bytes() == before
    (tmp_path / "v.npz").rename(tmp_path / "v1.npz")
    assert main([*base, "--resize", "96x72"]) == 2
    assert "checkpoint-out " in capsys.readouterr().err and (tmp_path / "m.pth").read_bytes() == before


def test_a_cache_written_meanwhile_is_not_replaced(tmp_path, monkeypatch):
    """Two runs fitting one new --vocabulary FILE at once: the later write used to replace the first."""
    import mrnetvlad.training.clustering as clustering

    cache, real = tmp_path / "v.npz", clustering.kmeans

    def another_run_writes_first(*args, **kwargs):
        cache.write_bytes(b"the other run's vocabulary")
        return real(*args, **kwargs)

    monkeypatch.setattr(clustering, "kmeans", another_run_writes_first)
    conf = ClusterConfig(max_descriptors=400, min_per_image=20, niter=2, batch_size=3)
    model = MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [64, 48]})
    with pytest.raises(MRNetVLADError, match="v.npz: another run wrote it while this one was fitting"):
        build_vocabulary(model, _images(tmp_path), conf, cache_file=cache, progress=False)
    assert cache.read_bytes() == b"the other run's vocabulary"
    assert sorted(p.name for p in tmp_path.iterdir() if p.name.startswith(".")) == []  # no temporary file left


def test_the_cache_key_names_the_images_not_the_path_typed(tmp_path, monkeypatch):
    """The same folder by another path (absolute, a symlink) has the same key; the folder with one
    image replaced has another; an earlier release's key (path as typed, no digest) still matches."""
    import json
    import os

    from mrnetvlad.training.vocabulary_key import cache_key, same_key

    monkeypatch.chdir(tmp_path)
    paths = _images(tmp_path, 3)
    os.symlink(paths[0].parent, tmp_path / "link")
    model, conf = MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [64, 48]}), ClusterConfig()
    key = cache_key(model, paths, conf)
    rel = [p.relative_to(tmp_path) for p in paths]
    assert cache_key(model, rel, conf) == key == cache_key(model, [tmp_path / "link" / p.name for p in paths], conf)
    old = json.loads(key)
    del old["images"]
    old["first"] = str(rel[0])  # as an earlier release stored it: the path as typed
    assert same_key(json.dumps(old, sort_keys=True), key)
    write_random_images(paths[0].parent, 1, seed=9, size=(60, 40))  # the first image replaced: another size
    assert not same_key(key, cache_key(model, paths, conf))
    random_a, random_b = (MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [64, 48], "weights": "random"})
                          for _ in range(2))  # two random encoders: "random (untrained)" names neither
    assert cache_key(random_a, paths, conf) != cache_key(random_b, paths, conf)
