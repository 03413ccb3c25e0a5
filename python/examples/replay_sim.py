"""The whole abpolicy client pattern in one loop: a simulator recording's states drive abp-server.

Every tick (30 Hz on a virtual clock) takes the recorded state; every ``--replan`` ticks the newest
observation goes out on the stream (one in flight), and its chunk takes over at the first tick after the
answer arrives, re-anchored by CCR to what was really commanded. The trajectory holds (never extrapolates)
when it runs out. Prints one JSON line: ticks, chunks, starved ticks, round trips, the largest commanded
step, and the error against the expert's recorded actions. Record one with
``abp-sim record --task lift --episodes 1 --out rec`` and serve ``models/turntable``; then
``python replay_sim.py --url http://127.0.0.1:50051 --recording rec/episode_000000.csv``.
"""

import argparse, csv, json, math, sys
import numpy as np
import abpolicy


def columns(rows, prefix):  # the recording's `prefix.0`, `prefix.1`, ... columns as [T, n]
    names = sorted((k for k in rows[0] if k.startswith(prefix + ".")), key=lambda k: int(k.rsplit(".", 1)[1]))
    return np.array([[float(r[k]) for k in names] for r in rows])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", required=True)
    ap.add_argument("--recording", required=True, help="an abp-sim episode CSV")
    ap.add_argument("--replan", type=int, default=8, help="ticks between observations")
    args = ap.parse_args()
    rows = list(csv.DictReader(open(args.recording)))
    states, expert = columns(rows, "state"), columns(rows, "action")
    with abpolicy.PolicyClient(args.url) as client, client.stream() as stream:
        spec = client.spec()
        timing, dt, hist = abpolicy.ChunkTiming.from_spec(spec), 1.0 / spec.control_rate_hz, spec.observation.state_history
        extras = {e.name: columns(rows, "extra." + e.name) for e in spec.observation.extras}
        plan, pending, times, commands, rtts, starved = None, None, [], [], [], 0
        for k in range(len(rows)):
            t = k * dt
            if k % args.replan == 0 and pending is None:  # observe: the state history, oldest first
                window = states[np.clip(np.arange(k - hist + 1, k + 1), 0, None)]
                pred = stream.predict(window, extras={n: v[k] for n, v in extras.items()}, seed=k)
                rtts.append(pred.round_trip_ms)
                arrival = k + max(1, math.ceil(pred.round_trip_ms / 1e3 / dt))  # the first tick after it
                pending = (arrival, abpolicy.Trajectory(pred.control_points, timing, t_obs=t))
            if pending is not None and k >= pending[0]:  # switch: CCR against what was commanded
                new = pending[1]
                try:
                    new = new.refit(times, np.array(commands), t, n_free=spec.ccr.n_free,
                                    last_point_weight=spec.ccr.last_point_weight, refit_dims=spec.refit_dims)
                except (abpolicy.SplineError, ValueError):
                    pass  # too little history (the first chunk): switch to the prediction as is
                plan, pending = new, None
            if plan is None:
                continue  # no chunk yet: a real arm would hold its pose
            starved += not plan.covers(t)
            times.append(t)
            commands.append(plan.position(t))
    if not commands:
        print("no chunk arrived", file=sys.stderr)
        return 1
    cmd = np.array(commands)
    print(json.dumps({"ticks": len(rows), "commanded": len(cmd), "chunks": len(rtts), "starved": starved,
                      "rtt_ms_median": float(np.median(rtts)),
                      "max_step": float(np.abs(np.diff(cmd, axis=0)).max()) if len(cmd) > 1 else 0.0,
                      "mae_vs_expert": float(np.abs(cmd - expert[len(rows) - len(cmd):]).mean())}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
