"""The stage framework, at the ground floor: what a stage is (Stage, Params, ArraySpec, the
TaskContext it is given, its hooks), the registry type, and the lifecycle of the subprocesses a
stage starts (procs: temp folders, death with the parent; cpus: a worker's share of the CPUs).
It imports nothing of v360 but errors and conventions, and names no stage (tests/test_architecture.py)."""
from v360.framework.registry import DEFAULT_REGISTRY, Registry, load_registry
from v360.framework.stage import SCOPES, ArraySpec, ConfigError, Params, Preflight, Scope, Stage, TaskContext, param

__all__ = ["ArraySpec", "ConfigError", "DEFAULT_REGISTRY", "Params", "Preflight", "Registry", "SCOPES", "Scope",
           "Stage", "TaskContext", "load_registry", "param"]
