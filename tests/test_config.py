import pytest
import yaml

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import Config, load_config, parse_overrides, save_config
from scenecl.benchmark.errors import ConfigError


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

    from scenecl.benchmark.device import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    device = resolve_device(name)
    assert device.type == ("cuda" if cuda and name != "cpu" else "cpu")
    assert torch.backends.cudnn.benchmark == (device.type == "cuda")


def test_cuda_without_a_gpu_is_a_config_error(monkeypatch):
    import torch

    from scenecl.benchmark.device import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ConfigError, match="use device=auto"):
        resolve_device("cuda")


def test_overrides_may_follow_the_options_of_any_command():
    from scenecl.benchmark.cli import parse_args

    args = parse_args(["bench", "executor", "a.b=1", "--config", "smoke", "c=[x]", "--repeats",
                       "1"])
    assert (args.target, args.config, args.repeats) == ("executor", "smoke", 1)
    assert args.overrides == ["a.b=1", "c=[x]"]
    assert parse_args(["run", "--config", "smoke", "seeds=[1]"]).overrides == ["seeds=[1]"]
    with pytest.raises(SystemExit):
        parse_args(["bench", "executor", "--config", "smoke", "not-an-override"])


def test_a_config_error_is_one_line_on_the_command_line(capsys):
    assert main(["run", "--config", "smoke", "protocol=sideways", "adapt.epoch=3"]) == 2
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line.startswith("scenecl run: error: invalid config smoke")
    assert "protocol: Input should be 'independent' or 'sequential'" in line
    assert "unknown key 'adapt.epoch'" in line
