"""The evaluation as a Markdown table (like the paper's Table 1) and as a JSON report."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from cityweaver.evaluate.matching import Evaluation
from cityweaver.evaluate.metrics import (
    STATUS_DUPLICATE,
    STATUS_ERROR,
    STATUS_MISSING_GENERATED,
    STATUS_MISSING_GROUND_TRUTH,
    STATUS_NO_MESH_GENERATED,
)
from cityweaver.evaluate.roofs import roof_markdown
from cityweaver.io.atomic import atomic_output
from cityweaver.io.jsonable import jsonable
from cityweaver.quality import bmqi

DEFINITION = {
    "matching": "buildings are matched by CityObject id; ids on one side only are counted",
    "samples_per_surface": "points drawn uniformly by area on each surface (both directions)",
    "seed": "numpy default_rng seed of the generated surface's samples; ground truth uses seed+1",
    "distance": "exact point-to-triangle distance to the other surface",
    "rmse": "sqrt(mean(d^2)) over both directions' distances, metres",
    "chamfer": "mean of the two directions' mean distances, metres",
    "hausdorff": "largest sampled distance in either direction, metres (lower bound)",
    "volume_diff": "generated minus ground-truth volume, m^3 (divergence theorem when closed and "
                   "consistently oriented, else roof-minus-ground 2.5D integral)",
    "roof_area_diff": "generated minus ground-truth area of roof-typed faces, m^2",
    "bmqi": "cityweaver.quality.bmqi.score(mesh, ground-truth footprint).bmqi",
    "generated_geometry": "each object's lod \"2.0\" solid (what generate writes), else its "
                          "highest LoD (at least 1)",
    "ground_truth_geometry": "highest LoD of the ground-truth building (at least 2)",
}

# Columns of the Markdown table: (metric, header, format).
TABLE_COLUMNS = (("rmse", "RMSE (m)", "{:.3f}"), ("chamfer", "Chamfer (m)", "{:.3f}"),
                 ("hausdorff", "Hausdorff (m)", "{:.2f}"),
                 ("volume_rel_diff", "volume diff (rel.)", "{:+.3f}"),
                 ("roof_area_diff", "roof area diff (m²)", "{:+.1f}"),
                 ("bmqi_generated", "BMQI", "{:.3f}"),
                 ("bmqi_ground_truth", "BMQI ground truth", "{:.3f}"),
                 ("valid_generated", "valid", "{:.0%}"),
                 ("valid_ground_truth", "valid GT", "{:.0%}"),
                 ("closed_generated", "closed", "{:.0%}"))


def cell(stat: dict[str, Any] | None, fmt: str = "{:.3f}") -> str:
    """A table cell ``mean / median`` of a summarised metric (``–`` where there is none)."""
    if not stat or stat.get("mean") is None:
        return "–"
    return f"{fmt.format(stat['mean'])} / {fmt.format(stat['median'])}"


def _missing(s: dict[str, Any]) -> str:
    st = s["status"]
    return f"{st.get(STATUS_MISSING_GENERATED, 0)} / {st.get(STATUS_MISSING_GROUND_TRUTH, 0)}"


def _failed(s: dict[str, Any]) -> int:
    st = s["status"]
    return sum(st.get(k, 0) for k in (STATUS_NO_MESH_GENERATED, STATUS_ERROR, STATUS_DUPLICATE))


def markdown_table(ev: Evaluation) -> str:
    """Per-area and overall table, each cell ``mean / median`` like the paper's Table 1."""
    summary = ev.summary()
    cols = [c for c in TABLE_COLUMNS if any(c[0] in s for s in summary.values())]
    head = ["area", "GT (with LoD2)", "pairs", "missing gen / GT", "unusable gen"]
    head += [c[1] for c in cols]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for area, s in summary.items():
        name = f"**{area}**" if area == "overall" else area
        cells = [name, f"{s['ground_truth']} ({s['ground_truth_lod2']})", str(s["pairs"]),
                 _missing(s), str(_failed(s))]
        cells += [cell(s.get(m), fmt) for m, _, fmt in cols]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(ev: Evaluation, plots: Sequence[str] = ()) -> str:
    """A self-explaining Markdown report: what was compared, how, and the table."""
    worst = sorted(ev.pairs(), key=lambda r: -r["rmse"])[:10]
    parts = [
        f"# cityweaver evaluation: {ev.method}",
        "",
        f"- generated: {', '.join(ev.generated) or '(in memory)'}",
        f"- ground truth: {', '.join(ev.ground_truth) or '(in memory)'}",
        (f"- {ev.samples} points per surface, seed {ev.seed}; cells are mean / median over the "
         "matched pairs; distances in metres."),
        ("- missing gen / GT: ground-truth buildings with LoD2 that were not generated / "
         "generated ids absent from the ground truth; unusable gen: generated without geometry, "
         "failed measurement or duplicate id."),
        "",
        markdown_table(ev),
        "",
        *_roof_section(ev),
        ("RMSE: sqrt(mean(d²)) of exact point-to-surface distances of area-uniform samples, both "
         "directions. Chamfer: mean of the two directions' mean distances. Hausdorff: largest "
         "sampled distance. BMQI uses the ground-truth footprint."),
    ]
    if worst:
        parts += ["", "## Largest RMSE", "", "| id | area | RMSE (m) | Hausdorff (m) |",
                  "|---|---|---|---|"]
        parts += [f"| {r['id']} | {r['area']} | {r['rmse']:.3f} | {r['hausdorff']:.2f} |"
                  for r in worst]
    if plots:
        parts += ["", "## Figures", ""] + [f"![{Path(p).stem}]({p})" for p in plots]
    return "\n".join(parts) + "\n"


def _roof_section(ev: Evaluation) -> list[str]:
    lines = roof_markdown(ev.summary())
    if not lines:
        return []
    return ["## Roofs", "",
            ("Pitched: over 30 % of the roof area tilts more than 5° (ground truth and generated "
             "alike). Type accuracy where the ground truth carries a roof type (AdV roofType: "
             "flat, shed, gable, hip, other). Written: cw_roof_type of the generated buildings."),
            "", *lines, ""]


def json_report(ev: Evaluation) -> dict[str, Any]:
    """The machine-readable report: definition, summary per area, every building's row."""
    definition = {**DEFINITION, "bmqi_definition": bmqi.definition()}
    return jsonable({
        "cityweaver_evaluation": 1,
        "method": ev.method,
        "generated": ev.generated,
        "ground_truth": ev.ground_truth,
        "samples": ev.samples,
        "seed": ev.seed,
        "definition": definition,
        "summary": ev.summary(),
        "buildings": ev.rows,
    })


def write_text(path: str | Path, text: str) -> None:
    """Write a report atomically (temporary file beside the target, then rename)."""
    with atomic_output(path) as fh:
        fh.write(text)


def write_json(path: str | Path, ev: Evaluation) -> None:
    write_text(path, json.dumps(json_report(ev), indent=1, ensure_ascii=False) + "\n")
