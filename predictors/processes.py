"""Worker processes for offline work (the planner pool, ensemble members):
how many cores there are, and the one way they are started."""

from __future__ import annotations

import os
from multiprocessing import get_context
from typing import Final

# spawn, not fork: a fork would copy torch's and Zenoh's threads in an unknown state
SPAWN: Final = get_context("spawn")


def available_cores() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1
