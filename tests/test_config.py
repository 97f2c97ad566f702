import pytest
import yaml
from hypothesis import event, given, settings
from hypothesis import strategies as st
from pydantic import BaseModel

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import Config, load_config, parse_overrides, save_config
from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.path_names import check_name


@pytest.mark.parametrize("preset", ["synthetic", "smoke", "scannet"])
def test_presets_load(preset):
    cfg = load_config(f"configs/{preset}.yaml")
    assert cfg.name == preset
    assert cfg.data.image_size[0] % 32 == 0 and cfg.data.image_size[1] % 32 == 0


def test_scannet_preset_is_the_papers_protocol():
    cfg = load_config("configs/scannet.yaml")
    assert cfg.data.scenes == [f"scene000{i}" for i in range(5)]
    assert cfg.data.image_size == (320, 640)
    assert cfg.data.pretrain_frame_step == 100
    assert (cfg.adapt.lr_start, cfg.adapt.lr_max, cfg.adapt.lr_end) == (1e-6, 0.05, 1e-3)
    assert (cfg.adapt.momentum, cfg.adapt.weight_decay, cfg.adapt.batch_size) == (0.9, 4e-5, 8)
    assert cfg.adapt.epochs == 50 and cfg.adapt.replay.ratio == (4, 1)
    assert cfg.mapping.voxel_size == 0.03
    # 2-Pred → 3-Pred, and 2-FT in one round: the paper's columns
    assert [cfg.adapt.rounds_of(s) for s in ("replay", "finetune")] == [2, 1]


def test_rounds_per_strategy_or_for_all():
    cfg = load_config("configs/smoke.yaml", ["adapt.rounds={replay: 3}"])
    assert (cfg.adapt.rounds_of("replay"), cfg.adapt.rounds_of("avalanche:LwF")) == (3, 1)
    assert load_config("configs/smoke.yaml", ["adapt.rounds=2"]).adapt.rounds_of("finetune") == 2
    with pytest.raises(ConfigError, match="rounds"):
        load_config("configs/smoke.yaml", ["adapt.rounds={replay: 0}"])


def test_overrides_are_parsed_as_yaml_and_nested():
    cfg = load_config("configs/smoke.yaml", ["adapt.epochs=3", "data.scenes=[scene0001]"])
    assert cfg.adapt.epochs == 3
    assert cfg.data.scenes == ["scene0001"]
    assert parse_overrides(["a.b.c=1.5"]) == {"a": {"b": {"c": 1.5}}}


def test_unknown_key_names_key_file_and_valid_keys(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"adapt": {"epoch": 3}}))
    with pytest.raises(ConfigError) as e:
        load_config(bad)
    msg = str(e.value)
    assert "adapt.epoch" in msg and str(bad) in msg and "epochs" in msg and "strategies" in msg


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError, match="adapt.epochs"):
        load_config("configs/smoke.yaml", ["adapt.epochs=many"])
    with pytest.raises(ConfigError, match="multiples of 32"):
        load_config("configs/smoke.yaml", ["data.image_size=[100,160]"])


def test_malformed_override_is_a_config_error():
    with pytest.raises(ConfigError, match="key.sub=value"):
        parse_overrides(["adapt.epochs"])


