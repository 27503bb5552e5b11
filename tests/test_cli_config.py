"""Command line -> config: --config YAML first, flags given override it; presets; help texts."""

from __future__ import annotations

import argparse

import pytest

from mrnetvlad.cli.common import (
    EXPLICIT,
    _target,
    command_presets,
    conf_from_args,
    explicit_dests,
    load_command_preset,
)
from mrnetvlad.cli.main import build_parser, main
from mrnetvlad.config import from_dict
from mrnetvlad.errors import MRNetVLADError
from mrnetvlad.pipelines.evaluate import EvaluateConfig
from mrnetvlad.pipelines.extract import ExtractConfig


def parse(argv: list[str]):
    """Parsed arguments as ``main`` sees them (with the explicitly given dests)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    setattr(args, EXPLICIT, explicit_dests(parser, argv))
    return args


def subparsers():
    sub = next(a for a in build_parser()._actions if a.dest == "command")
    for name, p in sub.choices.items():
        yield name, p
        for action in p._actions:
            if action.dest == "plot_kind":
                yield from ((f"{name} {k}", q) for k, q in action.choices.items())


def test_yaml_then_given_flags(tmp_path):
    yml = tmp_path / "x.yaml"
    yml.write_text("variant: BR+MLR\nresize: 32x24\nbatch_size: 2\n")
    args = parse(["extract", "imgs", "--out", "o.h5", "--config", str(yml), "--variant", "BR+SPC",
                  "--batch-size", "8", "--float16"])
    conf = conf_from_args(ExtractConfig, args)
    assert conf.variant == "BR+SPC"  # given flag beats the YAML
    assert conf.batch_size == 8  # given even though it equals the default
    assert conf.resize == "32x24"  # the YAML beats a flag left at its default
    assert conf.dtype == "float16" and conf.weights == "auto"
    plain = conf_from_args(ExtractConfig, parse(["extract", "imgs", "--out", "o.h5"]))
    assert plain == ExtractConfig()
    yml.write_text("resize: [80, 60]\n")  # as a train YAML's model.resize is written: refused before
    assert conf_from_args(ExtractConfig, parse(["extract", "imgs", "--out", "o.h5", "--config", str(yml)])).resize == "80x60"


def test_a_checkpoint_is_described_at_its_size_unless_told(tmp_path):
    """`evaluate --checkpoint M` of a model made at 64x32 described at the 640x480 default (one log
    line; another R@1 than the run's test); the checkpoint's size now, a flag or YAML still wins."""
    from mrnetvlad.models.checkpoint import save_checkpoint
    from mrnetvlad.models.model import MRNetVLAD

    ckpt = tmp_path / "m.pth"
    save_checkpoint(MRNetVLAD({"num_clusters": 4, "scales": "1", "resize": [64, 32]}), ckpt)
    base = ["evaluate", "--dataset", "corridor", "--checkpoint", str(ckpt)]
    assert conf_from_args(EvaluateConfig, parse(base)).resize == "64x32"
    assert conf_from_args(EvaluateConfig, parse([*base, "--resize", "640x480"])).resize == "640x480"
    (tmp_path / "c.yaml").write_text("resize: 320x160\n")
    assert conf_from_args(EvaluateConfig, parse([*base, "--config", str(tmp_path / "c.yaml")])).resize == "320x160"
    assert conf_from_args(ExtractConfig, parse(["extract", "imgs", "--out", "f.h5"])).resize == "640x480"


def test_unknown_yaml_key_is_one_line(tmp_path, capsys):
    yml = tmp_path / "bad.yaml"
    yml.write_text("variant: BR\nresise: 32x24\n")
    code = main(["extract", str(tmp_path), "--out", str(tmp_path / "o.h5"), "--config", str(yml)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith(f"mrnetvlad extract: error: {yml}: resise: unknown field")


def test_index_params_merge_and_dataset_required(tmp_path, capsys):
    yml = tmp_path / "ev.yaml"
    yml.write_text("dataset: corridor\nindex: ivfpq\nindex_params: {nprobe: 4, nlist: 8}\n")
    conf = conf_from_args(EvaluateConfig, parse(["evaluate", "--config", str(yml), "--index-param", "nprobe=9",
                                                 "--variant", "BR", "--variant", "BR+SPC"]))
    assert conf.dataset == "corridor" and conf.index == "ivfpq"
    assert conf.index_params == {"nprobe": 9, "nlist": 8}
    assert conf.variants == ["BR", "BR+SPC"] and conf.top_k == 100
    assert main(["evaluate", "--weights", "random"]) == 2
    assert "evaluate: --dataset is required" in capsys.readouterr().err


def test_nested_config_fields():
    from mrnetvlad.pipelines.cluster import ClusterRunConfig

    args = parse(["cluster", "--dataset", "nordland64", "--out", "v.npz", "--num-clusters", "8", "--seed", "3",
                  "--frames", "0:100:5"])
    args.resize = [640, 480]
    conf = conf_from_args(ClusterRunConfig, args)
    assert conf.model.num_clusters == 8 and conf.cluster.seed == 3 and conf.cluster.batch_size == 8
    assert conf.frames == [0, 100, 5] and conf.model.scales == "1-10"


def test_train_scales_reach_the_model():
    from mrnetvlad.config import load_preset
    from mrnetvlad.pipelines.train import TrainConfig

    args = parse(["train", "--preset", "nordland64-smoke", "--out", "run", "--scales", "1,2", "--epochs", "1"])
    conf = conf_from_args(TrainConfig, args, base=load_preset("nordland64-smoke"))
    assert conf.model.scales == "1,2" and conf.epochs == 1
    assert conf.model.num_clusters == 16  # from the preset


def test_a_number_of_scales_in_a_config_is_the_levels_one_to_l(tmp_path):
    # YAML's `scales: 3` became the text "3", the single factor 3, not parse_scales(3)'s 1..3
    from mrnetvlad.models.config import ModelConfig

    for data, shown in (({"scales": 3}, "1-3"), ({"scales": [1, 2, 4]}, "1,2,4"), ({"scales": "3"}, "3")):
        assert from_dict(EvaluateConfig, {"dataset": "corridor", **data}).scales == shown
    model = from_dict(ModelConfig, {"scales": 3})
    model.validate()
    assert model.scales == "1-3"
    with pytest.raises(MRNetVLADError, match="scales: L must be >= 1"):
        from_dict(EvaluateConfig, {"dataset": "corridor", "scales": 0})
    with pytest.raises(MRNetVLADError, match="scales: expected"):
        from_dict(EvaluateConfig, {"dataset": "corridor", "scales": {"a": 1}})


@pytest.mark.parametrize("command,conf_class", [("extract", ExtractConfig), ("evaluate", EvaluateConfig)])
def test_shipped_presets_load(command, conf_class):
    names = command_presets(command)
    assert len(names) >= 2
    for name in names:
        from_dict(conf_class, load_command_preset(command, name))
    with pytest.raises(MRNetVLADError, match=f"preset: unknown 'nope' for {command}, expected one of {names[0]}"):
        load_command_preset(command, "nope")


def test_preset_then_flags():
    conf = conf_from_args(EvaluateConfig, parse(["evaluate", "--preset", "corridor", "--resize", "160x120"]))
    assert conf.dataset == "corridor" and conf.variants == ["BR", "BR+MLR", "BR+SPC"]
    assert conf.resize == "160x120"


def test_main_takes_conf_first_as_dict_or_dataclass(tmp_path):
    from mrnetvlad.pipelines.extract import main as extract

    with pytest.raises(MRNetVLADError, match="variantz: unknown field"):
        extract({"variantz": "BR"}, tmp_path, tmp_path / "o.h5")
    for conf in ({"variant": "BR+MLR"}, ExtractConfig(variant="BR+MLR")):
        with pytest.raises(MRNetVLADError, match="no image files"):
            extract(conf, tmp_path, tmp_path / "o.h5")


def test_every_help_shows_defaults_and_no_double_percent():
    seen = 0
    for name, p in subparsers():
        text = p.format_help()
        assert "%%" not in text, name
        assert "(default: None)" not in text, name
        seen += "(default: " in text
    assert seen >= 10


def test_help_lists_the_registries():
    from mrnetvlad.data.registry import list_datasets, spec_forms
    from mrnetvlad.pipelines.methods import method_names
    from mrnetvlad.retrieval.search import index_types

    text = " ".join(dict(subparsers())["evaluate"].format_help().split())
    for item in [*method_names(), *spec_forms(), *list_datasets(), *index_types()]:
        assert item in text, item
    assert "(default: mrnetvlad)" in text and "(default: flat)" in text


#: options of each config-driven command that are no config field: the command's run() reads them
RUN_OPTIONS = {
    "demo": {"data", "out", "config"}, "extract": {"out", "config", "preset"}, "evaluate": {"json", "config", "preset"},
    "pairs": {"queries", "db", "out", "config"}, "rank": {"out", "config"}, "table": {"dataset_specs", "out", "config"},
    "cluster": {"out", "checkpoint_out", "config"}, "fit-pca": {"checkpoint", "out", "config"},
    "export": {"out", "config"}, "map build": {"out", "config"}, "plot resolution": {"out", "config"},
    "train": {"config", "preset", "out", "resume", "no_progress"},
    "map add": set(), "map query": {"json", "pairs"},
}


def test_every_option_reaches_the_config():
    """An option that maps to no config field is dropped without a word (rank's and cluster's
    --precision once were): each command's options are config fields or read by its run()."""
    from mrnetvlad.pipelines.cluster import ClusterRunConfig
    from mrnetvlad.pipelines.demo import DemoConfig
    from mrnetvlad.pipelines.export import ExportConfig
    from mrnetvlad.pipelines.figures import SensitivityConfig
    from mrnetvlad.pipelines.fit_pca import FitPCAConfig
    from mrnetvlad.pipelines.maps import MapAddConfig, MapBuildConfig, MapQueryConfig
    from mrnetvlad.pipelines.pairs import PairsConfig
    from mrnetvlad.pipelines.rank import RankConfig
    from mrnetvlad.pipelines.table import TableConfig
    from mrnetvlad.pipelines.train import TrainConfig

    classes = {"demo": DemoConfig, "extract": ExtractConfig, "evaluate": EvaluateConfig, "pairs": PairsConfig,
               "rank": RankConfig, "table": TableConfig, "cluster": ClusterRunConfig, "fit-pca": FitPCAConfig,
               "export": ExportConfig, "map build": MapBuildConfig, "plot resolution": SensitivityConfig,
               "train": TrainConfig, "map add": MapAddConfig, "map query": MapQueryConfig}
    parsers = dict(subparsers())
    map_sub = next(a for a in parsers["map"]._actions if isinstance(a, argparse._SubParsersAction))
    for name in ("build", "add", "query"):
        parsers[f"map {name}"] = map_sub.choices[name]
    for command, cls in classes.items():
        dropped = {a.dest for a in parsers[command]._actions
                   if a.option_strings and a.dest != "help" and _target(cls, a.dest) is None}
        assert dropped == RUN_OPTIONS[command], command


def test_vocabulary_seed_is_its_own_option():
    from mrnetvlad.pipelines.cluster import ClusterRunConfig
    from mrnetvlad.pipelines.demo import DemoConfig
    from mrnetvlad.pipelines.rank import RankConfig
    from mrnetvlad.training.clustering import ClusterConfig

    default = ClusterConfig().seed
    base = ["--dataset", "nordland64"]
    assert conf_from_args(EvaluateConfig, parse(["evaluate", *base, "--seed", "4"])).cluster.seed == default
    assert conf_from_args(EvaluateConfig, parse(["evaluate", *base, "--vocabulary-seed", "5"])).cluster.seed == 5
    assert conf_from_args(DemoConfig, parse(["demo", "--vocabulary-seed", "6"])).cluster.seed == 6
    assert DemoConfig().cluster.seed == default
    folders = ["q", "db", "--out", "o"]
    assert conf_from_args(ExtractConfig, parse(["extract", "d", "--out", "f.h5", "--vocabulary-seed", "7"])).cluster.seed == 7
    assert conf_from_args(RankConfig, parse(["rank", *folders, "--vocabulary-seed", "8"])).cluster.seed == 8
    assert conf_from_args(RankConfig, parse(["rank", *folders])).cluster.seed == default

    def cluster(*extra):
        args = parse(["cluster", *base, "--out", "v.npz", *extra])
        args.resize = [640, 480]  # as cluster's run() gives it to ModelConfig
        return conf_from_args(ClusterRunConfig, args).cluster.seed

    assert cluster() == default  # as evaluate's (was 0)
    assert cluster("--seed", "3") == 3 and cluster("--vocabulary-seed", "2") == 2  # --seed: the old spelling


@pytest.mark.parametrize("argv", [["cluster", "--dataset", "x", "--out", "v.npz", "--checkpoint", "m.pth"],
                                  ["plot", "clusters", "i.png", "--out", "o.png", "--batch-size", "2"]])
def test_options_a_command_cannot_use_are_refused(argv, capsys):
    """Left out, and no prefix of another option either (``cluster --checkpoint`` was once taken
    as ``--checkpoint-out``: the file named would have been overwritten)."""
    with pytest.raises(SystemExit) as exc:
        parse(argv)
    assert exc.value.code == 2
    assert "unrecognized arguments" in capsys.readouterr().err


@pytest.mark.parametrize("extra,shown", [(["--scales", "1,2"], "--scales 1,2"), (["--backbone", "resnet50"], "--backbone resnet50"),
                                         (["--preset", "nordland64-smoke"], "--preset nordland64-smoke"),
                                         (["--out", "elsewhere"], "--out elsewhere")])
def test_resumed_training_refuses_what_would_change_it(tmp_path, capsys, extra, shown):
    """A resumed run keeps the settings it was started with; these were once dropped without a word."""
    from mrnetvlad.cli.main import main

    assert main(["train", "--resume", str(tmp_path / "run"), *extra]) == 2
    err = capsys.readouterr().err
    assert f"{shown} is not used" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "run").exists() and not (tmp_path / "elsewhere").exists()


