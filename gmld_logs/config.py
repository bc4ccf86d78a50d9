"""Stage configurations: YAML files in ``pipelines/`` validated by each stage's pydantic model."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any, TypeVar

import yaml
from pydantic import BaseModel, ValidationError

from gmld_logs.errors import ConfigError

Model = TypeVar("Model", bound=BaseModel)
VERSIONED_PACKAGES = ("gmld-logs", "mcap", "mcap-ros2-support", "rosbags", "numpy", "pyarrow")


def validation_message(err: ValidationError, where: str) -> str:
    """The first problem of a pydantic error as one line naming where it is."""
    first = err.errors()[0]
    key = ".".join(str(part) for part in first["loc"]) or "(top level)"
    return f"{where}: {key}: {first['msg']}"


def read_section(path: Path, section: str) -> dict[str, Any]:
    """The mapping under ``section`` of the YAML file at ``path`` (``ConfigError`` if none)."""
    try:
        loaded = yaml.safe_load(Path(path).read_text())
    except OSError as err:
        raise ConfigError(f"{path}: cannot read the configuration ({err.strerror})") from err
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: not valid YAML ({' '.join(str(err).split())})") from err
    if not isinstance(loaded, dict) or not isinstance(loaded.get(section), dict):
        raise ConfigError(f"{path}: expected a mapping under the key {section!r}")
    return dict(loaded[section])


def load_stage_config(
    path: Path | None, section: str, model: type[Model], overrides: dict[str, Any]
) -> Model:
    """``model`` from ``section`` of the YAML file at ``path`` (if any), then ``overrides``.

    ``None`` values in ``overrides`` mean "not given" and leave the file's value in place.
    """
    values = read_section(path, section) if path is not None else {}
    values.update({k: v for k, v in overrides.items() if v is not None})
    try:
        return model(**values)
    except ValidationError as err:
        where = f"{path} [{section}]" if path is not None else "options"
        raise ConfigError(validation_message(err, where)) from err


def package_versions() -> dict[str, str]:
    """Versions of the packages that shape the outputs, for the effective-config files."""
    out = {}
    for name in VERSIONED_PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out
