"""Starts runs, records them, runs the centralized NMPC for comparison; home of the `swarm` CLI."""

import os

# One BLAS thread per process (set before numpy loads; a user's own setting wins). Every process of a
# run shares the machine with the others: a second BLAS thread only waits for a core, and on this
# 2-core machine it made the centralized N = 10 solve 15-150 ms where one thread takes a steady 15.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
