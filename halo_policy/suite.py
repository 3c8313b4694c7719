"""Task suite versions: which task ids were removed, and what replaced them.

Kept apart from `envs` (which imports MuJoCo and Gymnasium) so that reading a dataset or a run can
refuse one made with a removed task without importing the simulator.
"""

# task suite v0's ids, removed with v1 (docs/tasks.md, "Task suite v1"): v1 asks the same memory
# questions with tolerant manipulation, so v0 data, caches and runs are not comparable and are refused
REMOVED_TASKS = {f"{name}-v0": f"{name}-v1" for name in
                 ("RetrieveObject", "ReturnToContainer", "StoreNObjects", "HeatStove", "CollabStore")}


def removed_task_error(env_id: str, what: str = "task") -> str | None:
    """The message for a removed v0 task id (`what` made with it: a dataset, a run), else None."""
    if env_id not in REMOVED_TASKS:
        return None
    new = REMOVED_TASKS[env_id]
    if what == "task":
        return f"task {env_id!r} was removed with task suite v0; use {new!r} (docs/tasks.md says what changed)"
    return (f"{what} was made with {env_id}, a task of the removed suite v0; v1 commands refuse v0 "
            f"datasets, caches and runs: collect and train again with {new} (docs/tasks.md says what changed)")
