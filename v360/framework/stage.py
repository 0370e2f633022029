"""Stage declarations: what a stage is, its parameters and the context its IO wrapper gets.

A stage is a pure array function (in `v360/stages/<name>.py`) plus a thin wrapper
`run(ctx: TaskContext)` that reads the shard's inputs through `ctx.read`, calls the pure
function per view/camera, and writes whole-shard outputs through `ctx.write`. The framework
owns paths, zarr, dask, markers and hashing; wrappers never touch them directly.
"""
from __future__ import annotations

import dataclasses
import functools
import typing
from dataclasses import dataclass, field
from typing import Any, Callable, ClassVar, Literal, Protocol

import numpy as np

from v360.errors import ConfigError  # noqa: F401 - re-exported: stages raise it from Params.check


def param(default: Any, *, significant: bool = True, doc: str = "", **checks: Any) -> Any:
    """Declare a Params field.

    significant=False keeps the value out of the task key (e.g. thread counts that do not change
    outputs). checks: `ge`, `gt`, `le`, `lt` numeric bounds, `choices` (allowed values).
    """
    meta = {"significant": significant, "doc": doc, **checks}
    if isinstance(default, (list, dict, set)):
        raise TypeError("Params defaults must be immutable (use tuples)")
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class Params:
    """Base class of every stage's frozen parameters. Subclass with `@dataclass(frozen=True)`.

    Values are validated in `__post_init__` by type and by the checks given to `param()`;
    a subclass may add `check()` for cross-field rules (raise ConfigError naming the field).
    """

    stage_name: ClassVar[str] = "?"

    def __post_init__(self) -> None:
        hints = _type_hints(type(self))
        for f in dataclasses.fields(self):
            key = f"{self.stage_name}.{f.name}"
            value = getattr(self, f.name)
            object.__setattr__(self, f.name, _coerce(key, value, hints[f.name]))
            value = getattr(self, f.name)
            m = f.metadata
            if "choices" in m and value not in m["choices"]:
                raise ConfigError(f"{key} = {value!r}: must be one of {list(m['choices'])}")
            for op, test, word in (("ge", lambda a, b: a >= b, ">="), ("gt", lambda a, b: a > b, ">"),
                                   ("le", lambda a, b: a <= b, "<="), ("lt", lambda a, b: a < b, "<")):
                if op in m and not test(value, m[op]):
                    raise ConfigError(f"{key} = {value!r}: must be {word} {m[op]}")
        self.check()

    def check(self) -> None:  # cross-field validation hook
        return None

    def significant(self) -> dict:
        """The values that enter the task key (JSON-ready)."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)
                if f.metadata.get("significant", True)}

    def resolved(self) -> dict:
        """All values (JSON-ready), recorded in completion markers."""
        return {f.name: _jsonable(getattr(self, f.name)) for f in dataclasses.fields(self)}


@functools.lru_cache(maxsize=None)
def _type_hints(cls: type) -> dict:
    """The field types of a Params class (resolving them costs more than checking the values)."""
    return typing.get_type_hints(cls)


def _jsonable(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_jsonable(x) for x in v]
    return v


def _coerce(key: str, value: Any, hint: Any) -> Any:
    """Check/convert a config value against a type hint; raise ConfigError naming `key`."""
    origin = typing.get_origin(hint)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"{key} = {value!r}: expected true or false")
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise ConfigError(f"{key} = {value!r}: expected an integer")
        return int(value)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
            raise ConfigError(f"{key} = {value!r}: expected a number")
        value = float(value)
        if not np.isfinite(value):
            raise ConfigError(f"{key} = {value!r}: must be finite")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key} = {value!r}: expected a string")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{key} = {value!r}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(f"{key}[{i}]", x, args[0]) for i, x in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{key} = {value!r}: expected {len(args)} values")
        return tuple(_coerce(f"{key}[{i}]", x, a) for i, (x, a) in enumerate(zip(value, args)))
    if origin is typing.Union or str(origin) == "<class 'types.UnionType'>":
        args = typing.get_args(hint)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(key, value, a)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"{key} = {value!r}: invalid")
    return value


@dataclass(frozen=True)
class ArraySpec:
    """A per-view output array. Stored with leading axes (view, camera) + `tail`.

    tail: per-panorama shape; entries may be the symbols "H", "W", "K" (matte ranks), resolved
    from the render parameters. fill: value of unwritten/invalid entries. doc: one line for docs.
    per_camera=False drops the camera axis (per-view arrays, shape (view,) + tail).
    """

    name: str
    dtype: str
    tail: tuple = ()
    fill: Any = 0
    doc: str = ""
    per_camera: bool = True

    def shape(self, n_views: int, dims: dict[str, int]) -> tuple[int, ...]:
        tail = tuple(dims[t] if isinstance(t, str) else int(t) for t in self.tail)
        lead = (n_views, 4) if self.per_camera else (n_views,)
        return lead + tail


class TaskContext(Protocol):
    """What a stage wrapper may use. One context = one task = one shard of one building.

    Attributes:
      source, building_id: the building.
      views: range of view indices this task owns (its shard).
      params: the stage's own Params; all_params: {stage name: Params} of every stage.
      dims: {"H": rows, "W": columns, "K": matte ranks}.
      scan_names: list[str], scan_xyz: float64 (V, 3) for the whole building; rig: float64 (4, 3)
        camera offsets.
    """

    source: str
    building_id: str
    views: range
    params: Params
    all_params: dict
    dims: dict
    data_root: str | None  # the building's source data root (--data-root), None = the source default
    scan_names: list[str]  # every view's scan name, the whole building
    scan_xyz: np.ndarray  # float64 (V, 3): every view's scan position, the whole building
    rig: np.ndarray  # float64 (4, 3): the rig's camera offsets
    input_fingerprint: dict | None  # its input files' hashes (inputs.input_identity; in the task key)

    def record(self, key: str, value: Any) -> None:
        """Keep a JSON-able fact in the completion marker (e.g. the Blender version used)."""

    def read(self, name: str) -> np.ndarray:
        """This shard's region of a stored array: shape (len(views), 4) + tail."""

    def write(self, name: str, data: np.ndarray) -> None:
        """Write this shard's whole region of one of this stage's output arrays."""

    def warn(self, message: str, view: int | None = None, camera: int | None = None) -> None:
        """Record a warning (kept in the completion marker, shown by --status and the report)."""

    def load_building(self) -> Any:
        """The building loaded through its source adapter (v360.sources.building.Building)."""

    def building_attrs(self) -> dict:
        """The building group's attrs (scan positions, rig, source facts)."""


