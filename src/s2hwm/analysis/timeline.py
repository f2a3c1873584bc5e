"""Event timeline of one evaluated episode: phases, gates, accepted boundaries, codes, actions.

docs/design.md §8: "per episode, gates, accepted boundaries, manager codes and phase labels". Rows
share the time axis; accepted manager updates are dashed vertical lines through every row.
Rows whose data the episode lacks (e.g. no gates for a flat agent) are left out.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from s2hwm.analysis.episodes import (  # noqa: E402
    ACTIONS,
    boundaries,
    field,
    phase_labels,
    phase_order,
)


def plot_timeline(
    episode: dict[str, np.ndarray],
    path: str | Path,
    title: str = "",
    action_names: tuple[str, ...] | None = ACTIONS,
) -> Path:
    """Write one PNG timeline for `episode` (per-step arrays) to `path`. `action_names`: labels
    of the discrete actions (PegTransfer's 9 by default; None: numbered)."""
    phases = phase_labels(episode)
    gate = field(episode, "gate")
    code = field(episode, "code")
    action = field(episode, "action")
    reward = field(episode, "reward")
    bounds = boundaries(episode)
    lengths = [len(x) for x in (phases, gate, code, action, reward) if x is not None]
    steps = max(lengths, default=0)

    rows = []
    if phases is not None:
        rows.append(("phase", 0.6))
    if gate is not None:
        rows.append(("gate", 2.0))
    if code is not None:
        rows.append(("code", 1.4))
    if action is not None:
        rows.append(("action", 1.8))
    if not rows:
        rows.append(("empty", 1.0))
    fig, axes = plt.subplots(
        len(rows),
        1,
        figsize=(11, 1.0 + sum(h for _, h in rows)),
        sharex=True,
        gridspec_kw={"height_ratios": [h for _, h in rows]},
        squeeze=False,
    )
    axes = axes[:, 0]
    for ax, (kind, _) in zip(axes, rows):
        if kind == "phase":
            order = phase_order(phases)
            cmap = plt.get_cmap("Set2")
            ids = np.array([order.index(p) for p in phases])
            ax.imshow(
                ids[None],
                aspect="auto",
                cmap=cmap,
                vmin=-0.5,
                vmax=cmap.N - 0.5,
                interpolation="nearest",
                extent=(-0.5, len(ids) - 0.5, 0, 1),
            )
            ax.set_yticks([])
            ax.set_ylabel("phase", rotation=0, ha="right", va="center")
            handles = [Patch(color=cmap(i), label=p) for i, p in enumerate(order)]
            ax.legend(
                handles=handles,
                ncol=min(len(order), 5),
                fontsize=8,
                loc="lower left",
                bbox_to_anchor=(0, 1.02),
                frameon=False,
            )
        elif kind == "gate":
            g = gate.reshape(len(gate), -1).astype(float)
            im = ax.imshow(
                g.T,
                aspect="auto",
                cmap="Greys",
                vmin=0,
                vmax=max(1.0, float(g.max())),
                interpolation="nearest",
                origin="lower",
                extent=(-0.5, len(g) - 0.5, -0.5, g.shape[1] - 0.5),
            )
            ax.set_ylabel("gate g_t\n(context dim)")
            cbar = fig.colorbar(im, ax=ax, pad=0.01, fraction=0.02)
            cbar.set_label("gate", fontsize=8)
        elif kind == "code":
            c = code.reshape(-1)
            ax.step(np.arange(len(c)), c, where="mid", color="tab:purple", lw=1.5)
            # Label the code where it changes (at t = 0 and where an update picked a new
            # one): a label at every accepted update overprints into a smear when they are
            # dense.
            changes = [t for t in range(len(c)) if t == 0 or c[t] != c[t - 1]]
            for b in changes:
                ax.annotate(
                    f"{int(c[b]):02d}",
                    (b, c[b]),
                    xytext=(2, 3),
                    fontsize=7,
                    textcoords="offset points",
                    color="tab:purple",
                )
            ax.set_ylabel("manager\ncode")
            ax.margins(y=0.25)
        elif kind == "action":
            a = action.reshape(len(action), -1)
            if a.shape[1] == 1:
                ax.scatter(np.arange(len(a)), a[:, 0], s=6, color="tab:blue", label="action")
                names = action_names or tuple(str(i) for i in range(int(a.max()) + 1))
                ax.set_yticks(range(len(names)), names, fontsize=7)
                ax.set_ylim(-0.7, len(names) - 0.3)
            else:
                for j in range(a.shape[1]):
                    ax.plot(a[:, j], lw=0.8, label=f"a[{j}]")
            if reward is not None and np.any(reward > 0):
                hits = np.flatnonzero(reward.reshape(-1) > 0)
                for h in hits:
                    ax.axvline(h, color="tab:green", lw=2, alpha=0.6)
                ax.plot([], [], color="tab:green", lw=2, label="reward > 0")
            ax.set_ylabel("worker\naction" if code is not None else "action")
            ax.legend(fontsize=7, loc="upper right")
        else:
            ax.text(
                0.5,
                0.5,
                "no per-step data in this episode record",
                ha="center",
                transform=ax.transAxes,
            )
        if bounds is not None and kind != "empty":
            for b in bounds:
                ax.axvline(b - 0.5, color="tab:red", ls="--", lw=0.8, alpha=0.8)
    if bounds is not None:
        axes[-1].plot([], [], color="tab:red", ls="--", lw=0.8, label="accepted boundary")
        axes[-1].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time step t (env steps)")
    axes[-1].set_xlim(-0.5, max(steps, 1) - 0.5)
    fig.suptitle(title or "Event timeline", fontsize=11)
    info = f"{steps} steps" + (
        "" if bounds is None else f", {len(bounds)} accepted manager updates"
    )
    axes[0].set_title(
        info,
        fontsize=9,
        loc="right",
        pad=14 if phases is not None else 4,
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
