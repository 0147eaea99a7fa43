"""Markdown table of `flowkit deploy` output folders: success with Wilson 95 % CI, failure reasons, latencies.

    .venv/bin/python benchmarks/deploy_report.py deploy-bench/*
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

from flowkit.deploy.run import LOG_FILE, summarize


def main(folders: list[str]) -> None:
    print("| run | task | robot | policy | perception | viewpoint | success | Wilson 95 % | failures | "
          "perception ms/frame | predict ms | control ms |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for f in folders:
        log = Path(f) / LOG_FILE
        if not log.is_file():
            continue
        recs = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
        if not recs:
            continue
        s = summarize(recs)
        r0 = recs[0]
        lat = lambda k: np.nanmean([r["latency_ms"].get(k, np.nan) for r in recs])  # noqa: E731
        fails = ", ".join(f"{k} {v}" for k, v in sorted(s.reasons.items())) or "-"
        perc = lat("perception_per_frame")
        print(f"| {Path(f).name} | {r0['task']} | {r0['robot']} | {r0['policy']} | {r0['perception']} | "
              f"{r0['viewpoint']} | {s.successes}/{s.trials} | {100 * s.ci_low:.0f}-{100 * s.ci_high:.0f} % | {fails} | "
              f"{'-' if np.isnan(perc) else f'{perc:.0f}'} | {lat('predict'):.1f} | {lat('control'):.1f} |")


if __name__ == "__main__":
    main(sys.argv[1:])
