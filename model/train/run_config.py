"""A training run's whole configuration (model, loss, trainer) from a preset, a file and overrides.

``gaussianad-train --config`` names a preset (``tiny``, ``paper``) or a file, JSON (``.json``) or
YAML (``.yaml`` / ``.yml``), that holds up to four sections::

    {"preset": "tiny",                                   # optional, default tiny
     "model": {"num_gaussians": 2048, "grid": {"voxel_size": [1, 1, 1]}},
     "loss": {"occ_weight": 2},
     "train": {"lr": 1e-4, "steps": 200}}

``model``, ``loss`` and ``train`` take the keys of the ``model.*``, ``loss.*`` and ``train.*``
overrides (a group as a mapping of its fields), applied on top of the preset and its trainer
defaults; the command line's overrides go on top of the file. A run's own record,
``RUN/config.json``, is such a file too: there ``model`` holds the preset's ``name`` beside
``model`` and ``loss``, and ``data`` and ``sparse_conv`` describe the run (they are not settings and
are not read), so ``--config RUN/config.json`` repeats the run. :meth:`RunConfig.to_dict` writes the
plain form, which reads back to the same configuration.

Every value is parsed and checked by :mod:`datatools.config_io`'s rules; an unknown key is an error
that names the file and lists the valid keys.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional, Union

from model.config import GaussianADConfig, build_config, config_to_dict, override_config, preset_names
from model.train.train_config import TrainConfig, build_train_config, preset_train_config

__all__ = ["RunConfig", "DEFAULT_PRESET", "CONFIG_SUFFIXES", "FILE_SECTIONS", "RECORD_SECTIONS",
           "read_config_file", "resolve_run_config"]

DEFAULT_PRESET = "tiny"
"""The preset of a run that names none (the command line's default, and a file without ``preset``)."""
CONFIG_SUFFIXES: tuple[str, ...] = (".json", ".yaml", ".yml")
"""Endings of a configuration file (anything else given to ``--config`` must be a preset name)."""
FILE_SECTIONS: tuple[str, ...] = ("preset", "model", "loss", "train")
"""Top-level keys of a configuration file."""
RECORD_SECTIONS: tuple[str, ...] = ("model", "train", "data", "sparse_conv")
"""Top-level keys of a run's record ``RUN/config.json`` (``data`` and ``sparse_conv`` are not read)."""
_RECORD_MODEL = ("name", "model", "loss")


@dataclass(frozen=True)
class RunConfig:
    """The configuration of one training run.

    Attributes:
        model: the preset's name with the model and loss configuration.
        train: the trainer's.
    """

    model: GaussianADConfig
    train: TrainConfig

    def to_dict(self) -> dict[str, Any]:
        """``{"preset", "model", "loss", "train"}``, plain JSON-able data; a file of it reads back
        (:func:`resolve_run_config`) to this configuration."""
        return {"preset": self.model.name, "model": config_to_dict(self.model.model),
                "loss": config_to_dict(self.model.loss), "train": self.train.to_dict()}


def read_config_file(path: Union[str, Path]) -> dict[str, Any]:
    """The sections of a configuration file, in the plain form: ``{"preset", "model", "loss", "train"}``
    (a run record's ``model.name`` becomes ``preset``; its ``data`` and ``sparse_conv`` are dropped).

    Raises:
        ValueError: the file does not exist or does not parse (JSON, or YAML, which needs PyYAML), or
            its top level is not a mapping of the known sections; the message names the file.
    """
    path = Path(path)
    if path.suffix.lower() not in CONFIG_SUFFIXES:
        raise ValueError(f"config file {path}: expected a {', '.join(CONFIG_SUFFIXES)} file")
    if not path.is_file():
        raise ValueError(f"config file {path} does not exist")
    text = path.read_text(encoding="utf-8")
    if path.suffix.lower() == ".json":
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f"config file {path} is not valid JSON: {exc}") from None
    else:
        try:
            import yaml
        except ImportError:
            raise ValueError(f"config file {path}: reading YAML needs the PyYAML package (pip install pyyaml); "
                             "or write the file as JSON") from None
        try:
            doc = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            raise ValueError(f"config file {path} is not valid YAML: {exc}") from None
    return _sections(doc if doc is not None else {}, path)


