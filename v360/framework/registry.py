"""The registry type: stages in dependency order, validated, nothing registered at import time.

Which stages the product has is decided in one place above everything, v360/product.py; the
framework names it only by reference (DEFAULT_REGISTRY, loaded by name, as workers load it)."""
from __future__ import annotations

import dataclasses
import importlib
from typing import Iterable

from v360.framework.stage import ConfigError, Stage

DEFAULT_REGISTRY = "v360.product:default_registry"  # the product's stage chain (v360/product.py)


class Registry:
    """An ordered, validated list of stages (every upstream must come earlier; names unique).

    Derived here, once, from the stages' declarations: each stage's upstream (the writers of its
    inputs, plus any declared upstream), `array_owner` (array -> the stage writing it) and `dims`.
    """

    def __init__(self, stages: Iterable[Stage], dims=None, sources=None, default_config: str | None = None):
        """dims: function {stage: Params} -> {"H", "W", "K", "baseline"}; default: from the stages that
        declare `dims` (the render). sources: object with scan_positions(source, id, root) and
        label_space(source, id); default v360.sources (tests plug in their own buildings here).
        default_config: TOML text of the defaults; None = manifests/default_config.toml."""
        self.sources = sources
        self.default_config = default_config
        self.by_name: dict[str, Stage] = {}
        outputs: dict[str, str] = {}
        derived = []
        for s in stages:
            if s.name in self.by_name:
                raise ValueError(f"stage {s.name!r} registered twice")
            ups: list[str] = []
            for a in s.inputs:
                if a not in outputs:
                    raise ValueError(f"stage {s.name!r}: input array {a!r} is written by no stage registered "
                                     f"before it")
                if outputs[a] not in ups:
                    ups.append(outputs[a])
            for up in s.upstream:
                if up not in self.by_name:
                    raise ValueError(f"stage {s.name!r}: upstream {up!r} is not registered before it")
                if up not in ups:
                    ups.append(up)
            s = dataclasses.replace(s, upstream=tuple(ups)) if tuple(ups) != s.upstream else s
            for a in s.outputs:
                if a.name in outputs:
                    raise ValueError(f"array {a.name!r} written by both {outputs[a.name]!r} and {s.name!r}")
                outputs[a.name] = s.name
            if s.params.stage_name != s.name:
                raise ValueError(f"stage {s.name!r}: its Params declare stage_name {s.params.stage_name!r}")
            self.by_name[s.name] = s
            derived.append(s)
        self.stages: tuple[Stage, ...] = tuple(derived)
        self.array_owner = outputs
        self.dims = dims or self._stage_dims

    def _stage_dims(self, all_params: dict) -> dict:
        """Array sizes, from the stages that declare them (the render's height, matte ranks, baseline)."""
        out: dict = {}
        for s in self.stages:
            if s.dims is not None:
                out.update(s.dims(all_params[s.name]))
        if not out:
            raise ConfigError("no registered stage declares the array dims (H, W, K)")
        return out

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


def load_registry(ref: str) -> Registry:
    """Import a registry factory named 'module:function' (how workers get the same registry)."""
    module, _, func = ref.partition(":")
    return getattr(importlib.import_module(module), func)()

