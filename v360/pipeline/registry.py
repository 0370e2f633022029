"""The one explicit stage registry: stages in dependency order, nothing registered at import time."""
from __future__ import annotations

import importlib
from typing import Iterable

from .stage import ConfigError, Params, Stage

DEFAULT_REGISTRY = "v360.pipeline.registry:default_registry"


class Registry:
    """An ordered, validated list of stages (every upstream must come earlier; names unique)."""

    def __init__(self, stages: Iterable[Stage], dims=None, sources=None, default_config: str | None = None):
        """dims: function {stage: Params} -> {"H", "W", "K", "baseline"}; default reads the render stage.
        sources: object with scan_positions(source, id, root) and label_space(source, id); default
        v360.sources (tests plug in their own buildings here). default_config: TOML text of the
        defaults; None = manifests/default_config.toml."""
        self.stages: tuple[Stage, ...] = tuple(stages)
        self.dims = dims or render_dims
        self.sources = sources
        self.default_config = default_config
        self.by_name: dict[str, Stage] = {}
        outputs: dict[str, str] = {}
        for s in self.stages:
            if s.name in self.by_name:
                raise ValueError(f"stage {s.name!r} registered twice")
            for up in s.upstream:
                if up not in self.by_name:
                    raise ValueError(f"stage {s.name!r}: upstream {up!r} is not registered before it")
            for a in s.outputs:
                if a.name in outputs:
                    raise ValueError(f"array {a.name!r} written by both {outputs[a.name]!r} and {s.name!r}")
                outputs[a.name] = s.name
            if s.params.stage_name != s.name:
                raise ValueError(f"stage {s.name!r}: its Params declare stage_name {s.params.stage_name!r}")
            self.by_name[s.name] = s
        self.array_owner = outputs

    @property
    def names(self) -> list[str]:
        return [s.name for s in self.stages]

    def get(self, name: str) -> Stage:
        try:
            return self.by_name[name]
        except KeyError:
            raise ConfigError(f"unknown stage {name!r}; stages are: {', '.join(self.names)}") from None

    def downstream(self, name: str) -> list[str]:
        """Stages that depend on `name`, directly or not, in registry order."""
        hit = {name}
        out = []
        for s in self.stages:
            if any(u in hit for u in s.upstream):
                hit.add(s.name)
                out.append(s.name)
        return out

    def upstream_closure(self, name: str) -> list[str]:
        need = set(self.get(name).upstream)
        for s in reversed(self.stages):
            if s.name in need:
                need.update(s.upstream)
        return [s.name for s in self.stages if s.name in need]

    def array_spec(self, array: str):
        stage = self.by_name[self.array_owner[array]]
        return next(a for a in stage.outputs if a.name == array)


def render_dims(all_params: dict) -> dict:
    """Panorama size, matte ranks and rig baseline, from the render stage's params."""
    r = all_params["render"]
    return {"H": r.height, "W": 2 * r.height, "K": r.matte_ranks, "baseline": r.baseline}


def default_registry() -> Registry:
    """The product's stage chain: render -> ... -> report."""
    from v360.stages import (bottom_boundary, crf, edge_scan, label_remap, matte_labels, render,
                             report, validity)

    return Registry([render.STAGE, matte_labels.STAGE, label_remap.STAGE, crf.STAGE, edge_scan.STAGE,
                     bottom_boundary.STAGE, validity.STAGE, report.STAGE])


def load_registry(ref: str) -> Registry:
    """Import a registry factory named 'module:function' (how workers get the same registry)."""
    module, _, func = ref.partition(":")
    return getattr(importlib.import_module(module), func)()


def params_from_dict(stage: Stage, values: dict) -> Params:
    return stage.params(**values)
