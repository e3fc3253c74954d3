"""``python -m halo_ros.benchmarks``: same as ``halo_bench``."""

import sys

from halo_ros.benchmarks.cli import main

sys.exit(main())
