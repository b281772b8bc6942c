"""Moved to `lerobot_maseil.experiments.kitchen_benchmark` (an experiment runs above the kitchen's env and data, not inside
them). This name is kept for one release: importing it gives that module, and `python -m
lerobot_maseil.kitchen.benchmark` still runs it."""

import sys

from lerobot_maseil.experiments import kitchen_benchmark as _moved

if __name__ == "__main__":
    _moved.cli()
else:
    sys.modules[__name__] = _moved
