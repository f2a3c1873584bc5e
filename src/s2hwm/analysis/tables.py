"""Table 1 as Markdown, LaTeX (the paper's layout) and CSV (one row per method x setting)."""

from __future__ import annotations

import csv
import io
import math

from s2hwm.analysis.stats import (
    SETTING_LABELS,
    Cell,
    format_cell,
    method_label,
    ordered_methods,
)

_ABLATIONS = ("s2hwm_fixed_k", "s2hwm_no_etm", "s2hwm_flat")


def _layout(table: dict[tuple[str, str], Cell]) -> tuple[list[str], list[str]]:
    methods = ordered_methods({m for m, _ in table})
    settings = list(dict.fromkeys(s for _, s in table))
    return methods, settings


def _best(table: dict[tuple[str, str], Cell], methods: list[str], setting: str) -> set[str]:
    means = {m: table[(m, setting)].mean for m in methods if table[(m, setting)].n}
    means = {m: v for m, v in means.items() if not math.isnan(v)}
    if not means or max(means.values()) <= 0:
        return set()
    top = max(means.values())
    return {m for m, v in means.items() if v == top}


def _notes(table: dict[tuple[str, str], Cell]) -> list[str]:
    notes = []
    for (method, setting), cell in table.items():
        for seed, why in sorted(cell.missing.items()):
            notes.append(f"{method_label(method)}, {setting}, seed {seed}: missing ({why})")
    return notes


def _caption(table: dict[tuple[str, str], Cell]) -> str:
    steps = {c.step for c in table.values()}
    episodes = sorted({e for c in table.values() for e in c.episodes.values()})
    step = ", ".join(str(s) for s in sorted(s for s in steps if s is not None)) or "none"
    eps = "/".join(str(e) for e in episodes) or "0"
    return (
        f"Deterministic success rate (%) at the matched checkpoint step {step}; mean ± sample "
        f"std (ddof=1) across seeds, each seed evaluated over {eps} episodes."
    )


def to_markdown(table: dict[tuple[str, str], Cell]) -> str:
    methods, settings = _layout(table)
    head = ["Method", *(SETTING_LABELS.get(s, s) for s in settings)]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---"] + [":---:"] * len(settings))]
    lines[-1] += "|"
    best = {s: _best(table, methods, s) for s in settings}
    for method in methods:
        cells = []
        for s in settings:
            text = format_cell(table[(method, s)])
            cells.append(f"**{text}**" if method in best[s] else text)
        lines.append("| " + " | ".join([method_label(method), *cells]) + " |")
    out = "\n".join(lines) + "\n\n" + _caption(table) + "\n"
    notes = _notes(table)
    if notes:
        out += "\nMissing:\n" + "".join(f"- {n}\n" for n in notes)
    return out


def _latex_label(method: str) -> str:
    return {"s2hwm": r"S$^2$-HWM"}.get(method, method_label(method).replace("_", r"\_"))


def to_latex(table: dict[tuple[str, str], Cell]) -> str:
    """The paper's Table 1 (booktabs, tabular*), ablations below a midrule."""
    methods, settings = _layout(table)
    best = {s: _best(table, methods, s) for s in settings}
    cols = "l" + "c" * len(settings)
    lines = [
        r"\begin{table*}[!t]",
        r"\centering",
        r"{\small",
        rf"\begin{{tabular*}}{{\textwidth}}{{@{{\extracolsep{{\fill}}}}{cols}}}",
        r"\toprule",
        "Method & " + " & ".join(SETTING_LABELS.get(s, s) for s in settings) + r" \\",
        r"\midrule",
    ]
    main = [m for m in methods if m not in _ABLATIONS]
    ablations = [m for m in methods if m in _ABLATIONS]
    for group in (main, ablations):
        if group is ablations and main and ablations:
            lines.append(r"\midrule")
        for method in group:
            cells = []
            for s in settings:
                text = format_cell(table[(method, s)], latex=True)
                if method in best[s] and text.startswith("$"):
                    end = text.index("$", 1)
                    text = rf"$\mathbf{{{text[1:end]}}}$" + text[end + 1 :]
                cells.append(text)
            lines.append(_latex_label(method) + " & " + " & ".join(cells) + r" \\")
    lines += [r"\bottomrule", r"\end{tabular*}", "}"]
    caption = _caption(table).replace("%", r"\%").replace("±", r"$\pm$")
    notes = _notes(table)
    if notes:
        caption += " Missing: " + "; ".join(notes).replace("_", r"\_") + "."
    lines += [rf"\caption{{{caption}}}", r"\label{tab:task_success}", r"\end{table*}"]
    return "\n".join(lines) + "\n"


def to_csv(table: dict[tuple[str, str], Cell]) -> str:
    """Long format: method, setting, step, n, expected, mean/std in %, per-seed rates, missing."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(
        ["method", "setting", "step", "n", "expected", "mean_pct", "std_pct", "seeds", "missing"]
    )
    methods, settings = _layout(table)
    for method in methods:
        for s in settings:
            cell = table[(method, s)]
            mean = "" if cell.n == 0 else f"{cell.mean * 100:.4f}"
            std = "" if cell.n < 2 else f"{cell.std * 100:.4f}"
            seeds = ";".join(f"{k}:{v * 100:.4f}" for k, v in sorted(cell.rates.items()))
            missing = ";".join(f"{k}:{v}" for k, v in sorted(cell.missing.items()))
            step = "" if cell.step is None else cell.step
            writer.writerow([method, s, step, cell.n, cell.expected, mean, std, seeds, missing])
    return buf.getvalue()
