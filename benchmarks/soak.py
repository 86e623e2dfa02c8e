#!/usr/bin/env python3
"""Soak (issue 13, item 9): both sites at 1 kHz over 50 ms delay and 10 % Gilbert–Elliott loss
(mean burst 4), with a dashboard (on a pseudo-terminal) and a recorder attached, for --minutes.

Measures the resident memory of every process (growth from the end of the warm-up to the end),
the loop-period p99 of each site over the first and the last window after the warm-up (from the
sites' own period histograms), and counts the follower's HOLDs. Targets: growth < 10 MB per
process, no HOLD, last/first p99 within 20 %.

Prints a table, then as the LAST stdout line one JSON object. Progress goes to stderr.

    python benchmarks/soak.py --minutes 30        # the issue's run (warm-up 1 min, windows 5 min)
    python benchmarks/soak.py --minutes 3         # a quick look (windows scale down to a quarter)
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from telecath.experiments.soak import SoakConfig, run_soak  # noqa: E402
from transport.flags import stderr_progress  # noqa: E402


def _rt_flags(priority: int | None) -> tuple[str, ...]:
    if priority is None:
        return ()
    if not 2 <= priority <= 99:
        raise SystemExit(f"soak: --rt-priority must be 2..99, got {priority}")
    return ("--rt-priority", str(priority), "--rt-io-priority", str(priority - 1))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=30.0, help="run length after start-up (default 30)")
    parser.add_argument("--keep", metavar="DIR", help="keep the logs and the recording in DIR")
    parser.add_argument("--rt-priority", type=int, metavar="N",
                        help="run both sites' loops at SCHED_FIFO priority N and their Zenoh threads at N-1 (root), "
                             "so other work on the box waits for them")
    args = parser.parse_args()
    duration = args.minutes * 60.0
    window = min(300.0, duration / 4)
    config = SoakConfig(duration_s=duration, warmup_s=min(60.0, duration / 6), window_s=window,
                        sample_s=min(5.0, duration / 60),
                        site_flags=_rt_flags(args.rt_priority))
    work = Path(args.keep) if args.keep else Path(tempfile.mkdtemp(prefix="telecath-soak-"))
    work.mkdir(parents=True, exist_ok=True)
    with stderr_progress() as progress:
        task = progress.add_task("soak", total=duration)
        report = run_soak(config, work, on_progress=lambda t: progress.update(task, completed=t))
        progress.update(task, completed=duration)
    result = report.to_dict()
    print(f"soak {args.minutes:g} min, impairment {result['impairment']}, site flags {result['site_flags']}, logs in {work}")
    print(f"{'process':<10} {'RSS end MB':>10} {'growth MB':>10}")
    for name, growth in result["rss_growth_mb"].items():
        print(f"{name:<10} {result['rss_mb_end'][name]:>10} {growth:>10}")
    for name, series in result["rss_mb_series"].items():
        print(f"{name} RSS MB over time: " + ", ".join(f"{t:g}s {mb:g}" for t, mb in series))
    for site, loop in result["loop_p99_us"].items():
        print(f"{site} loop p99: first {loop['first']} us, last {loop['last']} us, ratio {loop['ratio']}")
    print(f"follower HOLDs: {result['holds']}; not-ENGAGED samples: {result['not_engaged_samples']}; "
          f"overruns: {result['overruns']}")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
