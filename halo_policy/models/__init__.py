"""Model components: frozen image backbones (``vision``), the memory attention and transformer, the policy.

Import the submodules directly (``from halo_policy.models.vision import build_backbone``); this
package file imports nothing, so ``import halo_policy.models`` does not pull in torch.
"""
