"""The paper's two claims, seed by seed, from a ``paper_claims`` sweep's results.csv.

``python -m platoon.studies.claims reports/paper_sweep/results.csv`` prints, per setting (N, R),
the mean and standard deviation of max |d omega| and of the omega overshoot after the leader's
deceleration, and in what fraction of seeds each claim holds, with the thresholds of
``tests/analysis/test_replay_report.py::test_paper_claims_hold``:

1. R > 0 tames abrupt wheel acceleration: max |d omega| with R = 5e-5 I below 0.5x that with
   R = 0, for the same N and seed;
2. N = 2 cuts the overshoot: the overshoot with N = 2 below 0.6x that with N = 1 (R > 0, same seed).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from platoon.studies.sweep import read_rows

__all__ = ["claims"]


def claims(rows: list[dict]) -> str:
    """The markdown tables of the two claims (successful runs only)."""
    by: dict[tuple[int, str, int], dict] = {}
    for r in rows:
        if r.get("status") != 0:
            continue
        n = int(json.loads(str(r["mpc.horizon"])))
        R = "0" if json.loads(str(r["mpc.R"]))[0] == 0 else "5e-5 I"
        by[(n, R, int(r["seed"]))] = r
    seeds = sorted({s for _, _, s in by})

    def stats(vals: list[float]) -> str:
        if not vals:
            return "–"
        m = sum(vals) / len(vals)
        sd = math.sqrt(sum((v - m) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else math.nan
        return f"{m:.3f} ± {sd:.3f}"

    lines = [
        "| N | R | runs | max \\|Δω\\| per step [rad/s] | ω overshoot after the deceleration [rad/s] |",
        "|---|---|---|---|---|",
    ]
    for n in (1, 2):
        for R in ("0", "5e-5 I"):
            rs = [by[(n, R, s)] for s in seeds if (n, R, s) in by]
            lines.append(
                f"| {n} | {R} | {len(rs)} | {stats([r['max_abs_domega_max'] for r in rs])} "
                f"| {stats([r['omega_overshoot_max'] for r in rs])} |"
            )
    held1 = {n: [s for s in seeds if (n, "0", s) in by and (n, "5e-5 I", s) in by] for n in (1, 2)}
    ok1 = {
        n: sum(
            by[(n, "5e-5 I", s)]["max_abs_domega_max"] < 0.5 * by[(n, "0", s)]["max_abs_domega_max"]
            for s in held1[n]
        )
        for n in (1, 2)
    }
    pair2 = [s for s in seeds if (1, "5e-5 I", s) in by and (2, "5e-5 I", s) in by]
    ok2 = sum(
        by[(2, "5e-5 I", s)]["omega_overshoot_max"] < 0.6 * by[(1, "5e-5 I", s)]["omega_overshoot_max"]
        for s in pair2
    )
    lines += [
        "",
        "| claim (seed by seed) | holds in |",
        "|---|---|",
        f"| R > 0: max \\|Δω\\| below 0.5× that with R = 0, N = 1 | {ok1[1]} of {len(held1[1])} seeds |",
        f"| R > 0: max \\|Δω\\| below 0.5× that with R = 0, N = 2 | {ok1[2]} of {len(held1[2])} seeds |",
        f"| N = 2: overshoot below 0.6× that with N = 1 (R > 0) | {ok2} of {len(pair2)} seeds |",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print the claims of the results.csv named by the first argument."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m platoon.studies.claims RESULTS.csv", file=sys.stderr)
        return 2
    rows = read_rows(Path(args[0]))
    if not rows:
        print(f"error: {args[0]}: no rows", file=sys.stderr)
        return 2
    print(claims(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