Scope = Literal["shard", "dataset"]  # a task per shard of each building, or one task for the whole store
SCOPES = typing.get_args(Scope)


@dataclass(frozen=True)
class Preflight:
    """What a stage's pre-flight check found: `notes`, each said once on stderr ("v360: note: ..."),
    and `result`, handed to its describe_plan (the render: the device it chose)."""

    result: Any = None
    notes: tuple[str, ...] = ()


@dataclass(frozen=True)
class Stage:
    """One entry of the stage registry (a unit that names its data).

    inputs: the arrays its wrapper reads through `ctx.read` (reading any other is an error). The
      registry derives `upstream` from them (the stages that write them, in order of first use),
      the reader's array -> stage map and the array table of docs/conventions.md.
    outputs: the arrays it writes (whole shard regions, through `ctx.write`).
    upstream: stages it must run after; give it only for order without data (dataset-scope
      stages such as the report). The registry adds the writers of `inputs`.
    run: wrapper called once per task. For scope "shard" it gets a TaskContext for one shard of one
      building and writes that shard's region of each output. For scope "dataset" (the report) it
      is called once per build with a DatasetContext and writes no arrays.
    version: bump when the code changes its outputs; it enters every task key.
    dims: params -> {"H", "W", "K", "baseline"}: the stage that fixes the array sizes (the render).
    resources: params -> {dask worker resource: amount} each of its tasks needs (e.g. {"GPU": 1}
      for a GPU render), or None: any worker runs it.
    Hooks, so the framework never names a stage (each None = nothing to do):
    preflight: (params, remote) -> Preflight or None: checks this machine once per run, before any
      store work, for a stage that will run (not with --status); remote: its tasks run on a
      cluster's workers (--scheduler), whose machines are not this one. A ConfigError is exit 2.
    describe_plan: (params, preflight result or None, markers of its done tasks) -> lines that
      --dry-run prints after the plan, where the plan has tasks of this stage.
    describe_store: (markers of its done tasks) -> lines that --status prints after the table.
    """

    name: str
    upstream: tuple[str, ...] = ()
    outputs: tuple[ArraySpec, ...] = ()
    params: type[Params] | None = None
    version: str = "1"
    run: Callable[[Any], Any] | None = None
    scope: Scope = "shard"
    doc: str = ""
    inputs: tuple[str, ...] = ()
    dims: Callable[[Any], dict] | None = None
    resources: Callable[[Any], dict] | None = None
    preflight: Callable[[Any, bool], Preflight | None] | None = None
    describe_plan: Callable[[Any, Any, list], list[str]] | None = None
    describe_store: Callable[[list], list[str]] | None = None

    def __post_init__(self) -> None:
        if self.params is None or self.run is None:
            raise TypeError(f"stage {self.name!r}: params and run are required")
        if self.scope not in SCOPES:
            raise TypeError(f"stage {self.name!r}: scope {self.scope!r} is none of {', '.join(SCOPES)}")

    @property
    def per_dataset(self) -> bool:
        """One task for the whole store (the report), not one per shard of each building."""
        return self.scope == "dataset"