@pytest.mark.parametrize("extra,msg", [(["--batch-size", "0"], "--batch-size: expected >= 1, got 0"),
                                       (["--image-root", "/nonexistent/images"], "not a folder")])
def test_serve_refuses_at_start_what_would_fail_each_request(tmp_path, capsys, extra, msg):
    """Checked before the map is opened or a port bound (each query would have failed instead)."""
    from mrnetvlad.cli.main import main

    assert main(["serve", str(tmp_path / "map"), *extra]) == 2
    assert msg in capsys.readouterr().err


def test_yaml_key_twice_is_refused_and_merge_keys_still_override(tmp_path):
    """PyYAML keeps the last of two equal keys: the first setting typed was dropped without a word."""
    from mrnetvlad.config import load_yaml

    (tmp_path / "m.yaml").write_text("base: &b {lr: 0.1, epochs: 2}\nrun:\n  <<: *b\n  lr: 0.01\n")
    assert load_yaml(tmp_path / "m.yaml")["run"] == {"lr": 0.01, "epochs": 2}
    (tmp_path / "t.yaml").write_text("model:\n  resize: 64x48\nlr: 0.1\nmodel:\n  resize: 80x60\n")
    with pytest.raises(MRNetVLADError, match=r"t.yaml: not valid YAML \(key 'model' given twice \(line 4\)\)"):
        load_yaml(tmp_path / "t.yaml")


