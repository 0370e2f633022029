"""Running a plan: a task on a worker (tasks), the driver's decisions (schedule: events in,
instructions out), where tasks go (placement), and the dask and inline loops around them (runner)."""
from v360.pipeline.run.connect import check_scheduler
from v360.pipeline.run.runner import dask_client, execute_plan
from v360.pipeline.run.schedule import RunResult, Schedule
from v360.pipeline.run.tasks import execute_chain, execute_task

__all__ = ["RunResult", "Schedule", "check_scheduler", "dask_client", "execute_chain", "execute_plan", "execute_task"]
