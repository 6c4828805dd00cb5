"""Settings that must be made before torch loads its OpenMP runtime.

PyTorch's CPU kernels run on OpenMP threads that, by default, spin while they wait for work.
Alone on a machine that costs little; beside another busy process (a second embed run, a
training job, the DataLoader's decoding workers) the spinning threads take the cores the others
need: two ``datasetequity embed`` runs at once on 2 cores each took 3.88 times as long as
one alone with spinning threads (OMP_WAIT_POLICY=ACTIVE) and 1.75 times with
OMP_WAIT_POLICY=PASSIVE, which makes waiting threads sleep; one run alone was no slower
(``benchmarks/results/embed_contention.md``).
"""

from __future__ import annotations

import os
import sys

__all__ = ["prefer_passive_omp_wait"]


def prefer_passive_omp_wait() -> bool:
    """Set ``OMP_WAIT_POLICY=PASSIVE`` for this process and its children, unless the user chose a
    policy or torch is already imported (its OpenMP runtime has then read the environment).
    Returns whether it was set."""
    if "OMP_WAIT_POLICY" in os.environ or "torch" in sys.modules:
        return False
    os.environ["OMP_WAIT_POLICY"] = "PASSIVE"
    return True
