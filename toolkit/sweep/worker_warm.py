"""Importing this module warms a sweep worker up: everything a fuse cell uses is imported and loaded from
numba's cache (toolkit.fuse.warm_up, ~0.6 s). The local pool's fork server imports it once, so every worker
forked from it starts warm; a Dask worker imports it on its own while the caller prepares the input."""

import contextlib
import os

from toolkit.fuse import warm_up

WARMED_IN_PID = os.getpid()  # the fork server's, in a worker forked from it
with contextlib.suppress(Exception):  # only a head start: a cell meets the same failure and reports it
    warm_up()
