"""How close generated buildings are to the ground truth, the way the paper measures it.

The paper's Table 1 reports, per test area, the RMSE (metres) between generated and real
buildings and their BMQI. :mod:`.matching` pairs generated and ground-truth buildings by id and
measures every pair (:mod:`.metrics`: distances, volumes, roof area, BMQI with the ground-truth
footprint, validity); :mod:`.report` writes the per-area tables and the JSON report,
:mod:`.plots` the figures, :mod:`.experiment` runs the paper's comparison on held-out areas.
"""

from cityweaver.evaluate.matching import (
    Evaluation,
    Reference,
    evaluate,
    evaluate_features,
    load_references,
)
from cityweaver.evaluate.report import json_report, markdown_report, markdown_table

__all__ = ["Evaluation", "Reference", "evaluate", "evaluate_features", "json_report",
           "load_references", "markdown_report", "markdown_table"]
