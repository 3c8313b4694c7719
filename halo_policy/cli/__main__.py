"""`python -m halo_policy.cli ...` (what torchrun starts) is `halo ...`."""

import sys

from halo_policy.cli import main

sys.exit(main())