def _sections(doc: Any, path: Path) -> dict[str, Any]:
    if not isinstance(doc, Mapping):
        raise ValueError(f"config file {path}: the top level must be a mapping of {', '.join(FILE_SECTIONS)}, "
                         f"got {type(doc).__name__}")
    model = doc.get("model", {})
    if not (isinstance(model, Mapping) and "name" in model):
        _known(doc, FILE_SECTIONS, path, "")
        return {"preset": doc.get("preset", DEFAULT_PRESET), "model": model, "loss": doc.get("loss", {}),
                "train": doc.get("train", {})}
    # A run's record: its model section is a whole GaussianADConfig (name, model, loss).
    _known(doc, RECORD_SECTIONS, path, " (a run's record: its model section holds name, model and loss)")
    _known(model, _RECORD_MODEL, path, " (a run's record)", "model.")
    return {"preset": model["name"], "model": model.get("model", {}), "loss": model.get("loss", {}),
            "train": doc.get("train", {})}


def _known(doc: Mapping, keys: tuple[str, ...], path: Path, what: str, prefix: str = "") -> None:
    unknown = [k for k in doc if k not in keys]
    if unknown:
        raise ValueError(f"config file {path}: unknown key {prefix}{unknown[0]!r}{what}; the keys are "
                         f"{', '.join(prefix + k for k in keys)}")


def resolve_run_config(config: Union[str, Path, None] = None,
                       model_overrides: Optional[Mapping[str, Any]] = None,
                       train_overrides: Optional[Mapping[str, Any]] = None) -> RunConfig:
    """A preset name or a configuration file, with overrides on top.

    Args:
        config: a preset name (:func:`model.config.preset_names`), the path of a configuration file
            (a name ending in one of :data:`CONFIG_SUFFIXES`), or None for :data:`DEFAULT_PRESET`.
        model_overrides: ``{"model.num_gaussians": "64", "loss.occ_weight": "2"}``, applied after the file.
        train_overrides: ``{"train.lr": "1e-4"}``, applied after the file.
    Returns:
        The validated configuration: the preset, its trainer defaults
        (:func:`model.train.train_config.preset_train_config`), the file's sections, the overrides.
    Raises:
        ValueError: an unknown preset, a file that is missing or does not parse, an unknown key or a
            bad value (a file's problems name the file; unknown keys list the valid ones).
    """
    name = DEFAULT_PRESET if config is None else str(config)
    if name in preset_names():
        model_cfg, train_cfg = build_config(name), preset_train_config(name)
    elif Path(name).suffix.lower() in CONFIG_SUFFIXES:
        model_cfg, train_cfg = _from_file(Path(name))
    else:
        raise ValueError(f"{name!r} is neither a preset ({', '.join(repr(p) for p in preset_names())}) nor a "
                         f"config file ({', '.join(CONFIG_SUFFIXES)})")
    return RunConfig(override_config(model_cfg, model_overrides),
                     build_train_config(train_overrides, base=train_cfg))


def _from_file(path: Path) -> tuple[GaussianADConfig, TrainConfig]:
    sections = read_config_file(path)
    preset = sections["preset"]
    if preset not in preset_names():
        raise ValueError(f"config file {path}: unknown preset {preset!r}; choose one of {', '.join(preset_names())}")
    try:
        model_cfg = build_config(preset, {"model": sections["model"], "loss": sections["loss"]})
        if not isinstance(sections["train"], Mapping):
            raise ValueError(f"the train section must be a mapping of train config keys, got {sections['train']!r}")
        train_cfg = build_train_config(sections["train"], base=preset_train_config(preset))
    except ValueError as exc:
        raise ValueError(f"config file {path}: {exc}") from None
    return model_cfg, train_cfg
