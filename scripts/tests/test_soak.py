"""Unit tests of the soak harness's pure rules (scripts/soak.py): the leak rule and the request
accounting. Fast and without processes: `train/.venv/bin/python -m pytest -q scripts/tests`."""

import math
import random

import pytest
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import soak  # noqa: E402
from soak import Window, leak_verdict, plan_outages, plan_restarts, pooled_slope, request_accounting  # noqa: E402

# A 30-minute run sampled every 10 s, the server restarted every 5 minutes.
T = [10.0 * k for k in range(1, 181)]
LIFE = [int(t // 300) for t in T]
STARTS = {g: 300.0 * g for g in set(LIFE)}
WARMUP = [Window("warmup", -1.0, 120.0)]


def verdict(ys, lives=LIFE, excluded=WARMUP, limit=0.5):
    return leak_verdict("x", T, ys, lives, limit, excluded, STARTS, 30.0)


def test_the_pooled_slope_ignores_each_lifetimes_level():
    # 2 units/s in every group, whatever the intercepts.
    ts = [0, 1, 2, 3, 10, 11, 12, 13]
    ys = [5, 7, 9, 11, -100, -98, -96, -94]
    b, se, n = pooled_slope(ts, ys, [0, 0, 0, 0, 1, 1, 1, 1])
    assert b == 2.0 and se == 0.0 and n == 8


def test_too_few_samples_tell_nothing():
    b, se, n = pooled_slope([0, 1], [0, 1], [0, 0])
    assert math.isnan(b) and n == 0


def test_a_leak_of_1_mib_per_minute_is_caught_even_when_restarts_reset_it():
    rng = random.Random(1)
    # Each server lifetime starts at 200 MiB and leaks 1 MiB/min; noise 0.3 MiB.
    ys = [200 + (t - STARTS[g]) / 60 + rng.gauss(0, 0.3) for t, g in zip(T, LIFE)]
    v = verdict(ys)
    assert v.leaks, v.line()
    assert abs(v.slope_per_min - 1.0) < 0.1


def test_a_slow_leak_in_a_process_that_never_restarts_is_caught():
    rng = random.Random(2)
    ys = [50 + 0.8 * t / 60 + rng.gauss(0, 0.5) for t in T]
    assert leak_verdict("client", T, ys, [0] * len(T), 0.5, WARMUP).leaks


def test_a_flat_noisy_series_is_not_a_leak():
    for seed in range(20):
        rng = random.Random(seed)
        ys = [200 + rng.gauss(0, 1.0) for _ in T]
        v = verdict(ys)
        assert not v.leaks, v.line()


def test_levels_that_differ_between_lifetimes_are_not_a_leak():
    rng = random.Random(3)
    # Each new process settles at another level (higher and higher): restarts are not growth.
    ys = [200 + 10 * g + rng.gauss(0, 0.2) for g in LIFE]
    assert abs(verdict(ys).slope_per_min) < 0.1


def test_warm_up_growth_and_event_windows_are_left_out():
    # Grows fast during the global and per-process warm-ups and during an outage, flat elsewhere.
    outage = Window("outage", 740.0, 780.0)
    ys = []
    for t, g in zip(T, LIFE):
        y = 100.0
        if t < 120:
            y += t  # start-up growth
        if t - STARTS[g] < 30:
            y -= 30 - (t - STARTS[g])  # a fresh process below its working set
        if outage.contains(t):
            y += 50  # streams held during a freeze
        ys.append(y)
    v = verdict(ys, excluded=WARMUP + [outage])
    assert not v.leaks and abs(v.slope_per_min) < 1e-9, v.line()
    # Without the windows the same series would look like it moves.
    assert leak_verdict("x", T, ys, LIFE, 0.5, [], None, 0.0).slope_per_min != 0.0


def test_a_lone_spike_is_not_a_leak():
    ys = [300.0] * len(T)
    ys[90] = 310.0
    assert not verdict(ys).leaks


def test_stale_streams_after_an_outage_are_caught_by_the_fleet_bound_not_the_slope():
    # Integer gauge: 65 streams, 20 stale ones left after an outage in the middle of lifetime 2. A step
    # at an event is a new level for the slope rule (as a high-water step of RSS is) ...
    outage = Window("outage", 740.0, 780.0)
    ys = [65.0 + (20 if (t > 780 and g == 2) else 0) for t, g in zip(T, LIFE)]
    assert not verdict(ys, excluded=WARMUP + [outage]).leaks
    # ... and more streams than robots is what shows it.
    over = soak.streams_over_fleet(T, ys, WARMUP + [outage], 65)
    assert len(over) == 11 and max(over) == 85  # 790..890 s


def test_an_rss_step_at_each_event_is_a_level_but_steps_that_add_up_are_a_leak():
    events = [Window("restart", 300.0 * k, 300.0 * k + 15) for k in range(1, 6)]
    # The client lives through every restart: +0.5 MiB once at the first one, flat otherwise.
    once = [20 + (0.5 if t > 315 else 0.0) for t in T]
    v = leak_verdict("client", T, once, [0] * len(T), 0.5, WARMUP + events, across_events=True)
    assert not v.leaks, v.line()
    # +3 MiB at every reconnect: 15 MiB over 25 minutes.
    steps = [20 + 3.0 * sum(1 for w in events if t > w.end_s) for t in T]
    v = leak_verdict("client", T, steps, [0] * len(T), 0.5, WARMUP + events, across_events=True)
    assert v.leaks and abs(v.slope_per_min) < 1e-9 and v.net_per_min > 0.5, v.line()


def test_the_clients_tighter_limit_catches_the_growth_of_a_kept_series():
    rng = random.Random(4)
    limit = soak.CLIENT_RSS_LIMIT_MIB_PER_MIN
    # What the client grew when its report kept every tick's series: 3 series x 7 joints + the
    # times, 8 bytes each, 30 ticks a second.
    series = 8 * (3 * 7 + 1) * 30 * 60 / 2**20
    ys = [10 + series * t / 60 + rng.gauss(0, 0.05) for t in T]
    assert leak_verdict("client", T, ys, [0] * len(T), limit, WARMUP, across_events=True).leaks
    # Its 10-minute acceleration window filling once (7 joints x 18000 values x 8 bytes), then flat.
    window = 7 * 18000 * 8 / 2**20
    ys = [10 + window * min(t, 600.0) / 600.0 + rng.gauss(0, 0.05) for t in T]
    v = leak_verdict("client", T, ys, [0] * len(T), limit, WARMUP, across_events=True)
    assert not v.leaks, v.line()


def test_outages_fall_between_restarts():
    for duration, every in ((1800, 300), (180, 60), (600, 120)):
        restarts = plan_restarts(duration, every)
        for s, e in plan_outages(duration, every, 2, 20):
            assert 0 <= s < e <= duration
            assert all(not (s - 10 <= r <= e + 10) for r in restarts), (duration, s, e, restarts)
    assert plan_restarts(1800, 300) == [300, 600, 900, 1200, 1500]
    assert plan_outages(1800, 300, 2, 20) == [(740.0, 760.0), (1340.0, 1360.0)]


def snap(t, requests, responses, abandoned=0, in_flight=0, timeouts=0, breaks=0, oldest=0.0):
    return {
        "t_s": t, "requests": requests, "responses": responses, "abandoned": abandoned, "in_flight": in_flight,
        "unaccounted": requests - responses - abandoned - in_flight, "response_timeouts": timeouts,
        "stream_breaks": breaks, "oldest_in_flight_ms": oldest,
    }


def test_a_clean_run_loses_nothing():
    snaps = [snap(10 * k, 300 * k, 300 * k - 3, in_flight=3) for k in range(1, 10)]
    acc = request_accounting(snaps, 0.0, WARMUP, 4, 0)
    assert acc.failures == [] and acc.requests == 2700 and acc.responses == 2697


def test_requests_abandoned_in_an_outage_are_expected_but_not_outside():
    outage = Window("outage", 35.0, 58.0)
    snaps = [snap(10, 300, 300), snap(20, 600, 600), snap(30, 900, 900), snap(40, 1000, 996, abandoned=4, timeouts=4, breaks=4),
             snap(50, 1000, 996, abandoned=4, timeouts=4, breaks=4), snap(60, 1300, 1296, abandoned=4, timeouts=4, breaks=4)]
    assert request_accounting(snaps, 0.0, [outage], 4, 0).failures == []
    # The same breaks with no outage to explain them.
    acc = request_accounting(snaps, 0.0, [], 4, 0)
    assert acc.abandoned_outside == 4 and acc.timeouts_outside == 4
    assert any("failed outside restarts and outages" in f for f in acc.failures)


def test_a_request_never_answered_nor_abandoned_is_lost():
    snaps = [snap(10, 300, 299, in_flight=1, oldest=20.0), snap(20, 500, 498, in_flight=2, oldest=9000.0)]
    acc = request_accounting(snaps, 0.0, [], 4, 0)
    assert acc.stuck_samples == 1 and any("lost requests" in f for f in acc.failures)
    # ... unless it is inside an outage (the link gives up on it later, as abandoned).
    assert request_accounting(snaps, 0.0, [Window("outage", 15.0, 25.0)], 4, 0).failures == []


def test_requests_unaccounted_at_the_end_or_beyond_the_fleet_fail():
    snaps = [snap(10, 300, 300)]
    assert any("never answered" in f for f in request_accounting(snaps, 0.0, [], 4, 2).failures)
    bad = [dict(snap(10, 300, 200), unaccounted=100)]
    assert any("do not add up" in f for f in request_accounting(bad, 0.0, [], 4, 0).failures)


def test_the_harness_clock_offset_is_applied():
    # A break at snapshot time 40 is at harness time 140, inside a restart window there.
    snaps = [snap(30, 900, 900), snap(40, 1000, 999, abandoned=1, breaks=1)]
    assert request_accounting(snaps, 100.0, [Window("restart", 135.0, 150.0)], 4, 0).failures == []
    assert request_accounting(snaps, 0.0, [Window("restart", 135.0, 150.0)], 4, 0).failures != []


def test_starved_ticks_count_only_outside_windows():
    rows = [(t / 30, 5.0 <= t / 30 <= 6.0 or t == 300) for t in range(0, 600)]
    # Ticks 150..180 starve in [5, 6] s (client clock), and tick 300 (10 s).
    assert soak.starved_outside(rows, 100.0, [Window("outage", 104.0, 107.0)]) == 1


def test_a_healthy_client_report_passes_and_violations_fail():
    healthy = {"ticks": 54000, "missed_deadlines": 3, "reconnects": 7, "boundary_jump": {"max": 5.5e-3},
               "position_limit_violations": 0, "velocity_limit_violations": 0, "acceleration_limit_violations": 0,
               "dropped_records": 0, "error": None}
    assert soak.client_checks(healthy, 0, 0, 5) == []
    fails = soak.client_checks(dict(healthy, velocity_limit_violations=2, reconnects=1), 0, 3, 5)
    assert len(fails) == 3
    assert soak.client_checks(None, 1, 0, 5) == ["real client: no report (exit status 1)"]


def test_metrics_text_is_parsed():
    m = soak.parse_metrics('# HELP x\nabp_streams_in_flight 65\nabp_requests_total{method="stream_predict"} 10\n'
                           'abp_requests_total{method="predict"} 2\n# EOF\n')
    assert m["abp_streams_in_flight"] == 65 and soak.metric_sum(m, "abp_requests_total") == 12


def test_vision_picks_the_camera_policy_and_a_small_fleet_unless_told():
    a = soak.argparse.Namespace(vision=True, model=None, robots=None)
    soak.resolve_defaults(a)
    assert (a.model.name, a.robots) == ("turntable-vision", 4)
    a = soak.argparse.Namespace(vision=False, model=None, robots=None)
    soak.resolve_defaults(a)
    assert (a.model.name, a.robots) == ("turntable", 64)
    a = soak.argparse.Namespace(vision=True, model=Path("/m"), robots=9)
    soak.resolve_defaults(a)
    assert (a.model, a.robots) == (Path("/m"), 9)


def test_the_real_client_replays_each_cameras_own_frames(tmp_path):
    model = soak.ROOT / "models/turntable-vision"
    args = soak.client_camera_args(model, model / "parity_images", tmp_path)
    assert args == ["--camera", f"front=replay:{tmp_path / 'front'}", "--camera", f"side=replay:{tmp_path / 'side'}"]
    assert sorted(f.name for f in (tmp_path / "front").iterdir()) == [f"{i}.front.png" for i in range(6)]
    assert soak.client_camera_args(soak.ROOT / "models/turntable", model / "parity_images", tmp_path) == []
    with pytest.raises(RuntimeError, match="camera `front`"):
        soak.client_camera_args(model, tmp_path / "nothing", tmp_path / "out")


def test_a_camera_soak_fails_when_the_mock_robots_sent_no_images():
    assert soak.image_checks({"images_per_request": 2, "image_bytes_per_request": 9154.0}, 2) == []
    assert soak.image_checks({}, 0) == []
    fails = soak.image_checks({"images_per_request": 0, "image_bytes_per_request": 0.0}, 2)
    assert fails == ["mock robots sent 0 images a request, the model takes 2", "mock robots sent no image bytes"]
