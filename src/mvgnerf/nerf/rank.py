"""``python -m mvgnerf.nerf.rank CONFIG.json``: one rank of ``mvgnerf train --nproc N``.

A module of its own (the package does not import it), so that running it as ``__main__``
does not load it twice; ``python -m mvgnerf.nerf.train WS [OPTIONS]`` does the same
from command-line options.
"""

import sys

from mvgnerf.nerf.train import _main

if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
