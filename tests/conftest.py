"""Shared test setup. Numeric libraries are pinned to one thread before anything imports numpy.

Every Hypothesis test is derandomized by default (the ``fabloop-ci`` profile): the same examples on
every run, so a failure found once is found again and a run cannot fail by chance. Set
``HYPOTHESIS_PROFILE=explore`` to search with fresh random examples (and keep what it finds in the
local example database).
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

from hypothesis import settings  # noqa: E402

settings.register_profile("fabloop-ci", derandomize=True, database=None, print_blob=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("explore" if os.environ.get("HYPOTHESIS_PROFILE") == "explore" else "fabloop-ci")
