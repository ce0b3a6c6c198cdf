"""Figure 3 on this CPU from committed ``rlaif compare-rewards`` results: one panel per task, a line per reward row.

Merges the ``runs`` of several ``results.json`` files (each ``PATH[:SUFFIX]``, ``SUFFIX`` appended to that file's
row labels, e.g. to tell the standardised online rows from the raw ones) and keeps the rows named by
``--rewards`` (``results.json``'s canonical ``reward`` names), and any single runs given with ``--metrics
LABEL=PATH`` (a ``rlaif train-policy`` output's ``metrics.json``). Reads JSON only; writes one PNG.

    python benchmarks/plot_figure3.py \\
      benchmarks/results/online_preference_30k/results.json \\
      "benchmarks/results/online_preference_normalised/critic_online/results.json: (standardised)" \\
      "benchmarks/results/online_preference_normalised/oracle_results.json: (standardised)" \\
      --rewards env,sparse,liv,critic-offline,critic-online,oracle-online --skip-online-of 0 \\
      --out benchmarks/results/online_preference_30k/figure3.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("results", nargs="*", help="results.json paths, each optionally ':SUFFIX' for its labels")
    p.add_argument("--metrics", action="append", default=[], metavar="LABEL=PATH",
                   help="one `rlaif train-policy` run's metrics.json as a line named LABEL (its task's panel); "
                        "repeatable, runs with the same LABEL and task are seeds of one line")
    p.add_argument("--rewards", default="env,sparse,liv,critic-offline,critic-online,oracle-online")
    p.add_argument("--skip-online-of", type=int, action="append", default=[],
                   help="the index of a results file whose online rows (critic-online, oracle-online) are left out "
                        "(superseded by a later file's); repeatable")
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--title", default="SAC on state, reward from rendered frames: success rate over training, "
                                      "mean ± s.e. over seeds (n per line)")
    args = p.parse_args(argv)
    keep = args.rewards.split(",")
    curves: dict[str, dict[str, list]] = {}
    for i, spec in enumerate(args.results):
        path, _, suffix = spec.partition(":")
        if not Path(path).exists():
            raise SystemExit(f"{path}: no such results file (a `rlaif compare-rewards` output's results.json)")
        for run in json.loads(Path(path).read_text())["runs"]:
            if run["reward"] not in keep:
                continue
            if i in args.skip_online_of and run["reward"] in ("critic-online", "oracle-online"):
                continue
            label = run["reward"] + suffix
            curves.setdefault(run["task"], {}).setdefault(label, []).append([tuple(x) for x in run["curve"]])
    for spec in args.metrics:
        label, sep, path = spec.partition("=")
        if not sep or not Path(path).exists():
            raise SystemExit(f"--metrics {spec!r}: need LABEL=PATH to an existing metrics.json")
        m = json.loads(Path(path).read_text())
        curve = [(e["frame"], e["success_rate"]) for e in m["evals"]]
        curves.setdefault(m["task"], {}).setdefault(label, []).append(curve)
    if not curves:
        raise SystemExit(f"no runs with a reward in {keep}")
    from rlaif.eval import plot_success_curves

    print(plot_success_curves(curves, args.out, title=args.title))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
