"""Task state, decided only here: task keys, the typed completion marker, `evaluate` (done / stale /
missing / failed and why), the reader's `view_verdict`, and the input fingerprints that enter keys."""
from v360.pipeline.state.inputs import InputHashes, input_identity
from v360.pipeline.state.keys import canonical_json, task_key
from v360.pipeline.state.marker import MARKER_SCHEMA, BadMarker, Marker, MarkerError, ShardRecord
from v360.pipeline.state.state import (DONE, FAILED, MISSING, STALE, TaskState, TaskStatus, evaluate, parse_task_id,
                                       task_id, view_verdict)

__all__ = ["BadMarker", "DONE", "FAILED", "InputHashes", "MARKER_SCHEMA", "MISSING", "Marker", "MarkerError", "STALE",
           "ShardRecord", "TaskState", "TaskStatus", "canonical_json", "evaluate", "input_identity", "parse_task_id",
           "task_id", "task_key", "view_verdict"]
