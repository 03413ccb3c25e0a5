#!/usr/bin/env python3
"""The anchor for abp-tick-jitter: a plain Python control loop paced with time.sleep, as in the
paper authors' deployment code (do the tick's work, then sleep for the rest of the period).

Reports p50/p99/max of |tick interval - period| and of the wake-up latency after each nominal
deadline, in microseconds, over the same duration and rate as the Rust loop.

    python3 client/bench/tick_jitter.py --rate 30 --duration 60
"""

import argparse
import json
import time


def percentile(sorted_values, q):
    """numpy's default (linear) percentile of an already sorted list."""
    if not sorted_values:
        return float("nan")
    h = (len(sorted_values) - 1) * q / 100.0
    lo = int(h)
    hi = min(lo + 1, len(sorted_values) - 1)
    return sorted_values[lo] + (h - lo) * (sorted_values[hi] - sorted_values[lo])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=30.0)
    parser.add_argument("--duration", type=float, default=60.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    period = 1.0 / args.rate
    ticks = int(round(args.duration * args.rate))
    wakes = []
    start = time.perf_counter()
    state = [0.0] * 7
    for k in range(ticks):
        t = time.perf_counter()
        wakes.append(t)
        # A token amount of per-tick work (read state, evaluate, command).
        state = [s + 0.001 * (k % 7) for s in state]
        elapsed = time.perf_counter() - t
        time.sleep(max(0.0, period - elapsed))
    period_err = sorted(abs((b - a) - period) * 1e6 for a, b in zip(wakes, wakes[1:]))
    wake_late = sorted(max(0.0, (w - (start + k * period))) * 1e6 for k, w in enumerate(wakes))
    figures = {
        "mode": "python time.sleep loop",
        "rate_hz": args.rate,
        "duration_s": args.duration,
        "ticks": ticks,
        "period_error_us": {q: percentile(period_err, p) for q, p in (("p50", 50), ("p99", 99))},
        "wake_latency_us": {q: percentile(wake_late, p) for q, p in (("p50", 50), ("p99", 99))},
    }
    figures["period_error_us"]["max"] = period_err[-1]
    figures["wake_latency_us"]["max"] = wake_late[-1]
    if args.json:
        print(json.dumps(figures))
    else:
        pe, wl = figures["period_error_us"], figures["wake_latency_us"]
        print(
            f"python time.sleep loop ({args.rate} Hz, {args.duration} s, {ticks} ticks): period error "
            f"p50/p99/max {pe['p50']:.1f}/{pe['p99']:.1f}/{pe['max']:.1f} us; wake latency (drift from "
            f"t0 + k/rate) p50/p99/max {wl['p50']:.1f}/{wl['p99']:.1f}/{wl['max']:.1f} us"
        )


if __name__ == "__main__":
    main()
