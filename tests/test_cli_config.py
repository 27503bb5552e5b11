"""Command line -> config: --config YAML first, flags given override it; presets; help texts."""

from __future__ import annotations

import pytest

from mrnetvlad.cli.common import (
    EXPLICIT,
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
