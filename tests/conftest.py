"""Suite-wide test settings.

Hypothesis draws new examples on every run, so a property can find a new counterexample on
any machine. CI loads the ``ci`` profile (``HYPOTHESIS_PROFILE=ci``, set by .ci/run): the
examples are derived from each test's name, so a commit that passed its CI passes it again
and a failure there reproduces; ``make test`` on a workstation keeps exploring.
"""

from __future__ import annotations

import os

from hypothesis import settings

settings.register_profile("ci", derandomize=True, database=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))
