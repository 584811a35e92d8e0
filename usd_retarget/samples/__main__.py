"""``python -m usd_retarget.samples [--out DIR]``: the sample-stage generator's command line (stages.main)."""

import sys

from .stages import main

sys.exit(main())
