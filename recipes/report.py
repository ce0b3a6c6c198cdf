"""``rlaif report RUN_DIR``: one self-contained HTML report (and a markdown one) of a pipeline run.

Reads (:func:`rlaif.eval.report.write_report`) what ``rlaif pipeline`` wrote into ``RUN_DIR`` and writes
``RUN_DIR/report/``: ``report.html`` (figures and the sample video embedded
as data URIs: one file to send or open anywhere), ``report.md`` with the same
content linking ``figures/*.png`` and ``pair.webm`` beside it. Sections:

1. the run (preset, stage timings, what the models are);
2. Table 1 (the critic's accuracy per split; free generation and the forced
   binary verdict) next to the seed paper's numbers;
3. a sample test pair: the video the critic watched, its analysis and
   verdict, and the ground truth's chain of thought;
4. reward quality per task (Figure 5 style);
5. policy success curves (Figure 3 style), the final success table and
   frame strips (Figure 4 style);
6. the manifest (config, versions, seeds, hashes).

A missing piece (a stage not run yet) is reported as missing, not fatal.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import rlaif  # noqa: F401  (headless GL backend first)
from rlaif_recipes._config import InputError, cfg
from rlaif.eval.report import DEFAULT_TITLE, write_report

POSITIONAL = "run"  # `rlaif report RUN_DIR`


@dataclass
class ReportConfig:
    """Write the HTML + markdown report of a pipeline run directory."""

    run: str = cfg("runs/pipeline", "the run directory (`rlaif pipeline --out`); also the first positional argument")
    out: Optional[str] = cfg(None, "output directory; default RUN/report")
    title: str = cfg(DEFAULT_TITLE, "report title")


def run(config: ReportConfig) -> dict:
    # checked here, not in the config: `rlaif pipeline --dry-run` builds this config before the run directory exists
    if not Path(config.run).is_dir():
        raise InputError(f"run directory {config.run} does not exist; pass the --out of `rlaif pipeline`")
    return write_report(config.run, config.out, title=config.title)


CONFIG = ReportConfig
