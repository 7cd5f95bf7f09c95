"""The morning report: ``OUT/report.md`` and ``OUT/report.html`` from the manifest's rows.

Per subject, its calibration (on which take, marker RMSE before and after, made now or saved
before); per take, the frames solved, the landmark residual's median and 95th percentile, the
labeling confidence, how it was calibrated, wall time, its preview and its per-frame residual plot.
The takes that need a person's eye come first, each with its reasons.
"""

from __future__ import annotations

import html
import time
from pathlib import Path

from .manifest import STATUS_DONE, write_json_atomic
from .plot import GRID_MM
from .worker import REVIEW_P95_MM

# A take needs a look when any of these holds (what a supervisor checks first in the morning):
REVIEW_SOLVED_FRACTION = 0.98  # fewer than 98 % of its frames solved
REVIEW_LABEL_CONFIDENCE = 0.7  # the median labeling confidence of its assigned markers below this
REVIEW_HELD_FRACTION = 0.9  # tracking held fewer than 90 % of its frames (the rest re-acquired or lost)


def review_reasons(row: dict) -> list[str]:
    if row.get("status") != STATUS_DONE:
        return [f"failed: {row.get('error')}"]
    s = row.get("summary", {})
    reasons = []
    total, solved = s.get("frames_total") or 0, s.get("frames_solved") or 0
    if total and solved < REVIEW_SOLVED_FRACTION * total:
        reasons.append(f"{total - solved} of {total} frames not solved")
    if (s.get("residual_p95_mm") or 0.0) > REVIEW_P95_MM:
        reasons.append(f"residual p95 {s['residual_p95_mm']:.1f} mm > {REVIEW_P95_MM:g} mm")
    confidence = s.get("label_confidence_median")
    if confidence is not None and confidence < REVIEW_LABEL_CONFIDENCE:
        reasons.append(f"labeling confidence {confidence:.2f} < {REVIEW_LABEL_CONFIDENCE:g}")
    held = s.get("frames_held_by_tracking")
    if held is not None and total and held < REVIEW_HELD_FRACTION * total:
        reasons.append(f"tracking held {held} of {total} frames")
    if row.get("calibration", {}).get("failed"):
        reasons.append("calibration failed on this take (the layout as given)")
    if row.get("blend_error"):
        reasons.append(f".blend not written: {row['blend_error']}")
    return reasons


def _order(rows: list[dict]) -> list[tuple[dict, list[str]]]:
    keyed = [(row, review_reasons(row)) for row in rows]
    return sorted(keyed, key=lambda item: (item[0].get("status") == STATUS_DONE, not item[1],
                                           -(item[0].get("summary", {}).get("residual_p95_mm") or 0.0),
                                           item[0]["take"]))


