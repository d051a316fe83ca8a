"""Writes (or rewrites) the statistics report of a study from its results: nothing is trained or evaluated.

    python recipes/study_report.py studies/acc                  # -> studies/acc/report/
    python recipes/study_report.py studies/highway out=docs/results/study_highway reps=10000
    python recipes/study_report.py docs/results/study_highway out=docs/results/study_highway   # rebuilt from the rows
    python -m torchrl_srpo.recipes.study_report studies/acc     # the same, from an installed package

The study folder is ``<root>/<study>`` as ``recipes/study.py`` writes it: ``eval.csv`` (from
``recipes/evaluate.py``), the run directories ``<method>-seed<k>/`` with their ``metrics.csv``
(for the training curves) and ``study.json`` (the study's commands and machine). The report
(``report.md``, ``stats_<table>.csv``, PNGs; see :mod:`torchrl_srpo.studies.report`) has, per
table of the paper, the mean and IQM of every method with 95 % stratified-bootstrap intervals,
SRPO's probability of improvement over each baseline, Welch's and the permutation test, and the
smallest difference these seeds can detect at 80 % power; where the runs keep evaluated learning
curves (``eval_curve.csv``), per curve condition the curves with IQM bands and the frames to the
study's threshold, the normalised area under the curve and the final return, against the reference.

A report written elsewhere (``out=``) carries the rows it is computed from: ``eval.csv``,
``eval_summary.csv``, ``study.json`` and each run's ``metrics.csv``, ``eval_curve.csv`` (where the
runs have evaluated learning curves), ``config.yaml`` and ``summary.json`` are copied into ``out`` first (with ``seeds``, only those seeds' rows and runs),
and the report is computed from the copies, so that ``out`` rebuilds it alone. ``out`` must be a
new or empty folder, or one holding this study's earlier publication (its ``study.json`` starts
with the same invocation); any other folder is refused before anything is written.

Options (``key=value``): ``out`` (default ``<study folder>/report``), ``reps`` (bootstrap
replications, default 2000), ``seed`` (of the bootstrap and the permutations, default 0),
``reference`` (the method compared with every other one, as ``eval.csv`` labels it; default:
the reference of the study ``study.json`` names, under its runs' label, e.g. ``PPO`` in a sensitivity
study and ``PPO+SRPO (lambda=10 sigma_J)`` in the highway study at its highway default; else ``PPO+SRPO``), ``seeds`` (a comma list: report only
those seeds' runs, e.g. a replication on fresh seeds; default all), ``partial`` (``true``: write the
report even from an incomplete ``eval.csv``, naming what is missing; default ``false``: an
``eval.csv`` cut short, or lacking a score of some method, seed or condition, is refused with one
line naming what is missing, exit status 1).
"""
from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Sequence

from torchrl_srpo.recipes import command as recipe_command
from torchrl_srpo.studies.statistics import DEFAULT_REPS
from torchrl_srpo.studies.report import REPORT_FILE, check_publication_folder, publish_study_rows, write_study_report
from torchrl_srpo.training.config import ConfigError, parse_options
from torchrl_srpo.training.run import run_cli

OPTIONS: dict[str, Any] = {"out": "", "reps": DEFAULT_REPS, "seed": 0, "reference": "", "seeds": "",
                           "partial": False}
USAGE = ("python recipes/study_report.py <study folder> [out=<folder>] [reps=N] [seed=N] [reference=<method>] "
         "[seeds=a,b,...] [partial=true]")


def parse_arguments(argv: Sequence[str]) -> tuple[Path, dict[str, Any]]:
    """Splits the command line into the study folder and the typed, checked options.

    Raises:
        ConfigError: not exactly one folder, an unknown option or a bad value, naming it.

    Examples:
        >>> parse_arguments(["studies/acc", "reps=100"])[1]["reps"]
        100
    """
    words, options = parse_options(argv, OPTIONS)
    folders = [Path(word) for word in words]
    if len(folders) != 1:
        raise ConfigError(f"name one study folder ({USAGE}); got {[str(f) for f in folders] or 'none'}")
    if options["reps"] < 1:
        raise ConfigError(f"option 'reps' = {options['reps']}: must be >= 1")
    try:
        options["seeds"] = [int(s) for s in options["seeds"].split(",")] if options["seeds"] else None
    except ValueError as err:
        raise ConfigError(f"option 'seeds' = {options['seeds']!r}: a comma list of integers ({err})") from None
    return folders[0], options


def main(argv: list[str] | None = None) -> list[Path]:
    """Writes the report of the study folder named in ``argv``; returns the files written."""
    argv = sys.argv[1:] if argv is None else argv
    folder, options = parse_arguments(argv)
    if options["out"] and Path(options["out"]).resolve() != folder.resolve():
        check_publication_folder(folder, options["out"])  # never over another study's files
        # a report published elsewhere carries its rows, and is computed from the copies
        copied = publish_study_rows(folder, options["out"], seeds=options["seeds"])
        print(f"per-run rows: {len(copied)} files copied into {options['out']}")
        folder = Path(options["out"])
    written = write_study_report(folder, options["out"] or None, reps=options["reps"], seed=options["seed"],
                                 command=f"`{recipe_command('study_report')} {' '.join(argv)}`",
                                 reference=options["reference"] or None,
                                 seeds=options["seeds"], partial=options["partial"])
    report = next(path for path in written if path.name == REPORT_FILE)
    print(f"study report: {report} ({len(written) - 1} tables and figures beside it)")
    return written


if __name__ == "__main__":
    run_cli(main)
