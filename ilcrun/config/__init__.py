"""Experiment configuration: YAML file -> validated :class:`ExperimentConfig`.

Every field is validated by pydantic with unknown keys rejected. Numbers may be
written as plain YAML numbers or as short arithmetic strings using ``pi``
(``"pi/2"``, ``"-0.5*pi"``), evaluated by a tiny whitelist evaluator, never by
``eval``. Files are read with :func:`yaml.safe_load` only.

Errors are raised as :class:`ilcrun.errors.ConfigError` whose message is one
line: ``FILE: FIELD.PATH = VALUE: what is allowed``.

This package's public face; the concepts live in one module each:

* :mod:`~ilcrun.config.numbers`: safe arithmetic (:func:`parse_number`) and the number field types;
* :mod:`~ilcrun.config.safe_yaml`: reading files and YAML within size, node and depth limits;
* :mod:`~ilcrun.config.sections`, :mod:`~ilcrun.config.references`: the models of the file's sections;
* :mod:`~ilcrun.config.schema`: :class:`ExperimentConfig`, the whole file and its cross-section checks;
* :mod:`~ilcrun.config.budget`: bounds on steps and work (:func:`run_work`, :func:`check_work`);
* :mod:`~ilcrun.config.messages`: one line for a validation error;
* :mod:`~ilcrun.config.overrides`: ``--set key.path=value``;
* :mod:`~ilcrun.config.gains`: controller gains and weights as written -> matrices;
* :mod:`~ilcrun.config.loaded`: :func:`load_config` and :class:`LoadedConfig`.
"""

import os as _os

# pydantic builds every model of the config when its module is imported, and would look for pydantic plugins at the
# first one (reading the entry points of every installed distribution); the config models use none. Switched off
# while they are built and put back below (typer does the same while it builds its parameter types).
_plugins_were = _os.environ.get("PYDANTIC_DISABLE_PLUGINS")
_os.environ["PYDANTIC_DISABLE_PLUGINS"] = "__all__"

from ilcrun.config.budget import (
    MAX_RUN_BYTES,
    MAX_SINE_TERMS,
    MAX_STEPS,
    MAX_WORK,
    MIN_MOVE_SAMPLES,
    MIN_POINT_WORK,
    check_memory,
    check_work,
    rollout_bytes_per_sample,
    run_work,
)
from ilcrun.config.gains import controller_gains, gain_matrices, gain_matrix
from ilcrun.config.loaded import (
    LoadedConfig,
    config_from_dict,
    default_result_file,
    dump_config,
    error_source,
    load_config,
    validate_raw,
)
from ilcrun.config.messages import field_names, format_validation_error
from ilcrun.config.numbers import MAX_EXPR_CHARS, MAX_EXPR_DEPTH, Int, Num, NumList, parse_number
from ilcrun.config.overrides import apply_override
from ilcrun.config.references import (
    AnyReference,
    FileReference,
    PeriodicReference,
    ReferenceConfig,
    Rows,
    reference_member,
)
from ilcrun.config.safe_yaml import MAX_FILE_BYTES, MAX_YAML_DEPTH, MAX_YAML_NODES, parse_yaml, read_text_file
from ilcrun.config.schema import ExperimentConfig
from ilcrun.config.sections import (
    RULES,
    ControllerConfig,
    DisturbanceConfig,
    DivergenceConfig,
    FeedbackConfig,
    FeedforwardConfig,
    KappaSearchConfig,
    LearningConfig,
    NoiseConfig,
    OutputConfig,
    PlantConfig,
    PlantScaleConfig,
    QFilterConfig,
    RobotConfig,
    SafetyConfig,
    SimulationConfig,
    Strict,
    TermConfig,
    Weight,
)

if _plugins_were is None:
    del _os.environ["PYDANTIC_DISABLE_PLUGINS"]
else:
    _os.environ["PYDANTIC_DISABLE_PLUGINS"] = _plugins_were

__all__ = [
    # numbers
    "MAX_EXPR_CHARS", "MAX_EXPR_DEPTH", "Int", "Num", "NumList", "parse_number",
    # safe_yaml
    "MAX_FILE_BYTES", "MAX_YAML_DEPTH", "MAX_YAML_NODES", "parse_yaml", "read_text_file",
    # sections, references, schema
    "RULES", "AnyReference", "ControllerConfig", "DisturbanceConfig", "DivergenceConfig", "ExperimentConfig",
    "FeedbackConfig", "FeedforwardConfig", "FileReference", "KappaSearchConfig", "LearningConfig", "NoiseConfig",
    "OutputConfig", "PeriodicReference", "PlantConfig", "PlantScaleConfig", "QFilterConfig", "ReferenceConfig",
    "RobotConfig", "Rows", "SafetyConfig", "SimulationConfig", "Strict", "TermConfig", "Weight", "reference_member",
    # budget
    "MAX_SINE_TERMS", "MAX_STEPS", "MAX_WORK", "MIN_MOVE_SAMPLES", "MIN_POINT_WORK", "check_work", "run_work",
    "MAX_RUN_BYTES", "check_memory", "rollout_bytes_per_sample",
    # messages
    "field_names", "format_validation_error",
    # overrides
    "apply_override",
    # gains
    "controller_gains", "gain_matrices", "gain_matrix",
    # loaded
    "LoadedConfig", "config_from_dict", "default_result_file", "dump_config", "error_source", "load_config",
    "validate_raw",
]
