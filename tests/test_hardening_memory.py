"""Long runs must not grow memory: the loop's per-tick statistics are bounded (tools/soak.py measured
~6.5 MB a minute at 500 Hz when they were plain lists)."""

from __future__ import annotations

import tracemalloc

import numpy as np

from vtol_companion.runtime.loop_types import SAMPLE_WINDOW, LoopStats, TickSamples


def test_tick_samples_keep_the_last_window_in_order():
    s = TickSamples(capacity=5)
    assert len(s) == 0 and not s and s.values().size == 0
    for v in range(1, 4):
        s.append(v)
    assert list(s) == [1, 2, 3] and len(s) == 3
    for v in range(4, 13):
        s.append(v)
    assert list(s) == [8, 9, 10, 11, 12] and s.total == 12
    assert float(np.mean(s)) == 10.0 and np.asarray(s, dtype=float).dtype == float
    assert [0, *s] == [0, 8, 9, 10, 11, 12]


def test_loop_stats_memory_does_not_grow_with_ticks():
    st = LoopStats()
    fields = (st.period_ns, st.jitter_ns, st.compute_ns, st.rx_to_tx_ns, st.telemetry_age_ns, st.cpu_ns)
    for f in fields:  # fill the windows once (a long flight's steady state)
        for k in range(SAMPLE_WINDOW):
            f.append(4_000_000 + k)
    tracemalloc.start()
    before = tracemalloc.take_snapshot()
    for k in range(100_000):  # 200 s more at 500 Hz
        for f in fields:
            f.append(4_000_000_000 + k)  # large ints: a list would hold a new 32-byte object per sample
        st.ticks += 1
    after = tracemalloc.take_snapshot()
    tracemalloc.stop()
    grown = sum(d.size_diff for d in after.compare_to(before, "filename"))
    assert grown < 64 * 1024, grown  # a list-based store grows ~21 MB here
    s = st.summary()
    assert s["ticks"] == 100_000 and s["compute_p50_us"] > 4_000_000  # the percentiles see the recent window


def test_soak_report_says_when_the_run_was_too_short_for_a_slope():
    """tools/soak.py's text for a run with fewer than two full minutes: no slope to fit, said so (not 'nan')."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "soak.py"
    spec = importlib.util.spec_from_file_location("soak_tool", path)
    soak = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(soak)
    analysis = {"finished": True, "size_bytes": 1, "message_count": 1, "per_minute": [], "misses_total": 0,
                "ticks_total": 0, "misses_per_minute_slope": soak._slope([0.0], [0.0]), "mode_switches": 0}
    r = {"minutes": 0.2, "rate_hz": 250.0, "controller": "mpc", "controller_rc": 0, "log": "x.mcap",
         "log_analysis": analysis}
    text = soak.format_text(r)
    assert "slope n/a (fewer than 2 full minutes)" in text and "nan" not in text
    analysis["misses_per_minute_slope"] = soak._slope([0.0, 1.0], [0.0, 2.0])
    assert "slope 2.000 misses/min per min" in soak.format_text(r)
