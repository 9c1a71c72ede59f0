"""The one rule set that parses, overrides and serialises every configuration (datatools.config_io)."""

from __future__ import annotations

import dataclasses

import pytest

from datatools.config_io import apply_overrides, changed_keys, from_dict, parse_value, to_dict
from model.config import build_config
from model.train.train_config import build_train_config


@dataclasses.dataclass(frozen=True)
class _Inner:
    a: int = 1
    b: tuple[float, float] = (0.0, 1.0)

    def __post_init__(self) -> None:
        if self.b[0] > self.b[1]:
            raise ValueError("b must be increasing")


@dataclasses.dataclass(frozen=True)
class _Outer:
    flag: bool = False
    items: tuple[int, ...] = ()
    inner: _Inner = dataclasses.field(default_factory=_Inner)


@pytest.mark.parametrize("value, hint, expected", [
    ("3", int, 3), ("3_000", int, 3000), (" -1 ", int, -1), (7, int, 7),
    ("1e-4", float, 1e-4), (2, float, 2.0),
    ("true", bool, True), ("No", bool, False), ("1", bool, True), ("off", bool, False),
    ("x", str, "x"), ("1,2", tuple[int, ...], (1, 2)), ("", tuple[int, ...], ()), ("(1, 2)", tuple[int, int], (1, 2)),
    ([1, 2], tuple[float, float], (1.0, 2.0)),
])
def test_values_parse_to_the_hint(value, hint, expected):
    got = parse_value(value, hint, "k")
    assert got == expected and type(got) is type(expected)


@pytest.mark.parametrize("value, hint", [
    ("3.5", int), ("3.0", int), (3.0, int), (True, int), (True, float), ("maybe", bool), (1, bool), (1, str),
    ("1,", tuple[int, ...]), ("1,,2", tuple[int, ...]), ("1", tuple[int, int]), (1.0, tuple[float, float]),
])
def test_values_that_do_not_fit_are_refused(value, hint):
    with pytest.raises(ValueError, match="'k'"):
        parse_value(value, hint, "k")


def test_overrides_of_one_dataclass_are_applied_together():
    base = _Outer()
    # one at a time, b = (2, 1) would be refused on the way to (2, 3)
    cfg = apply_overrides(base, {"inner.b": "2,3", "flag": "yes", "items": "4,5"})
    assert cfg == _Outer(flag=True, items=(4, 5), inner=_Inner(b=(2.0, 3.0)))
    assert apply_overrides(base, {"inner": {"a": "5"}}).inner.a == 5
    with pytest.raises(ValueError, match=r"config key 'inner': b must be increasing"):
        apply_overrides(base, {"inner.b": "3,2"})
    with pytest.raises(ValueError, match=r"unknown config key 'inner.c'.*known: a, b"):
        apply_overrides(base, {"inner.c": "1"})
    with pytest.raises(ValueError, match="names a group"):
        apply_overrides(base, {"inner": "1"})
    with pytest.raises(ValueError, match="no sub-keys"):
        apply_overrides(base, {"flag.x": "1"})
    assert base == _Outer()


def test_dict_round_trip_and_unknown_keys():
    cfg = _Outer(flag=True, items=(1,), inner=_Inner(a=2))
    data = to_dict(cfg)
    assert data == {"flag": True, "items": [1], "inner": {"a": 2, "b": [0.0, 1.0]}}
    assert from_dict(_Outer, data) == cfg
    assert from_dict(_Outer, {"inner": {}}) == _Outer()
    with pytest.raises(ValueError, match=r"bogus.*known: a, b"):
        from_dict(_Outer, {"inner": {"bogus": 1}})


def test_changed_keys_names_every_field_that_differs_by_its_dotted_key():
    old = _Outer(flag=True, items=(1,), inner=_Inner(a=2))
    new = _Outer(flag=True, items=(1, 3), inner=_Inner(a=5))
    assert changed_keys(old, new) == [("items", [1], [1, 3]), ("inner.a", 2, 5)]
    assert changed_keys(old, to_dict(old), "cfg") == [] and changed_keys(new, old, "cfg")[1][0] == "cfg.inner.a"


def test_model_and_train_configs_share_the_rules():
    for bad in ("3.5", "3.0", "1,"):
        with pytest.raises(ValueError):
            build_config("tiny", {"model.num_gaussians": bad})
        with pytest.raises(ValueError):
            build_train_config({"steps": bad})
    assert build_config("tiny", {"model.num_gaussians": "3_000"}).model.num_gaussians == 3000
    assert build_train_config({"steps": "3_000"}).steps == 3000
    assert build_config("tiny", {"model.backbone.norm_eval": "yes"}).model.backbone.norm_eval is True
    assert build_train_config({"augment": "no"}).augment is False


def test_the_label_config_round_trips_by_the_same_rules():
    from labels.config import OccConfig
    from labels.heights import HeightConfig

    cfg = OccConfig(mode="faithful", heights=HeightConfig(recover=False, min_cells=12), ego_half_extent=(2, 2, 3))
    doc = cfg.to_dict()
    assert doc["grid"]["shape"] == list(cfg.grid.shape) and doc["ego_half_extent"] == [2.0, 2.0, 3.0]
    assert OccConfig.from_dict(doc) == cfg and doc["heights"] == to_dict(cfg.heights)
    with pytest.raises(ValueError, match="label config key 'poisson_depth' needs an integer"):
        OccConfig.from_dict({**doc, "poisson_depth": 10.0})
    with pytest.raises(ValueError, match="min_cells"):
        OccConfig.from_dict({**doc, "heights": {"min_cells": "many"}})
    with pytest.raises(ValueError, match="unknown label config keys"):
        OccConfig.from_dict({**doc, "poisson_dpeth": 10})
    with pytest.raises(ValueError, match="disagrees"):
        OccConfig.from_dict({**doc, "grid": {**doc["grid"], "shape": [1, 1, 1]}})
