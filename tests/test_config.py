from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import pytest

from dms_ray.config import (
    ConfigError,
    dump_yaml,
    flatten,
    from_dict,
    load_config,
    parse_overrides,
    read_yaml,
    replace,
)


@dataclass(frozen=True)
class Train:
    lr: float = 1e-4
    steps: int = 10
    amp: Literal["no", "bf16", "fp16"] = "no"


@dataclass(frozen=True)
class Job:
    name: str = "job"
    views: tuple[str, ...] = ("r",)
    crop: tuple[int, int] = (64, 128)
    model: str | None = None
    train: Train = field(default_factory=Train)


def test_defaults_yaml_and_overrides(tmp_path):
    p = tmp_path / "a.yaml"
    p.write_text("name: a\ntrain:\n  lr: 0.001\n")
    cfg = load_config(Job, p, ["train.steps=5", "views=r,ll", "crop=[32, 64]", "model=/x"])
    assert cfg == Job("a", ("r", "ll"), (32, 64), "/x", Train(1e-3, 5, "no"))
    with pytest.raises(AttributeError):
        cfg.name = "b"  # frozen


def test_int_is_accepted_for_float_but_not_reverse():
    assert from_dict(Job, {"train": {"lr": 1}}).train.lr == 1.0
    assert load_config(Job, None, ["train.lr=1e-4"]).train.lr == 1e-4  # YAML reads it as a string
    with pytest.raises(ConfigError, match="train.lr: expected a number, got 'fast'"):
        load_config(Job, None, ["train.lr=fast"])
    with pytest.raises(ConfigError, match="train.steps"):
        from_dict(Job, {"train": {"steps": 1.5}})


@pytest.mark.parametrize(
    "overrides, match",
    [
        (["train.lrr=1"], "unknown config key 'train.lrr'"),
        (["nope=1"], "unknown config key 'nope'"),
        (["train.amp=fp8"], "train.amp"),
        (["train.steps=many"], "train.steps: expected an integer"),
        (["crop=[1, 2, 3]"], "crop: expected 2 items"),
        (["train=3"], "train: expected a mapping"),
        (["noequals"], "expected KEY=VALUE"),
    ],
)
def test_errors_name_the_key(overrides, match):
    with pytest.raises(ConfigError, match=match):
        load_config(Job, None, overrides)


def test_missing_and_bad_files(tmp_path):
    with pytest.raises(ConfigError, match="missing.yaml: config file not found"):
        load_config(Job, tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="bad.yaml: not valid YAML"):
        read_yaml(bad)
    lst = tmp_path / "list.yaml"
    lst.write_text("- 1\n")
    with pytest.raises(ConfigError, match="list.yaml: top level must be a mapping"):
        read_yaml(lst)


def test_base_chain_and_cycle(tmp_path):
    (tmp_path / "base.yaml").write_text("name: base\ntrain:\n  lr: 0.5\n  steps: 3\n")
    (tmp_path / "debug.yaml").write_text("_base_: base.yaml\ntrain:\n  steps: 1\n")
    cfg = load_config(Job, tmp_path / "debug.yaml")
    assert (cfg.name, cfg.train.lr, cfg.train.steps) == ("base", 0.5, 1)
    (tmp_path / "x.yaml").write_text("_base_: y.yaml\n")
    (tmp_path / "y.yaml").write_text("_base_: x.yaml\n")
    with pytest.raises(ConfigError, match="circular"):
        read_yaml(tmp_path / "x.yaml")


def test_dump_round_trip_and_flatten(tmp_path):
    cfg = load_config(Job, None, ["views=[r, ll, rr]", "train.amp=bf16"])
    out = tmp_path / "resolved.yaml"
    dump_yaml(cfg, out)
    assert load_config(Job, out) == cfg
    flat = flatten(cfg)
    assert flat["train.amp"] == "bf16" and flat["views"] == "r,ll,rr" and flat["model"] is None


def test_replace_with_dotted_keys():
    cfg = replace(Job(), **{"train.lr": 2.0, "name": "z"})
    assert cfg.train.lr == 2.0 and cfg.name == "z" and cfg.train.steps == 10


def test_parse_overrides_nested():
    assert parse_overrides(["a.b.c=1", "a.d=x"]) == {"a": {"b": {"c": "1"}, "d": "x"}}


@dataclass(frozen=True)
class Typed:
    mode: Literal["auto", "no", "fp16"] = "auto"
    name: str = "n"
    flag: bool = False
    label: str | None = "x"
    count: int = 1
    sizes: tuple[int, ...] = (1,)


def test_override_values_are_typed_by_their_field():
    # YAML 1.1 would read no/on/1e3/007 as False/True/1000/7; the field decides instead
    cfg = load_config(Typed, None, ["mode=no", "name=on", "flag=yes", "label=null", "count=7",
                                    "sizes=2,3"])
    assert (cfg.mode, cfg.name, cfg.flag, cfg.label, cfg.count, cfg.sizes) == ("no", "on", True, None,
                                                                               7, (2, 3))
    assert load_config(Typed, None, ["name='null'", "label=none2", "sizes=[4, 5]"]) == Typed(
        name="null", label="none2", sizes=(4, 5))
    with pytest.raises(ConfigError, match="flag"):
        load_config(Typed, None, ["flag=maybe"])
    with pytest.raises(ConfigError, match="mode"):
        load_config(Typed, None, ["mode=bf16"])


@dataclass(frozen=True)
class Section:
    a: int = 1
    b: str = "class default"


@dataclass(frozen=True)
class WithSection:
    sec: Section = field(default_factory=lambda: Section(b="job default"))


def test_a_section_given_in_part_starts_from_the_fields_default():
    assert load_config(WithSection, None, ["sec.a=2"]).sec == Section(2, "job default")


@dataclass(frozen=True)
class Free:
    extra: dict[str, Any] = field(default_factory=dict)


def test_untyped_sections_read_override_values_as_yaml():
    cfg = load_config(Free, None, ["extra.train.lr=1e-3", "extra.name=x", "extra.use=[r, c]"])
    assert cfg.extra == {"train": {"lr": 1e-3}, "name": "x", "use": ["r", "c"]}
    assert "lr: 0.001" in dump_yaml(cfg)  # plain values, not override wrappers
