"""Suite-wide test settings.

No test may depend on the machine being idle: hypothesis' per-example deadline is a wall-clock
limit, so it is off for the whole suite (examples stay bounded by ``max_examples``), and the
profile is derandomised so a run is repeatable.
"""

from hypothesis import settings

settings.register_profile("aerograsp", deadline=None, derandomize=True)
settings.load_profile("aerograsp")

from progress import pytest_configure  # noqa: E402, F401  (per-file progress with -n)
