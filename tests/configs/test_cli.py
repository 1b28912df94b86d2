"""The shared command-line parser: typing from the field types, unknown-key suggestions, config
files with override precedence, one-line errors, and the field docstrings ``--help`` shows."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import pytest

from stemvla.configs import cli
from stemvla.configs.cli import ConfigError
from stemvla.configs.rl import RLConfig, rl_config
from stemvla.configs.train import TrainConfig, train_config


@dataclass
class Inner:
    lr: float = 1e-3
    """Learning rate."""
    betas: tuple[float, float] = (0.9, 0.95)
    """Two betas."""


@dataclass
class Cfg:
    steps: int = 10
    """Optimizer steps."""
    amp: bool = False
    """Autocast."""
    name: str = "run"
    """A name."""
    kind: Literal["dit", "flow"] = "dit"
    """The head."""
    tasks: tuple[int, ...] = (0,)
    """Task ids."""
    ids: list[int] | None = None
    """Optional ids."""
    limit: int | None = None
    """Optional limit."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Free entries."""
    optim: Inner = field(default_factory=Inner)
    """Nested section."""


def apply(**overrides: Any) -> Cfg:
    return cli.apply_overrides(Cfg(), overrides)


def test_scalars_are_typed_by_their_fields() -> None:
    cfg = apply(steps="3", amp="true", name="42", kind="flow", **{"optim.lr": "3e-4"})
    assert (cfg.steps, cfg.amp, cfg.name, cfg.kind, cfg.optim.lr) == (3, True, "42", "flow", 3e-4)
    assert type(apply(**{"optim.lr": "1"}).optim.lr) is float
    assert apply(amp="no").amp is False and apply(amp=True).amp is True
    assert apply(steps=7).steps == 7  # a typed value (a config file's) is checked, not parsed


@pytest.mark.parametrize(
    "key, value, expected",
    [
        ("steps", "ten", "steps: expected an int, got 'ten'"),
        ("steps", "3.5", "steps: expected an int, got '3.5'"),
        ("steps", True, "steps: expected an int, got True"),
        ("steps", 2.0, "steps: expected an int, got 2.0"),
        ("amp", "maybe", "amp: expected a bool (true/false), got 'maybe'"),
        ("kind", "dif", "kind: expected one of 'dit', 'flow', got 'dif'"),
        ("optim.lr", "fast", "optim.lr: expected a float, got 'fast'"),
        ("name", 3, "name: expected a string, got 3"),
        ("tasks", "(1,x)", "tasks: expected a tuple[int, ...]"),
        ("optim.betas", "(0.9,)", "optim.betas: expected a tuple[float, float]"),
        ("limit", "many", "limit: expected an int or none, got 'many'"),
        ("optim", "3", "optim: a section; set its keys"),
    ],
)
def test_bad_values_fail_in_one_line_naming_key_expected_and_got(key: str, value: Any, expected: str) -> None:
    with pytest.raises(ConfigError) as exc:
        apply(**{key: value})
    assert str(exc.value).startswith(expected) and "\n" not in str(exc.value)


def test_tuples_lists_optional_and_dict_entries() -> None:
    assert apply(tasks="(1,2,4)").tasks == (1, 2, 4)
    assert apply(tasks="[0,2]").tasks == (0, 2) and apply(tasks="0,2").tasks == (0, 2)
    assert apply(tasks="3").tasks == (3,) and apply(tasks=["5", "6"]).tasks == (5, 6)
    assert apply(**{"optim.betas": "(0.8, 0.9)"}).optim.betas == (0.8, 0.9)
    assert apply(ids="1,2").ids == [1, 2] and apply(ids="none").ids is None
    assert apply(limit="null").limit is None and apply(limit="4").limit == 4
    assert apply(**{"extra.a.b": "2", "extra.c": "x"}).extra == {"a.b": 2, "c": "x"}
    assert apply(extra='{"k": [1, 2]}').extra == {"k": [1, 2]}
    assert apply(optim={"lr": "0.5"}).optim.lr == 0.5  # a nested table (config file) sets its keys


