"""MuJoCo memory tasks, their scripted experts and privileged annotations.

Importing this package registers every task with Gymnasium (`gym.make("RetrieveObject-v1")`).
"""

from halo_policy.envs import tasks  # noqa: F401  (registers the tasks)
from halo_policy.envs.registry import get_spec, make_env, register_with_gymnasium, resolve_config, task_ids

register_with_gymnasium()

__all__ = ["get_spec", "make_env", "resolve_config", "task_ids"]
