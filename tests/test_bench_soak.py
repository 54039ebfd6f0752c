"""`cds bench soak`'s figures: the memory slope is a fit over the samples, the resident memory read from /proc."""

import os
import sys

import numpy as np
import pytest

from cds_service.bench.soak import markdown, rss_kb, slope_kb_per_min


def test_the_memory_slope_is_a_least_squares_line_not_two_points():
    t = np.arange(0.0, 600.0, 10.0)
    kb = 100_000 + 50.0 * t / 60.0 + np.where(np.arange(t.size) % 2, 300.0, -300.0)  # 50 KB/min under a sawtooth
    kb[-1] += 2000.0  # one late outlier moves a two-point slope by 200 KB/min, the fit by about 20
    assert slope_kb_per_min(t, kb) == pytest.approx(50.0, abs=30.0)
    assert (kb[-1] - kb[0]) / (t[-1] - t[0]) * 60.0 > 250.0
    assert np.isnan(slope_kb_per_min(t[:2], kb[:2]))


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc is Linux's")
def test_resident_memory_is_read_per_process():
    assert rss_kb(os.getpid()) > 1000.0
    assert rss_kb(2**22 + 12345) is None  # no such process


def test_the_report_table_names_every_process_and_both_minutes():
    rep = {
        "minutes": 1.0,
        "processes": {"service": {"rss_start_mb": 170.0, "rss_end_mb": 171.0, "rss_slope_kb_per_min": 3.5}},
        "service": {
            "tick_rate_hz": 200.0,
            "overruns": 2,
            "rejected": 0,
            "degraded_windows": 0,
            "faults": 0,
        },
        "reaction_first_minute": {"n": 15, "p50_ms": 4.0, "p99_ms": 9.0},
        "reaction_last_minute": {"n": 15, "p50_ms": 4.5, "p99_ms": float("nan")},
    }
    text = markdown(rep, "cds bench soak --minutes 1")
    assert "| service | 170.0 | 171.0 | 3.5 |" in text and "| | 200.00 | 2 | 0 | 0 | - | 0 |" in text
    assert "| first minute after the warm-up | 15 | 4.00 | 9.00 |" in text and "| last minute | 15 | 4.50 | - |" in text


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc is Linux's")
def test_cds_bench_sessions_runs_real_sessions_against_the_service_and_a_bare_peer(tmp_path, small_grasp_set_path):
    pytest.importorskip("zenoh")
    import subprocess

    out = tmp_path / "sessions.md"
    r = subprocess.run(
        [sys.executable, "-m", "cds_service", "bench", "sessions", "--sessions", "200", "--model"]
        + [str(small_grasp_set_path), "--markdown", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    text = out.read_text()
    # Every session of the service's run was acknowledged by it: the sessions were real, each one answered.
    assert "| service | 100..200 |" in text and text.split("| service | 100..200 |")[1].split("\n")[0].endswith(
        " 200 |"
    )
    assert "| bare zenoh peer | 100..200 |" in text and "Target: the service within 2 MB" in text
