"""The five memory tasks; importing this package registers them, in the paper's order."""

# isort: off
from halo_policy.envs.tasks import retrieve_object  # noqa: F401
from halo_policy.envs.tasks import return_to_container  # noqa: F401
from halo_policy.envs.tasks import store_n_objects  # noqa: F401
from halo_policy.envs.tasks import heat_stove  # noqa: F401
from halo_policy.envs.tasks import collab_store  # noqa: F401
