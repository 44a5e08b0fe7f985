"""Suite-wide test settings.

No test may depend on the machine being idle: hypothesis' per-example deadline is a wall-clock
limit, so it is off for the whole suite (examples stay bounded by ``max_examples``), and the
profile is derandomised so a run is repeatable. The compiled kernels are compiled into numba's
on-disk cache once, before any test and outside every test's timeout: on a fresh checkout the
first process to need them would otherwise compile them (~30 s of one core, minutes on a loaded
machine) inside whichever test came first, and every mission started meanwhile would too.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import settings

settings.register_profile("aerograsp", deadline=None, derandomize=True)
settings.load_profile("aerograsp")

from progress import pytest_configure as _progress_configure  # noqa: E402


def pytest_configure(config: pytest.Config) -> None:
    _progress_configure(config)
    if hasattr(config, "workerinput"):
        return  # an xdist worker: the controller has compiled them
    root = Path(__file__).resolve().parent.parent
    env = dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(root), os.environ.get("PYTHONPATH", "")])
    )
    subprocess.run(
        [sys.executable, "-c", "from bridge.core import kernels; kernels.warm_up()"],
        cwd=root,
        env=env,
        check=False,  # without numba it does nothing; a failure shows in the kernel tests
    )
