"""Code-action analysis (paper Table code_action_stage): manager codes grouped post hoc by the
phase in which each is most active, and worker action occurrence ratios per group.

Each code goes to the phase holding most of its active steps (ties: the earlier phase in task
order). A group's row counts the primitive actions over all steps whose active code is in the
group, so entries of a row sum to 1.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from s2hwm.analysis.episodes import ACTIONS, field, phase_labels, phase_order  # noqa: E402


@dataclass
class CodeActionTable:
    phases: list[str]  # row order
    groups: dict[str, list[int]]  # phase -> codes assigned to it
    ratios: np.ndarray  # [phases, actions], rows sum to 1 (0 for an empty group)
    counts: np.ndarray  # [phases, actions] step counts
    steps: int  # steps analysed


def code_action_table(
    episodes: list[dict[str, np.ndarray]], num_actions: int | None = len(ACTIONS)
) -> CodeActionTable | None:
    """None when the episodes lack codes, phases or discrete actions. `num_actions`: size of
    the discrete action space (None: the largest action seen + 1)."""
    codes, phases, actions = [], [], []
    for ep in episodes:
        c, a, p = field(ep, "code"), field(ep, "action"), phase_labels(ep)
        if c is None or a is None or p is None or a.reshape(len(a), -1).shape[1] != 1:
            continue
        n = min(len(c), len(a), len(p))
        codes.append(c.reshape(-1)[:n].astype(int))
        actions.append(a.reshape(-1)[:n].astype(int))
        phases += p[:n]
    if not codes:
        return None
    codes, actions = np.concatenate(codes), np.concatenate(actions)
    if num_actions is None:
        num_actions = int(actions.max()) + 1
    order = phase_order(phases)
    phase_ids = np.array([order.index(p) for p in phases])
    groups: dict[str, list[int]] = {p: [] for p in order}
    code_phase = {}
    for code in np.unique(codes):
        per_phase = np.bincount(phase_ids[codes == code], minlength=len(order))
        code_phase[int(code)] = int(np.argmax(per_phase))  # argmax: earliest phase on ties
        groups[order[code_phase[int(code)]]].append(int(code))
    counts = np.zeros((len(order), num_actions), dtype=np.int64)
    rows = np.array([code_phase[int(c)] for c in codes])
    np.add.at(counts, (rows, np.clip(actions, 0, num_actions - 1)), 1)
    totals = counts.sum(axis=1, keepdims=True)
    ratios = np.divide(counts, totals, out=np.zeros(counts.shape), where=totals > 0)
    return CodeActionTable(order, groups, ratios, counts, int(len(codes)))


def action_names(num_actions: int) -> tuple[str, ...]:
    """PegTransfer's names for the 9-way interface, numbers for other discrete tasks."""
    if num_actions == len(ACTIONS):
        return ACTIONS
    return tuple(f"a{i}" for i in range(num_actions))


def to_markdown(table: CodeActionTable, title: str = "") -> str:
    names = action_names(table.ratios.shape[1])
    lines = []
    if title:
        lines += [f"**{title}**", ""]
    lines.append("| Post-hoc phase | codes | steps | " + " | ".join(names) + " |")
    lines.append("|---|---|---:|" + "---:|" * len(names))
    for i, phase in enumerate(table.phases):
        top = np.argsort(-table.ratios[i])[:2] if table.counts[i].sum() else []
        cells = []
        for j in range(len(names)):
            text = f"{table.ratios[i, j] * 100:.0f}%"
            cells.append(f"**{text}**" if j in top and table.ratios[i, j] > 0 else text)
        codes = "{" + ",".join(f"{c:02d}" for c in table.groups[phase]) + "}"
        lines.append(f"| {phase} | {codes} | {table.counts[i].sum()} | " + " | ".join(cells) + " |")
    lines += [
        "",
        f"Worker action occurrence ratios over {table.steps} steps; each manager code is assigned "
        "to the phase where it is most active; bold: the two most frequent actions of a row.",
    ]
    return "\n".join(lines) + "\n"


def _codes(n: int) -> str:
    return f"{n} code" if n == 1 else f"{n} codes"


def plot_heatmap(table: CodeActionTable, path: str | Path, title: str = "") -> Path:
    """Phases x actions heatmap of occurrence ratios (%), annotated."""
    names = action_names(table.ratios.shape[1])
    fig, ax = plt.subplots(figsize=(8.5, max(3.0, 1.2 + 0.55 * len(table.phases))))
    im = ax.imshow(table.ratios * 100, cmap="viridis", vmin=0, vmax=100, aspect="auto")
    for i in range(len(table.phases)):
        for j in range(len(names)):
            value = table.ratios[i, j] * 100
            color = "black" if value > 60 else "white"
            ax.text(j, i, f"{value:.0f}", ha="center", va="center", fontsize=8, color=color)
    labels = [f"{p} ({_codes(len(table.groups[p]))})" for p in table.phases]
    ax.set_yticks(range(len(labels)), labels, fontsize=8)
    ax.set_xticks(range(len(names)), names)
    ax.set_xlabel("worker action")
    ax.set_ylabel("code group (post-hoc phase)")
    cbar = fig.colorbar(im, ax=ax, pad=0.02)
    cbar.set_label("occurrence ratio (%)")
    ax.set_title(title or "Worker action occurrence ratio per manager-code group", fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