def test_yaml_floats_without_a_dot_and_nested_field_names(tmp_path):
    """PyYAML (YAML 1.1) reads `lr: 1e-3` as the string '1e-3', which was refused as not a number;
    `mining: hard` was refused as 'mining.: expected a mapping'."""
    from mrnetvlad.pipelines.train import TrainConfig

    assert from_dict(TrainConfig, {"lr": "1e-3"}).lr == 0.001
    with pytest.raises(MRNetVLADError, match="^mining: expected a mapping, got str$"):
        from_dict(TrainConfig, {"mining": "hard"})
    with pytest.raises(MRNetVLADError, match="lr: expected a number, got 'fast'"):
        from_dict(TrainConfig, {"lr": "fast"})


def test_a_training_set_that_cannot_train_is_refused_before_any_work():
    """Without positions, or where no query has both a positive and a negative (infinite radii),
    the refusal came after the prefix cache and the k-means (two minutes)."""
    import numpy as np

    from mrnetvlad.data.dataset import Dataset
    from mrnetvlad.training.mining import MiningConfig
    from mrnetvlad.training.trainer import check_trainable

    names = [f"{i}.png" for i in range(6)]
    pos = [np.array([i]) for i in range(6)]
    with pytest.raises(MRNetVLADError, match="training needs query and database positions"):
        check_trainable(Dataset(name="nogps", queries=names, database=names, positives=pos), MiningConfig())
    xy = np.stack([np.arange(6) * 30.0, np.zeros(6)], 1)
    ds = Dataset(name="line", queries=names, database=names, positives=pos, query_positions=xy, db_positions=xy)
    check_trainable(ds, MiningConfig())
    with pytest.raises(MRNetVLADError, match="no query has both a positive and a negative"):
        check_trainable(ds, MiningConfig(pos_radius=float("inf"), neg_radius=float("inf")))
