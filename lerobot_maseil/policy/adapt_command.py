"""Moved: the library to `lerobot_maseil.policy.adapt_checkpoint`, the `lerobot-maseil-adapt` command to
`lerobot_maseil.tools.adapt` (same name and flags). This name is kept for one release: importing it gives the
library module."""

import sys

from lerobot_maseil.policy import adapt_checkpoint as _moved

sys.modules[__name__] = _moved
