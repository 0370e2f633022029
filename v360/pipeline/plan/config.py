"""Configuration: the default TOML shipped in manifests/, then --config FILE, then --set k=v.

Every value is validated at start-up by the stage's Params dataclass; errors name the key and,
where it came from a file, the file.
"""
from __future__ import annotations

import dataclasses
import importlib.resources
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar

from v360.fileio import read_user_text
from v360.framework.registry import Registry
from v360.framework.stage import ConfigError, Params, param

DEFAULT_CONFIG = "default_config.toml"


@dataclass(frozen=True)
class PipelineParams(Params):
    """Run-wide settings (section [pipeline])."""

    stage_name: ClassVar[str] = "pipeline"
    views_per_shard: int = param(4, ge=1, doc="views per zarr shard; one task owns one shard of every array")


@dataclass(frozen=True)
class ResolvedConfig:
    pipeline: PipelineParams
    params: dict  # stage name -> Params instance

    def as_dict(self) -> dict:
        out = {"pipeline": self.pipeline.resolved()}
        out.update({name: p.resolved() for name, p in self.params.items()})
        return out


def default_config_text() -> str:
    return (importlib.resources.files("v360.manifests") / DEFAULT_CONFIG).read_text(encoding="utf-8")


def _read_toml(path: str | Path) -> dict:
    p = Path(path)
    text = read_user_text(p, "config file", ConfigError, "TOML files must be UTF-8")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"config file {p}: not valid TOML ({e})") from None


def parse_set(item: str) -> tuple[str, str, object]:
    """'stage.param=value' -> (stage, param, value); the value is read as a TOML literal, else a string."""
    key, eq, raw = item.partition("=")
    key = key.strip()
    if not eq or "." not in key:
        raise ConfigError(f"--set {item!r}: expected STAGE.PARAM=VALUE")
    stage, _, name = key.partition(".")
    raw = raw.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return stage, name, value


def resolve_config(registry: Registry, config_files: list[str] | tuple = (), sets: list[str] | tuple = (),
                   base: dict | None = None) -> ResolvedConfig:
    """Merge default config, files and --set overrides into validated Params for every stage."""
    if base is None:
        text = registry.default_config if registry.default_config is not None else default_config_text()
        base = tomllib.loads(text)
    layers: list[tuple[str, dict]] = [("default config", base)]
    layers += [(f"config file {f}", _read_toml(f)) for f in config_files]
    overrides: dict[str, dict] = {}
    for item in sets:
        stage, name, value = parse_set(item)
        overrides.setdefault(stage, {})[name] = value
    layers.append(("--set", overrides))

    classes: dict[str, type[Params]] = {"pipeline": PipelineParams}
    classes.update({s.name: s.params for s in registry.stages})
    merged: dict[str, dict] = {name: {} for name in classes}
    for origin, layer in layers:
        for section, values in layer.items():
            if section not in classes:
                raise ConfigError(f"{origin}: unknown section [{section}]; known: {', '.join(classes)}")
            if not isinstance(values, dict):
                raise ConfigError(f"{origin}: [{section}] must be a table of parameters")
            known = {f.name for f in dataclasses.fields(classes[section])}
            for name, value in values.items():
                if name not in known:
                    raise ConfigError(f"{origin}: unknown parameter {section}.{name}; "
                                      f"known: {', '.join(sorted(known)) or '(none)'}")
                merged[section][name] = value
    built = {}
    for section, cls in classes.items():
        try:
            built[section] = cls(**merged[section])
        except ConfigError:
            raise
        except TypeError as e:
            raise ConfigError(f"[{section}]: {e}") from None
    pipeline = built.pop("pipeline")
    return ResolvedConfig(pipeline=pipeline, params=built)
