"""`s2hwm report`: every table and figure of the paper's experiments from saved run directories.

Steps: find the runs, choose the matched checkpoint step, evaluate deterministically where the
eval JSON for that step is missing (and a checkpoint exists), then write Table 1, learning
curves, multi-event prediction, code-action statistics, event timelines and index.html.
Anything that cannot be computed for a run is written into the report as a note, never filled in.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from s2hwm.analysis import alignment, code_action, curves, event_prediction, tables, timeline
from s2hwm.analysis.episodes import ACTIONS, field
from s2hwm.analysis.html import CodeActionSection, ReportContent, write_index
from s2hwm.analysis.rundirs import (
    SETTINGS,
    Run,
    checkpoint_path,
    episode_files,
    episode_setting,
    eval_episode_count,
    find_runs,
    last_step,
    load_episodes,
    read_eval,
)
from s2hwm.analysis.stats import matched_step, method_label, success_table

# evaluator(run, setting, step, episodes): writes RUN_DIR/eval/<setting>_<step>.json (+ episodes).
Evaluator = Callable[[Run, str, int, int], None]


def default_evaluator(run: Run, setting: str, step: int, episodes: int) -> None:
    """Deterministic evaluation of one checkpoint, by the method's own evaluator."""
    import s2hwm.baselines  # noqa: F401  (registers the baselines' runners, e.g. PPO's)
    from s2hwm.training.eval_run import evaluate

    evaluate(
        run.path, setting=setting, episodes=episodes, checkpoint=checkpoint_path(run.path, step)
    )


def ensure_evaluated(
    runs: list[Run],
    step: int,
    settings: list[str],
    episodes: int,
    evaluator: Evaluator | None,
    log: Callable[[str], None],
) -> list[str]:
    """Run the evaluation where the eval JSON at `step` is missing or has too few episodes."""
    notes = []
    for run in runs:
        for setting in settings:
            result = read_eval(run.path, setting, step)
            if result is not None and eval_episode_count(result) >= episodes:
                continue
            if checkpoint_path(run.path, step) is None:
                if result is not None:
                    n = eval_episode_count(result)
                    notes.append(f"{run.name} {setting}: only {n} eval episodes and no checkpoint")
                continue
            if evaluator is None:
                notes.append(f"{run.name} {setting}: not evaluated at step {step} (--no-eval)")
                continue
            log(f"evaluating {run.name} {setting} at step {step} ({episodes} episodes)")
            try:
                evaluator(run, setting, step, episodes)
            except Exception as err:  # one failing run must not stop the report
                notes.append(f"{run.name} {setting}: evaluation failed: {err}")
    return notes


def _episodes_at(run: Run, step: int | None) -> list[tuple[str, list[dict[str, np.ndarray]]]]:
    if step is None:
        return []
    default = str(run.config.get("env", {}).get("setting", "single"))
    chosen: dict[str, Path] = {}
    for path in episode_files(run.path, step):
        setting = episode_setting(path, default)
        # `s2hwm eval`'s episodes_<setting>_<step>.npz wins over training's episodes_step_<step>.
        if setting not in chosen or setting in path.stem:
            chosen[setting] = path
    return [
        (s, load_episodes(p))
        for s, p in sorted(
            chosen.items(), key=lambda x: SETTINGS.index(x[0]) if x[0] in SETTINGS else 9
        )
    ]


