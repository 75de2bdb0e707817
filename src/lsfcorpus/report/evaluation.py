"""The evaluation as files: its tables and metrics (numbers, from
:mod:`lsfcorpus.annotation.evaluate`) and its figures (drawn here, by
:mod:`lsfcorpus.report.confusion`). Evaluation returns numbers; the report draws them.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from lsfcorpus.annotation.evaluate import (
    cell_dir,
    cells,
    per_class_table,
    write_cell_tables,
    write_metrics,
    write_summary,
)
from lsfcorpus.report.confusion import plot_confusion, plot_per_class_f1, plot_reliability


def draw_cell(r: Mapping[str, Any], d: Path, title: str) -> list[Path]:
    """One protocol x annotator's figures in its folder ``d``: ``confusion.png``,
    ``per_class_f1.png`` and, when its records carried confidences, ``reliability.png``."""
    written = [plot_confusion(r["confusion"]["counts"], r["confusion"]["normalised"],
                              d / "confusion.png", title=title),
               plot_per_class_f1(per_class_table(r), d / "per_class_f1.png", title=title)]
    cal = r.get("calibration")
    if cal:
        written.append(plot_reliability(cal["bins"], d / "reliability.png", ece=cal["ece"],
                                        title=title))
    return written


def write_evaluation(
    result: Mapping[str, Any], out_dir: str | Path, metrics_json: str | Path
) -> list[Path]:
    """Write the evaluation: CSV tables, PNG figures and the metrics JSON (all atomic).

    Layout::

        out_dir/summary.csv
        out_dir/<protocol>/<annotator>/confusion_counts.csv
        out_dir/<protocol>/<annotator>/confusion_normalised.csv
        out_dir/<protocol>/<annotator>/confusion.png
        out_dir/<protocol>/<annotator>/per_class.csv
        out_dir/<protocol>/<annotator>/per_class_f1.png
        out_dir/<protocol>/<annotator>/per_actor.csv
        out_dir/<protocol>/<annotator>/reliability.png   (records with confidences)
        metrics_json   (everything in ``result``; NaN written as null)

    Parameters
    ----------
    result : dict
        From :func:`lsfcorpus.annotation.evaluate.evaluate`.
    out_dir : path
    metrics_json : path

    Returns
    -------
    list of Path
        Files written; the metrics JSON last, after every table and figure.
    """
    written = [write_summary(result, out_dir)]
    for protocol, annotator, r in cells(result):
        d = cell_dir(out_dir, protocol, annotator)
        written += write_cell_tables(r, d)
        written += draw_cell(r, d, title=f"{protocol} / {annotator}")
    written.append(write_metrics(result, metrics_json))
    return written
