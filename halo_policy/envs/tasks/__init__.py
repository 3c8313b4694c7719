"""The five memory tasks; importing this package registers them."""

from halo_policy.envs.tasks import (  # noqa: F401
    collab_store,
    heat_stove,
    retrieve_object,
    return_to_container,
    store_n_objects,
)
