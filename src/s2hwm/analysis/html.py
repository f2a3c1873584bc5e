"""index.html: one page showing every table and figure of a report, with links to the files."""

from __future__ import annotations

import html
import os
from dataclasses import dataclass, field
from pathlib import Path

from s2hwm.analysis.stats import SETTING_LABELS, Cell, format_cell, method_label, ordered_methods
from s2hwm.analysis.tables import _best


@dataclass
class CodeActionSection:
    title: str
    markdown: Path
    heatmap: Path
    rows: list[tuple[str, str, int, list[float]]]  # phase, code set, steps, ratios [actions]
    actions: tuple[str, ...]


@dataclass
class ReportContent:
    runs_root: str
    step: int | None
    episodes: int
    table: dict[tuple[str, str], Cell]
    table_files: list[Path]
    notes: list[str] = field(default_factory=list)  # evaluation problems, skipped analyses
    curves: dict[str, list[Path]] = field(default_factory=dict)
    event_prediction: Path | None = None
    event_prediction_message: str = ""
    code_action: list[CodeActionSection] = field(default_factory=list)
    code_action_message: str = ""
    alignment: list = field(default_factory=list)  # analysis.alignment.AlignmentRow
    alignment_file: Path | None = None
    alignment_message: str = ""
    timelines: list[tuple[str, Path]] = field(default_factory=list)
    timeline_message: str = ""
    runs: list[tuple[str, str, int, str]] = field(default_factory=list)  # name, method, seed, info


_CURVE_TITLES = {
    "main": "Baselines vs S²-HWM",
    "ablations": "S²-HWM ablations",
    "other": "Other methods",
}
_CSS = """
body { font-family: sans-serif; max-width: 1200px; margin: 2em auto; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0 1em; }
th, td { border: 1px solid #bbb; padding: 4px 10px; text-align: center; }
td:first-child, th:first-child { text-align: left; }
td.missing { color: #b00; }
.note { color: #b00; }
img { max-width: 100%; border: 1px solid #ddd; margin: 4px 0; }
.thumbs img { width: 380px; }
figure { display: inline-block; margin: 6px; }
figcaption { font-size: 0.85em; }
"""


def _rel(path: Path, out_dir: Path) -> str:
    return html.escape(os.path.relpath(path, out_dir))


def _links(paths: list[Path], out_dir: Path) -> str:
    return " | ".join(f'<a href="{_rel(p, out_dir)}">{html.escape(p.name)}</a>' for p in paths)


def _table_html(table: dict[tuple[str, str], Cell]) -> str:
    methods = ordered_methods({m for m, _ in table})
    settings = list(dict.fromkeys(s for _, s in table))
    best = {s: _best(table, methods, s) for s in settings}
    head = "".join(f"<th>{html.escape(SETTING_LABELS.get(s, s))}</th>" for s in settings)
    rows = [f"<tr><th>Method</th>{head}</tr>"]
    for m in methods:
        cells = []
        for s in settings:
            cell = table[(m, s)]
            text = html.escape(format_cell(cell))
            if cell.missing:
                why = "; ".join(f"seed {k}: {v}" for k, v in sorted(cell.missing.items()))
                cls = ' class="missing"'
                text += f'<br><small title="{html.escape(why)}">missing: {html.escape(why)}</small>'
            else:
                cls = ""
            if m in best[s]:
                text = f"<b>{text}</b>"
            cells.append(f"<td{cls}>{text}</td>")
        rows.append(f"<tr><td>{html.escape(method_label(m))}</td>{''.join(cells)}</tr>")
    return "<table>" + "".join(rows) + "</table>"