def test_cli_reports_user_errors_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text("protocol: sideways\n")
    assert main(["generate", "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "protocol" in err and str(bad) in err and "Traceback" not in err
    assert main(["generate", "--config", str(tmp_path / "missing.yaml")]) == 2


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config("configs/smoke.yaml", ["adapt.epochs=2"])
    save_config(cfg, tmp_path / "config.yaml")
    again = load_config(tmp_path / "config.yaml")
    assert again == cfg
    assert again.hash() == cfg.hash() and cfg.hash() != Config().hash()


def test_label_space_is_fixed_to_nyu40(capsys):
    assert load_config("configs/smoke.yaml", ["model.num_classes=40"]).model.num_classes == 40
    with pytest.raises(ConfigError, match=r"model\.num_classes.*NYU40 \(40 classes\)"):
        load_config("configs/smoke.yaml", ["model.num_classes=20"])
    assert main(["generate", "--config", "configs/smoke.yaml", "model.num_classes=20"]) == 2
    assert "not supported" in capsys.readouterr().err


@pytest.mark.parametrize("name, cuda", [("auto", True), ("cuda:0", True), ("auto", False),
                                        ("cpu", True)])
def test_device_choice_and_cudnn_autotuning(name, cuda, monkeypatch):
    """``device: auto`` takes CUDA where there is one, and a CUDA device times cuDNN's
    convolution algorithms for the fixed image size; the CPU leaves that setting alone."""
    import torch

    from scenecl.benchmark.runtime.device import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    device = resolve_device(name)
    assert device.type == ("cuda" if cuda and name != "cpu" else "cpu")
    assert torch.backends.cudnn.benchmark == (device.type == "cuda")


def test_cuda_without_a_gpu_is_a_config_error(monkeypatch):
    import torch

    from scenecl.benchmark.runtime.device import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match="use device=auto"):
        resolve_device("cuda")


def test_overrides_may_follow_the_options_of_any_command():
    from scenecl.benchmark.cli.entry import parse_args

    args = parse_args(["bench", "executor", "a.b=1", "--config", "smoke", "c=[x]", "--repeats",
                       "1"])
    assert (args.target, args.config, args.repeats) == ("executor", "smoke", 1)
    assert args.overrides == ["a.b=1", "c=[x]"]
    assert parse_args(["run", "--config", "smoke", "seeds=[1]"]).overrides == ["seeds=[1]"]
    with pytest.raises(SystemExit):
        parse_args(["bench", "executor", "--config", "smoke", "not-an-override"])


@pytest.mark.parametrize("override, key, says", [
    ("seeds=[0, 1, 0]", "seeds", "0 listed more than once"),
    ("data.scenes=[scene0000, scene0000]", "data.scenes", "scene0000 listed more than once"),
    ("data.pretrain_scenes=[scene0100, scene0100]", "data.pretrain_scenes", "more than once"),
    ("data.image_size=[0, 0]", "data.image_size.0", "greater than or equal to 1"),
    ("synthetic.depth_size=[0, 128]", "synthetic.depth_size.0", "greater than or equal to 1"),
    ("seeds=[-1]", "seeds.0", "greater than or equal to 0"),
    ("pretrain.seed=4294967296", "pretrain.seed", "less than or equal to"),
    ("data.pretrain_scene_range=[706, 11]", "data.pretrain_scene_range", "above the last"),
    ("mapping.depth_min=5.0", "mapping", "depth_min (5.0) must be below depth_max (5.0)"),
    ("adapt.lr_start=0.1", "adapt", "lr_start (0.1) must be at most lr_max (0.05)"),
    ("adapt.lr_end=0.1", "adapt", "lr_end (0.1) must be at most lr_max (0.05)"),
    ("pretrain.lr_end=0.1", "pretrain", "lr_end (0.1) must be at most lr"),
    ("adapt.momentum=1.0", "adapt.momentum", "less than 1"),
    ("adapt.weight_decay=-1e-4", "adapt.weight_decay", "greater than or equal to 0"),
    ("pretrain.poly_power=-1", "pretrain.poly_power", "greater than or equal to 0"),
    ("adapt.urma.aux_lr_mult=0", "adapt.urma.aux_lr_mult", "greater than 0"),
    ("adapt.urma.lambda_unc=-0.1", "adapt.urma.lambda_unc", "greater than or equal to 0"),
    ("adapt.lr_max=.nan", "adapt.lr_max", "finite number"),
    ("synthetic.noise=.inf", "synthetic.noise", "finite number"),
])  # fmt: skip
def test_values_that_parse_but_mean_nothing_are_refused(override, key, says):
    with pytest.raises(ConfigError) as e:
        load_config("configs/smoke.yaml", [override])
    msg = str(e.value)
    assert "\n" not in msg and f"{key}: " in msg and says in msg, msg


def test_a_config_error_is_one_line_on_the_command_line(capsys):
    assert main(["run", "--config", "smoke", "protocol=sideways", "adapt.epoch=3"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("scenecl run: error: invalid config smoke")
    assert "protocol: Input should be 'independent', 'sequential' or 'online'" in line
    assert "unknown key 'adapt.epoch'" in line


# -- every override the schema can be given: accepted, or refused in one line -----------------
def _leaves(model: type[BaseModel], prefix: str = ""):
    """(dotted key, field) of every value of the schema."""
    for name, field in model.model_fields.items():
        ann = field.annotation
        if isinstance(ann, type) and issubclass(ann, BaseModel):
            yield from _leaves(ann, f"{prefix}{name}.")
        else:
            yield f"{prefix}{name}", field


LEAVES = dict(_leaves(Config))
# keys of no section, and folders (any string is a folder, and the checks below write nothing)
KEYS = [k for k in LEAVES if k not in ("runs_dir", "results_dir", "data.root", "data.cache_dir")
        ] + ["adapt.epoch", "nope", "seeds.x", "adapt.replay.ratio.0"]
NAMES = ["smoke", "scene0000", "scene0001", "finetune", "replay", "urma", "supervised", "rest",
         "auto", "cpu", "", ".", "..", "../x", "/tmp/x", "a/b", "x" * 101, "mypkg.nowhere:f"]
SCALARS = st.one_of(
    st.none(), st.booleans(), st.integers(-3, 40), st.sampled_from([64, 96, 2**32, 10**20]),
    st.floats(width=32), st.sampled_from(NAMES), st.text(max_size=6))
VALUES = st.recursive(SCALARS, lambda inner: st.lists(inner, max_size=3) | st.dictionaries(
    st.sampled_from(["replay", "finetune", "a"]), inner, max_size=2), max_leaves=5)


@st.composite
def overrides(draw) -> str:
    """``key=value``: a value the field's schema suggests (its default, a choice of its
    Literal, a bound of its range and next to it) or any YAML value, or text that is no YAML."""
    key = draw(st.sampled_from(KEYS))
    field = LEAVES.get(key)
    suggested = [] if field is None else [*_choices(field.annotation), *(
        b + d for m in field.metadata for a in ("ge", "gt", "le", "lt")
        if isinstance(b := getattr(m, a, None), int | float) for d in (-1, 0, 1e-9))]
    if field is not None and field.default_factory is None:
        suggested.append(field.default)
    pick = draw(st.integers(0, 9))
    if pick == 0:
        return f"{key}={draw(st.text(max_size=8))}"
    value = draw(st.sampled_from(suggested) if suggested and pick > 3 else VALUES)
    text = yaml.safe_dump(value, default_flow_style=True, width=10**6).strip()
    return f"{key}={text.removesuffix('...').strip()}"


def _choices(annotation) -> list:
    from typing import Literal, get_args, get_origin

    if get_origin(annotation) is Literal:
        return list(get_args(annotation))
    return [c for a in get_args(annotation) for c in _choices(a)]


@settings(max_examples=150, deadline=None)
@given(st.lists(overrides(), min_size=1, max_size=3),
       st.none() | st.sampled_from(NAMES) | st.text(max_size=6))
def test_any_override_is_accepted_or_refused_in_one_line(items, run_name):
    """What ``scenecl run`` checks before it plans (config, ranges, names, strategies), then the
    plan: it returns, or raises a UserError (the command's exit 2) of one line. Never another
    exception (a traceback)."""
    from scenecl.benchmark.cli.entry import parse_args
    from scenecl.benchmark.cli.run import check_run
    from scenecl.benchmark.errors import UserError
    from scenecl.benchmark.pipeline.job import plan

    argv = ["run", "--config", "smoke", *items]
    args = parse_args([*argv, f"--run-name={run_name}"] if run_name is not None else argv)
    try:
        cfg, name, specs = check_run(args)
        jobs = plan(cfg, specs)
    except UserError as e:
        assert str(e) and "\n" not in str(e), str(e)
        event("refused")
        return
    event("accepted")
    assert jobs and len({j.id for j in jobs}) == len(jobs)  # no job twice
    assert check_name(name, "run") == name