def build_report(
    roots: list[str | Path] | str | Path,
    out_dir: str | Path,
    episodes: int = 50,
    step: int | None = None,
    settings: list[str] | None = None,
    evaluator: Evaluator | None = default_evaluator,
    max_timelines: int | None = 5,
    event_episodes: int = 5,
    log: Callable[[str], None] = print,
) -> ReportContent:
    """Write the report into `out_dir`; returns what was written (also shown in index.html)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    settings = list(settings or SETTINGS)
    runs = find_runs(roots)
    if not runs:
        raise FileNotFoundError(f"no run directories (with config.yaml) under {roots}")
    step = matched_step(runs, step, settings)
    notes = [] if step is not None else ["no run has a checkpoint or eval result yet"]
    if step is not None:
        notes += ensure_evaluated(runs, step, settings, episodes, evaluator, log)

    table = success_table(runs, step, settings)
    table_files = []
    for ext, render in (
        ("md", tables.to_markdown),
        ("tex", tables.to_latex),
        ("csv", tables.to_csv),
    ):
        path = out_dir / f"table1.{ext}"
        path.write_text(render(table))
        table_files.append(path)
    roots_text = " ".join(map(str, roots)) if isinstance(roots, list | tuple) else str(roots)
    content = ReportContent(roots_text, step, episodes, table, table_files, notes)
    content.runs = [
        (r.name, r.method, r.seed, f"last step {last_step(r.path)} of {r.steps}") for r in runs
    ]
    content.curves = curves.plot_all_curves(runs, out_dir)

    records = {r.name: _episodes_at(r, step) for r in runs}
    _timelines(content, runs, records, out_dir / "timelines", max_timelines)
    _code_action(content, runs, records, out_dir)
    _event_alignment(content, runs, records, out_dir)
    _event_prediction(content, runs, out_dir, evaluator is not None, event_episodes)
    write_index(content, out_dir)
    log(f"report written to {out_dir / 'index.html'}")
    return content


def _is_peg(run: Run) -> bool:
    name = str(run.config.get("env", {}).get("name", ""))
    return name == "peg_transfer" or "PegTransfer" in name


def _timelines(content, runs, records, folder: Path, max_timelines: int | None) -> None:
    """Up to `max_timelines` episodes per run and setting (None: every evaluated episode)."""
    for run in runs:
        for setting, eps in records[run.name]:
            chosen = eps if max_timelines is None else eps[:max_timelines]
            for i, ep in enumerate(chosen):
                reward = field(ep, "reward")
                ret = f", return {float(np.sum(reward)):g}" if reward is not None else ""
                title = (
                    f"{method_label(run.method)}, seed {run.seed}, {setting}, "
                    f"step {content.step}, episode {i}{ret}"
                )
                path = folder / f"{run.name}_{setting}_ep{i:03d}.png"
                names = ACTIONS if _is_peg(run) else None
                timeline.plot_timeline(ep, path, title, action_names=names)
                content.timelines.append((f"{run.name} {setting} ep {i}", path))
    if max_timelines == 0:
        content.timeline_message = "Event timelines not drawn (--timelines 0)."
    elif not content.timelines:
        content.timeline_message = (
            f"No episode records (eval/*episodes*{content.step}*.npz) at the matched step."
        )


def _code_action(content, runs, records, out_dir: Path) -> None:
    """One table per hierarchical method, from its lowest seed with codes (paper: seed 0)."""
    done = set()
    for run in sorted(runs, key=lambda r: (r.method, r.seed)):
        if run.method in done:
            continue
        eps = [ep for setting, batch in records[run.name] if setting == "single" for ep in batch]
        eps = eps or [ep for _, batch in records[run.name] for ep in batch]
        num_actions = len(ACTIONS) if _is_peg(run) else None
        result = code_action.code_action_table(eps, num_actions)
        if result is None:
            continue
        done.add(run.method)
        title = f"{method_label(run.method)} seed {run.seed}, step {content.step}"
        md = out_dir / f"code_action_{run.method}_s{run.seed}.md"
        md.write_text(code_action.to_markdown(result, title))
        png = code_action.plot_heatmap(result, md.with_suffix(".png"), f"Worker actions: {title}")
        rows = [
            (
                p,
                "{" + ",".join(f"{c:02d}" for c in result.groups[p]) + "}",
                int(result.counts[i].sum()),
                list(result.ratios[i]),
            )
            for i, p in enumerate(result.phases)
        ]
        names = code_action.action_names(result.ratios.shape[1])
        content.code_action.append(CodeActionSection(title, md, png, rows, names))
    if not done:
        content.code_action_message = (
            "No run has episode records with manager codes, phases and discrete actions at the "
            "matched step (needs a hierarchical method evaluated with episode records)."
        )


def _event_alignment(content, runs, records, out_dir: Path) -> None:
    """Manager boundaries (and gate events) vs post-hoc phase changes, per run and setting."""
    rows = []
    for run in sorted(runs, key=lambda r: (r.method, r.seed)):
        for setting, eps in records[run.name]:
            masks = [m for m in map(alignment.episode_masks, eps) if m is not None]
            if not masks:
                continue
            manager = alignment.boundary_alignment([(p, b) for p, b, _ in masks])
            gates = [(p, g) for p, _, g in masks if g is not None]
            gate = alignment.boundary_alignment(gates) if len(gates) == len(masks) else None
            rows.append(
                alignment.AlignmentRow(run.method, run.seed, setting, len(masks), manager, gate)
            )
    if not rows:
        content.alignment_message = (
            "No episode records with phases and manager boundaries at the matched step "
            "(needs a hierarchical method evaluated with episode records)."
        )
        return
    path = out_dir / "event_alignment.md"
    path.write_text(alignment.to_markdown(rows, title=f"Event alignment, step {content.step}"))
    content.alignment = rows
    content.alignment_file = path


def _event_prediction(content, runs, out_dir: Path, compute: bool, episodes: int) -> None:
    """Pool ETM/RSSM errors of every ETM run at the matched step: from saved arrays, else
    (when evaluation is allowed and a checkpoint exists) computed from the checkpoint."""
    etm_runs = [r for r in runs if r.config.get("etm", {}).get("enabled")]
    if not etm_runs:
        content.event_prediction_message = "No run has an ETM (etm.enabled): figure skipped."
        return
    # The paper's figure is S²-HWM's (seeds pooled); without it, the first ETM method's.
    methods = {r.method for r in etm_runs}
    method = "s2hwm" if "s2hwm" in methods else sorted(methods)[0]
    etm_runs = [r for r in etm_runs if r.method == method]
    etm, rssm, missing = [], [], []
    for run in etm_runs:
        step = content.step
        cached = run.path / "eval" / f"event_prediction_{step}.npz"
        files = [cached] if cached.exists() else episode_files(run.path, step)
        try:
            e, r = event_prediction.errors_from_archives(files)
        except event_prediction.NotAvailable as err:
            ckpt = checkpoint_path(run.path, step) if step is not None else None
            if not compute or ckpt is None:
                why = "evaluation disabled" if not compute else f"no checkpoint at step {step}"
                missing.append(f"{run.name}: {err}; not computed ({why})")
                continue
            try:
                e, r = event_prediction.errors_from_checkpoint(run.path, ckpt, episodes)
            except Exception as err:  # WIP agents: report, never invent numbers
                missing.append(f"{run.name}: computing from {ckpt.name} failed: {err}")
                continue
        etm.append(e)
        rssm.append(r)
    if etm:
        content.event_prediction = event_prediction.plot_event_prediction(
            event_prediction.stack_rows(etm),
            event_prediction.stack_rows(rssm),
            out_dir / "event_prediction.png",
            f"{method_label(method)}, {len(etm)} seed(s), step {content.step}",
        )
    if missing:
        content.event_prediction_message = "Not available for: " + "; ".join(missing)
