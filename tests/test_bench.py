"""``aerograsp bench`` runs and prints the documented JSON keys (no speed asserts)."""

from __future__ import annotations

import json

import pytest

from bridge import bench


@pytest.mark.timeout(120)
@pytest.mark.parametrize("extra", [[], ["--imu-per-cycle", "0", "--inner", "px4"]])
def test_bench_json_keys(capsys, extra):
    assert bench.main(["--cycles", "30", "--warmup", "5", "--json", *extra]) == 0
    out = capsys.readouterr().out
    r = json.loads(out)
    for k in (
        "cycles",
        "rate_hz",
        "stages",
        "total",
        "cpu_share_one_core",
        "cpu_share_one_core_p99",
        "cpu_share_process_time",
        "missing",
        "errors",
    ):
        assert k in r
    assert r["cycles"] == 30
    for k in ("median_us", "p99_us", "mean_us", "max_us"):
        assert r["total"][k] > 0
    assert set(r["stages"]) | set(r["missing"]) | set(r["errors"]) == set(bench.STAGES)
    assert "estimator" in r["stages"] and "target_estimator" in r["stages"]


def test_bench_table_and_bad_args(capsys):
    assert bench.main(["--cycles", "10", "--warmup", "0"]) == 0
    assert "TOTAL" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        bench.main(["--cycles", "0"])