def write_index(content: ReportContent, out_dir: str | Path) -> Path:
    out_dir = Path(out_dir)
    esc = html.escape
    step = "none" if content.step is None else str(content.step)
    parts = [
        "<!DOCTYPE html><html><head><meta charset='utf-8'><title>s2hwm report</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>S²-HWM experiment report</h1>",
        f"<p>Runs: <code>{esc(content.runs_root)}</code>. Matched checkpoint step: <b>{step}</b>; "
        f"deterministic evaluation, {content.episodes} episodes per seed requested.</p>",
        "<h2>Table 1: success rate (%)</h2>",
        "<p>Mean ± sample standard deviation (ddof=1) across seeds; "
        "'(n=k of m)' marks cells with missing seeds.</p>",
        _table_html(content.table),
        f"<p>Files: {_links(content.table_files, out_dir)}</p>",
    ]
    if content.notes:
        parts.append("<h3>Notes</h3><ul>")
        parts += [f"<li class='note'>{esc(n)}</li>" for n in content.notes]
        parts.append("</ul>")
    parts.append("<h2>Learning curves</h2>")
    parts.append(
        "<p>Training episodes binned by env steps; line = mean over seeds, band = sample std, "
        "grey = prefill (random/oracle steps of the world-model methods).</p>"
    )
    if not content.curves:
        parts.append("<p class='note'>No metrics to plot.</p>")
    for name, paths in content.curves.items():
        png = [p for p in paths if p.suffix == ".png"]
        if png:
            head = esc(_CURVE_TITLES.get(name, name))
            parts.append(f"<h3>{head}</h3><img src='{_rel(png[0], out_dir)}' alt='{head}'>")
            parts.append(f"<p>{_links(paths, out_dir)}</p>")
    parts.append("<h2>Multi-event prediction error</h2>")
    if content.event_prediction is not None:
        pdf = content.event_prediction.with_suffix(".pdf")
        parts.append(
            f"<img src='{_rel(content.event_prediction, out_dir)}' alt='event prediction'>"
        )
        parts.append(f"<p>{_links([content.event_prediction, pdf], out_dir)}</p>")
    if content.event_prediction_message:
        parts.append(f"<p class='note'>{esc(content.event_prediction_message)}</p>")
    parts.append("<h2>Code-action analysis</h2>")
    if content.code_action_message:
        parts.append(f"<p class='note'>{esc(content.code_action_message)}</p>")
    for sec in content.code_action:
        head = "".join(f"<th>{esc(a)}</th>" for a in sec.actions)
        rows = [f"<tr><th>Post-hoc phase</th><th>codes</th><th>steps</th>{head}</tr>"]
        for phase, codes, steps, ratios in sec.rows:
            vals = "".join(f"<td>{r * 100:.0f}%</td>" for r in ratios)
            rows.append(
                f"<tr><td>{esc(phase)}</td><td>{esc(codes)}</td><td>{steps}</td>{vals}</tr>"
            )
        parts.append(f"<h3>{esc(sec.title)}</h3><table>{''.join(rows)}</table>")
        parts.append(f"<img src='{_rel(sec.heatmap, out_dir)}' alt='code-action heatmap'>")
        parts.append(f"<p>{_links([sec.markdown, sec.heatmap], out_dir)}</p>")
    parts.append("<h2>Event alignment</h2>")
    if content.alignment_message:
        parts.append(f"<p class='note'>{esc(content.alignment_message)}</p>")
    if content.alignment:
        parts.append(
            "<p>Fraction of post-hoc phase changes (steps &ge; 1) with an accepted manager "
            "boundary (or a step with an open gate) within &plusmn;2 steps, next to the same "
            "number of boundaries placed at random in each episode.</p>"
        )
        rows = [
            "<tr><th>method</th><th>seed</th><th>setting</th><th>episodes</th>"
            "<th>phase changes</th><th>manager hit</th><th>chance</th>"
            "<th>gate-event hit</th><th>chance</th></tr>"
        ]
        for r in content.alignment:
            g = r.gate
            gate = f"<td>{g.hit:.2f}</td><td>{g.chance:.2f}</td>" if g else "<td>-</td><td>-</td>"
            rows.append(
                f"<tr><td>{esc(method_label(r.method))}</td><td>{r.seed}</td>"
                f"<td>{esc(r.setting)}</td><td>{r.episodes}</td><td>{r.manager.changes}</td>"
                f"<td>{r.manager.hit:.2f}</td><td>{r.manager.chance:.2f}</td>{gate}</tr>"
            )
        parts.append(f"<table>{''.join(rows)}</table>")
        if content.alignment_file is not None:
            parts.append(f"<p>{_links([content.alignment_file], out_dir)}</p>")
    parts.append("<h2>Event timelines</h2>")
    if content.timeline_message:
        parts.append(f"<p class='note'>{esc(content.timeline_message)}</p>")
    if content.timelines:
        parts.append("<div class='thumbs'>")
        for label, path in content.timelines:
            src = _rel(path, out_dir)
            parts.append(
                f"<figure><a href='{src}'><img src='{src}' alt='{esc(label)}'></a>"
                f"<figcaption>{esc(label)}</figcaption></figure>"
            )
        parts.append("</div>")
    parts.append(
        "<h2>Runs</h2><table><tr><th>run</th><th>method</th><th>seed</th><th>status</th></tr>"
    )
    for name, method, seed, info in content.runs:
        parts.append(
            f"<tr><td>{esc(name)}</td><td>{esc(method)}</td><td>{seed}</td>"
            f"<td>{esc(info)}</td></tr>"
        )
    parts.append("</table></body></html>")
    path = out_dir / "index.html"
    path.write_text("\n".join(parts))
    return path
