"""A loaded config: file -> text -> YAML -> ``--set`` overrides -> validated :class:`ExperimentConfig`.

:func:`load_config` reads and validates a file, :func:`config_from_dict` a mapping built in Python; both give a
:class:`LoadedConfig` (the config with its file, text and raw mapping). :func:`validate_raw` turns a ValidationError
into one ConfigError line naming the file and the ``--set`` responsible; :func:`error_source` names them for errors
found later, while the experiment is built. :func:`dump_config` is the JSON written as ``/config_resolved``.
"""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import yaml
from pydantic import ValidationError

from ilcrun.config.messages import format_validation_error
from ilcrun.config.overrides import apply_override, clip, override_for
from ilcrun.config.safe_yaml import parse_yaml, read_text_file
from ilcrun.config.schema import ExperimentConfig
from ilcrun.config.sections import LearningConfig
from ilcrun.errors import ConfigError


def default_result_file(stem: str) -> Path:
    """The result file of a config (or sweep) named ``stem`` when neither ``-o`` nor ``output_path`` names one:
    ``results/<stem>.h5`` relative to the working directory."""
    return Path("results") / f"{stem}.h5"


class LoadedConfig:
    """A validated config with the file it came from and its original text."""

    overrides: list[str]  # the --set assignments applied, set by load_config

    def __init__(self, config: ExperimentConfig, path: Path | None, text: str, raw: dict, source: str | None = None):
        self.config = config
        self.path = path
        self.text = text
        self.raw = raw
        #: the file as the user named it; when set, errors found while building the Experiment start with it
        self.source = source

    @property
    def base_dir(self) -> Path:
        return self.path.parent if self.path is not None else Path.cwd()

    @property
    def stem(self) -> str:
        return self.path.stem if self.path is not None else "experiment"

    def output_file(self, cli_output: str | Path | None = None) -> Path:
        """Where ``ilcrun run`` writes: ``-o`` as given (relative to the working directory), else ``output_path``
        relative to the config file's folder (absolute paths and ``~`` as usual), else ``results/<stem>.h5`` relative
        to the working directory."""
        if cli_output is not None:
            return Path(cli_output)
        if self.config.output_path:
            p = Path(self.config.output_path).expanduser()
            return p if p.is_absolute() else self.base_dir / p
        return default_result_file(self.stem)

    @property
    def name(self) -> str:
        return self.config.name or self.stem

    def resolved_json(self) -> str:
        return json.dumps(dump_config(self.config), indent=2, sort_keys=True)


def dump_config(cfg: "ExperimentConfig") -> dict:
    """The validated config as JSON data (``/config_resolved``). The fields added with the learning rules and input
    limits (``robot.effort_limits``, ``controller.learning``; its ``basis`` when none) and the feedback kinds
    (``controller.feedback.kind``, ``kp``, ``kd``, ``gains``, ``lqr``) are left out while they have their defaults
    and do not matter (no limits; the paper's or the arimoto rule; the paper's feedback), so that the files of
    existing configs stay as they were and older files rerun identically."""
    d = cfg.model_dump(mode="json")
    if d["robot"].get("effort_limits") is None:
        d["robot"].pop("effort_limits", None)
    if cfg.controller.feedforward.rule in ("paper", "arimoto") and cfg.controller.learning == LearningConfig():
        d["controller"].pop("learning", None)
    elif d["controller"].get("learning", {}).get("basis", 1) is None:  # no basis: the files of before the basis
        d["controller"]["learning"].pop("basis")
    fb, fbd = cfg.controller.feedback, d["controller"]["feedback"]
    if fb.kind == "paper" and fb.kp is None and fb.kd == 0.0 and fb.gains is None and fb.lqr is None:
        for k in ("kind", "kp", "kd", "gains", "lqr"):  # the feedback kinds' fields at their defaults
            fbd.pop(k, None)
    return d


def validate_raw(raw: Any, source: str, overrides: list[str] | None = None) -> ExperimentConfig:
    if not isinstance(raw, dict):
        raise ConfigError(f"{source}: the file must be a YAML mapping of fields, got {type(raw).__name__}")
    try:
        return ExperimentConfig.model_validate(raw)
    except ValidationError as err:
        ov = override_for(err, overrides or [])
        # the key only: the value is in the message (and '[...]' would read as console markup)
        raise ConfigError(
            format_validation_error(err, f"{source} (--set {clip(ov.partition('=')[0].strip())})" if ov else source)
        ) from None



def load_config(path: str | Path, overrides: list[str] | None = None) -> LoadedConfig:
    """Read, override (``--set``) and validate an experiment file."""
    p = Path(path)
    source = str(path)
    text = read_text_file(p)
    raw = parse_yaml(text, source)
    if raw is None:
        raw = {}
    raw = copy.deepcopy(raw)
    for ov in overrides or []:
        if not isinstance(raw, dict):
            break
        apply_override(raw, ov, f"{source} (--set {clip(ov)})")
    cfg = validate_raw(raw, source, overrides)
    lc = LoadedConfig(cfg, p.resolve(), text, raw, source=source)
    lc.overrides = list(overrides or [])
    return lc


def error_source(loaded: LoadedConfig, message: str) -> str | None:
    """How an error found after validation names its origin: the file, and the --set that gave the field it starts
    with."""
    src = getattr(loaded, "source", None)
    if not src:
        return None
    field = message.split(" ", 1)[0].rstrip(":")
    ov = override_for(field.split("."), getattr(loaded, "overrides", [])) if field else None
    return f"{src} (--set {clip(ov.partition('=')[0].strip())})" if ov else src


def config_from_dict(raw: dict, base_dir: str | Path | None = None, name: str = "experiment") -> LoadedConfig:
    """Validate a mapping built in Python (paths resolve against ``base_dir``)."""
    cfg = validate_raw(copy.deepcopy(raw), name)
    path = (Path(base_dir) / f"{name}.yaml").resolve() if base_dir is not None else None
    return LoadedConfig(cfg, path, yaml.safe_dump(raw, sort_keys=False), raw)
