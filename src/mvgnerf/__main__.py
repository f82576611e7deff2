"""``python -m mvgnerf`` is the ``mvgnerf`` command (so ``torchrun -m mvgnerf train ...`` works)."""

import sys

from mvgnerf.cli import main

sys.exit(main())
