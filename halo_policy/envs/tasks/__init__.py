"""The five memory tasks; importing this package registers them."""

from halo_policy.envs.tasks import retrieve_object  # noqa: F401
