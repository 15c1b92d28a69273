"""``python -m ecc_jax.cli``: the ``ecc-jax`` command."""

import sys

from .main import main

sys.exit(main())