def _number(value, digits=1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def _cells(row: dict) -> dict:
    s = row.get("summary", {})
    return {"take": row["take"], "status": row.get("status", "?"),
            "frames": f"{s.get('frames_solved', '–')}/{s.get('frames_total', '–')}",
            "median": _number(s.get("residual_median_mm")), "p95": _number(s.get("residual_p95_mm")),
            "confidence": _number(s.get("label_confidence_median"), 2),
            "calibration": row.get("calibration", {}).get("how", ""),
            "wall": _number(row.get("timings", {}).get("wall_s")), "attempts": str(row.get("attempt", 1))}


COLUMNS = [("take", "take"), ("status", "status"), ("frames", "frames solved"), ("median", "residual median mm"),
           ("p95", "residual p95 mm"), ("confidence", "labeling confidence"), ("calibration", "calibration"),
           ("wall", "wall s"), ("attempts", "attempts")]


def _calibration_text(subject, store) -> str:
    data = store.load(subject.name) if store.path(subject.name).is_file() else None
    if data is None:
        return "no subject calibration (the layout as given, or each take on itself)"
    summary = data.get("summary", {})
    return (f"calibrated on {data['source']['take']} ({data['created']}): marker RMSE "
            f"{_number(summary.get('rmse_before_mm'))} -> {_number(summary.get('rmse_after_mm'))} mm on "
            f"{summary.get('frames', '?')} frames; file {Path(data['loaded_from']).name}")


def write_reports(out: Path, rows: list[dict], subjects, store, notes: list[str], totals: dict) -> dict:
    out = Path(out)
    by_subject = {s.name: [r for r in rows if r.get("subject") == s.name] for s in subjects}
    look = [(row, reasons) for row, reasons in _order(rows) if reasons]
    stamp = time.strftime("%Y-%m-%d %H:%M")
    headline = (f"{len(rows)} takes of {len(subjects)} subjects: {sum(r.get('status') == STATUS_DONE for r in rows)} "
                f"solved, {sum(r.get('status') != STATUS_DONE for r in rows)} failed; this run solved "
                f"{totals.get('solved', 0)}, skipped {totals.get('skipped', 0)} (done before), retried "
                f"{totals.get('retried', 0)}, in {totals.get('wall_s', 0.0):.1f} s")

    md = [f"# NoiseTail batch report ({stamp})", "", headline, ""]
    md += [f"- note: {n}" for n in notes] + ([""] if notes else [])
    md += ["## Needs a look", ""]
    md += [f"- **{row['take']}**: " + "; ".join(reasons) for row, reasons in look] or ["nothing flagged"]
    for subject in subjects:
        md += ["", f"## {subject.name}", "", f"Subject from: {subject.takes[0].subject_source}. "
               f"{_calibration_text(subject, store)}", ""]
        md.append("| " + " | ".join(title for _, title in COLUMNS) + " | preview | residuals |")
        md.append("|" + "---|" * (len(COLUMNS) + 2))
        for row, reasons in _order(by_subject[subject.name]):
            cells = _cells(row)
            outputs = row.get("outputs", {})
            images = [f"![]({outputs[k]})" if k in outputs else "" for k in ("preview", "residuals_plot")]
            md.append("| " + " | ".join(cells[k].replace("|", "/") for k, _ in COLUMNS) + " | " + " | ".join(images) + " |")
    md_path = out / "report.md"
    with_text = "\n".join(md) + "\n"

    def cell(text):
        return f"<td>{html.escape(str(text))}</td>"

    page = [f"<!doctype html><meta charset='utf-8'><title>NoiseTail batch {stamp}</title>",
            "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
            "td,th{border:1px solid #ccc;padding:4px;vertical-align:top}tr.look{background:#fff0f0}"
            "img{max-width:480px}</style>",
            f"<h1>NoiseTail batch report ({stamp})</h1><p>{html.escape(headline)}</p>"]
    if totals.get("dashboard"):
        page.append(f"<p>Dask dashboard while it ran: {html.escape(totals['dashboard'])}</p>")
    page += [f"<p>note: {html.escape(n)}</p>" for n in notes]
    page.append("<h2>Needs a look</h2><ul>" + ("".join(
        f"<li><b>{html.escape(row['take'])}</b>: {html.escape('; '.join(reasons))}</li>" for row, reasons in look)
        or "<li>nothing flagged</li>") + "</ul>")
    for subject in subjects:
        page.append(f"<h2>{html.escape(subject.name)}</h2><p>Subject from: {html.escape(subject.takes[0].subject_source)}. "
                    f"{html.escape(_calibration_text(subject, store))}</p><table><tr>"
                    + "".join(f"<th>{html.escape(title)}</th>" for _, title in COLUMNS) + "<th>preview</th>"
                    "<th>per-frame residual (RMS over landmarks)</th></tr>")
        for row, reasons in _order(by_subject[subject.name]):
            cells = _cells(row)
            outputs = row.get("outputs", {})
            preview = f"<img src='{html.escape(outputs['preview'])}'>" if "preview" in outputs else ""
            plot = ""
            if "residuals_plot" in outputs:
                plot = (f"<img src='{html.escape(outputs['residuals_plot'])}'><br><small>0 to "
                        f"{_number(row.get('plot_top_mm'))} mm; grid {GRID_MM:g} mm; red line {REVIEW_P95_MM:g} mm</small>")
            error = f"<br><small>{html.escape('; '.join(reasons))}</small>" if reasons else ""
            page.append(f"<tr class='{'look' if reasons else ''}'>"
                        + "".join(cell(cells[k]) for k, _ in COLUMNS[:1]).replace("</td>", f"{error}</td>", 1)
                        + "".join(cell(cells[k]) for k, _ in COLUMNS[1:]) + f"<td>{preview}</td><td>{plot}</td></tr>")
        page.append("</table>")
    html_path = out / "report.html"
    from .manifest import atomic_path

    for path, text in ((md_path, with_text), (html_path, "\n".join(page) + "\n")):
        with atomic_path(path) as temporary:
            temporary.write_text(text, encoding="utf-8")
    summary_path = out / "report.json"
    write_json_atomic(summary_path, {"totals": totals, "notes": notes,
                                     "takes": [{**row, "review": reasons} for row, reasons in _order(rows)]})
    return {"markdown": str(md_path), "html": str(html_path), "json": str(summary_path)}
