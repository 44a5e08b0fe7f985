"""Per-file progress lines when the suite runs on several workers (pytest-xdist).

pytest's own output names each file as it runs it; with workers it prints only a row of dots.
This plugin, active in the controlling process when ``-n`` is in effect, prints one line per test
file as soon as all of that file's tests are done: its counts and the time they took.
"""

from __future__ import annotations

from collections import Counter, defaultdict
from typing import Any

import pytest


class FileProgress:
    def __init__(self, config: pytest.Config) -> None:
        self._config = config
        self._total: Counter[str] | None = None
        self._done: Counter[str] = Counter()
        self._outcomes: dict[str, Counter[str]] = defaultdict(Counter)
        self._seconds: Counter[str] = Counter()
        self._outcome_of: dict[str, str] = {}
        self._files_done = 0

    @staticmethod
    def _file(nodeid: str) -> str:
        return nodeid.split("::", 1)[0]

    def pytest_xdist_node_collection_finished(self, node: Any, ids: list[str]) -> None:
        if self._total is None:  # every worker collects the same items
            self._total = Counter(self._file(i) for i in ids)

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        f = self._file(report.nodeid)
        self._seconds[f] += float(getattr(report, "duration", 0.0))
        if report.failed:
            self._outcome_of[report.nodeid] = "error" if report.when != "call" else "failed"
        elif report.skipped and report.nodeid not in self._outcome_of:
            self._outcome_of[report.nodeid] = "skipped"
        elif report.when == "call" and report.passed and report.nodeid not in self._outcome_of:
            self._outcome_of[report.nodeid] = "passed"
        if report.when != "teardown":
            return
        self._outcomes[f][self._outcome_of.pop(report.nodeid, "passed")] += 1
        self._done[f] += 1
        if self._total is not None and self._done[f] == self._total[f]:
            self._files_done += 1
            counts = ", ".join(f"{n} {k}" for k, n in sorted(self._outcomes[f].items()))
            tr = self._config.pluginmanager.getplugin("terminalreporter")
            if tr is not None:
                tr.ensure_newline()
                tr.write_line(
                    f"[{self._files_done}/{len(self._total)} files] {f}: {counts} "
                    f"({self._seconds[f]:.1f} s)"
                )


def pytest_configure(config: pytest.Config) -> None:
    if hasattr(config, "workerinput"):
        return  # a worker: its reports go to the controller
    n = (
        config.getoption("numprocesses", default=None)
        if config.pluginmanager.hasplugin("xdist")
        else None
    )
    if n:
        config.pluginmanager.register(FileProgress(config), "aerograsp-file-progress")