def test_container_text_is_parsed_never_executed(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    payload = f"(__import__('pathlib').Path({str(marker)!r}).touch(),)"
    with pytest.raises(ConfigError, match="tasks: expected"):
        apply(tasks=payload)
    assert apply(**{"extra.x": payload}).extra["x"] == payload  # untyped entries keep unparsable text
    assert not marker.exists()


def test_unknown_keys_name_the_closest_valid_key() -> None:
    with pytest.raises(
        ConfigError, match=r"unknown config key 'optim.lrr'; the closest valid key is 'optim.lr'"
    ):
        apply(**{"optim.lrr": "1"})
    with pytest.raises(ConfigError, match=r"unknown config key 'stpes'; the closest valid key is 'steps'"):
        apply(stpes="1")
    with pytest.raises(ConfigError, match=r"'train.iterationz'; the closest valid key is 'train.iterations'"):
        rl_config("quick", **{"train.iterationz": "3"})
    with pytest.raises(
        ConfigError, match=r"'model.backbone.num_layerz'; the closest .* 'model.backbone.num_layers'"
    ):
        train_config("quick", **{"model.backbone.num_layerz": "3"})


def test_model_keys_are_typed_by_the_model_config() -> None:
    cfg = train_config("quick", **{"model.backbone.num_layers": "3", "model.geometry.layers": "(1,2)"})
    assert cfg.model_overrides == {"camera_size": 128, "backbone.num_layers": 3, "geometry.layers": (1, 2)}
    with pytest.raises(ConfigError, match=r"^model.backbone.num_layers: expected an int, got 'three'$"):
        train_config("quick", **{"model.backbone.num_layers": "three"})
    rl = rl_config("quick", **{"model.overrides.camera_size": "64", "model.overrides.use_fsgwp": "false"})
    assert rl.model.overrides == {"camera_size": 64, "use_fsgwp": False}
    with pytest.raises(ConfigError, match=r"^model.overrides.camera_size: expected an int, got 'big'$"):
        rl_config("quick", **{"model.overrides": {"camera_size": "big"}})


def test_command_line_words() -> None:
    line = cli.parse_command_line(
        ["quick", "steps=3", "--name", "x", "--amp", "--tasks", "1", "2", "--optim.lr=0.1", "--no-amp"],
        Cfg(),
        presets={"quick": Cfg},
    )
    assert line.preset == "quick" and not line.help
    assert line.overrides == {
        "steps": "3",
        "name": "x",
        "amp": "false",
        "tasks": ["1", "2"],
        "optim.lr": "0.1",
    }
    assert cli.parse_command_line(["--steps", "-1", "-h"], Cfg()).help
    assert cli.parse_command_line(["preset=quick"], Cfg(), presets={"quick": Cfg}).preset == "quick"
    with pytest.raises(ConfigError, match=r"expected key=value, got 'oops'"):
        cli.parse_command_line(["quick", "oops"], Cfg(), presets={"quick": Cfg})
    with pytest.raises(
        ConfigError, match=r"unknown preset 'quik'; choose one of quick, slow \(closest: 'quick'\)"
    ):
        cli.parse_command_line(["quik"], Cfg(), presets={"quick": Cfg, "slow": Cfg})
    line = cli.parse_command_line(["runs/a", "runs/b", "out=t.md"], Cfg(), max_positionals=5)
    assert line.positionals == ["runs/a", "runs/b"] and line.overrides == {"out": "t.md"}


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_config_file_then_later_words_override_it(tmp_path: Path, suffix: str) -> None:
    path = tmp_path / f"run{suffix}"
    if suffix == ".json":
        path.write_text(json.dumps({"steps": 5, "name": "file", "optim": {"lr": 0.5}, "tasks": [1, 2]}))
    else:
        path.write_text('steps = 5\nname = "file"\ntasks = [1, 2]\n[optim]\nlr = 0.5\n')
    line = cli.parse_command_line([f"config={path}", "name=cli", "--optim.lr", "0.25"], Cfg())
    cfg = cli.apply_overrides(Cfg(), line.overrides)
    assert (cfg.steps, cfg.name, cfg.optim.lr, cfg.tasks) == (5, "cli", 0.25, (1, 2))
    earlier = cli.parse_command_line(
        ["name=cli", "--config", str(path)], Cfg()
    )  # the file comes later: it wins
    assert cli.apply_overrides(Cfg(), earlier.overrides).name == "file"


def test_config_file_errors_are_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("steps = \n")
    with pytest.raises(ConfigError, match=r"bad.toml: not valid TOML"):
        cli.load_config_file(bad)
    (tmp_path / "a.yaml").write_text("steps: 1")
    with pytest.raises(ConfigError, match=r"expected a .json or .toml file, got '.yaml'"):
        cli.load_config_file(tmp_path / "a.yaml")
    with pytest.raises(ConfigError, match=r"missing.json: cannot read it"):
        cli.load_config_file(tmp_path / "missing.json")
    typed = tmp_path / "typed.json"
    typed.write_text(json.dumps({"steps": "ten"}))
    line = cli.parse_command_line([f"config={typed}"], Cfg())
    with pytest.raises(ConfigError, match=r"^steps: expected an int, got 'ten'$"):
        cli.apply_overrides(Cfg(), line.overrides)


def test_recipe_errors_name_the_recipe() -> None:
    from stemvla.recipes import online_finetune

    with pytest.raises(ConfigError) as exc:
        online_finetune.parse_args(["quick", "train.iterations=ten"])
    assert str(exc.value) == "online_finetune: train.iterations: expected an int, got 'ten'"


@pytest.mark.parametrize("root", [TrainConfig(), RLConfig()], ids=["train", "rl"])
def test_every_config_field_has_a_help_text(root: Any) -> None:
    missing = [k.name for k in cli.config_keys(root) if not k.help]
    assert not missing, missing
    sections = [getattr(root, f.name) for f in dataclasses.fields(root)]
    for section in [root, *(s for s in sections if dataclasses.is_dataclass(s))]:
        docs = cli.field_docs(type(section))
        assert set(docs) >= {f.name for f in dataclasses.fields(section)}, type(section).__name__


def test_type_names_and_docstring_sources() -> None:
    assert cli.type_name(dict[str, Any]) == "dict[str, any]"
    assert cli.type_name(Literal["", "swap"]) == "'' | 'swap'"
    assert cli.field_docs(Cfg)["optim"] == "Nested section."
    from stemvla.modules.image_encoder import ImageEncoderConfig

    docs = cli.field_docs(ImageEncoderConfig)  # a Google-style ``Attributes:`` section
    assert docs["num_latents"] == "resampler tokens per camera."
    assert docs["patch_size"] == "side of a square ViT patch in pixels."
    assert docs["image_mean"] != docs["image_std"]
