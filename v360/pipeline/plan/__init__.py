"""Planning: the building list and each building's facts, the resolved config, and the plan (every
task with what to do about it and why, from state.evaluate)."""
from v360.pipeline.plan.buildings import (BuildingEntry, BuildingInfo, BuildingListError, inspect_buildings,
                                          parse_data_roots, read_building_list)
from v360.pipeline.plan.config import PipelineParams, ResolvedConfig, resolve_config
from v360.pipeline.plan.plan import Action, Plan, PlannedTask, TaskSpec, build_plan, prepare_store

__all__ = ["Action", "BuildingEntry", "BuildingInfo", "BuildingListError", "PipelineParams", "Plan", "PlannedTask",
           "ResolvedConfig", "TaskSpec", "build_plan", "inspect_buildings", "parse_data_roots", "prepare_store",
           "read_building_list", "resolve_config"]
