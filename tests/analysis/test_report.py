"""`build_report` writes every table and figure; missing evals are run; gaps are noted."""

from __future__ import annotations

import json
import math
import re
from html.parser import HTMLParser

import numpy as np
import pytest

from s2hwm.analysis.code_action import code_action_table
from s2hwm.analysis.event_prediction import NotAvailable, errors_from_archives, normalise, summarise
from s2hwm.analysis.report import build_report
from s2hwm.analysis.rundirs import eval_path, load_episodes

SETTINGS = ("single", "repeat", "perturb")


class _TagBalance(HTMLParser):
    """Fails on a closing tag that does not match the innermost open element."""

    VOID = {"img", "meta", "br", "link", "hr", "input"}

    def __init__(self):
        super().__init__()
        self.stack: list[str] = []

    def handle_starttag(self, tag, attrs):
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        assert self.stack and self.stack[-1] == tag, (tag, self.stack[-3:])
        self.stack.pop()


def _make_runs(root, fake_run, etm_errors=True):
    for method, base in (("ppo", 0), ("gas_dreamerv3", 35), ("s2hwm", 48), ("s2hwm_no_etm", 44)):
        for seed in range(3):
            fake_run(
                root,
                method,
                seed,
                {s: {3000: max(0, base - 2 * seed - 3 * i)} for i, s in enumerate(SETTINGS)},
                ckpts=(2000, 3000),
                records_step=3000,
                etm_errors=etm_errors and method == "s2hwm",
            )


def test_report_writes_all_outputs(tmp_path, fake_run):
    _make_runs(tmp_path / "runs", fake_run)
    out = tmp_path / "report"
    content = build_report(
        tmp_path / "runs", out, episodes=50, evaluator=None, max_timelines=1, log=lambda s: None
    )
    assert content.step == 3000
    for name in (
        "table1.md",
        "table1.tex",
        "table1.csv",
        "index.html",
        "event_prediction.png",
        "event_prediction.pdf",
        "curves_main.png",
        "curves_main.pdf",
        "curves_ablations.png",
        "curves_ablations.pdf",
        "code_action_s2hwm_s0.md",
        "code_action_s2hwm_s0.png",
        "event_alignment.md",
    ):
        assert (out / name).stat().st_size > 0, name
    # Event alignment: the fake records' boundaries sit on every phase change (steps 12, 24, 36,
    # 48 of 60-step episodes); only the hierarchical runs have boundaries.
    rows = content.alignment
    assert {(r.method, r.seed) for r in rows} == {
        (m, s) for m in ("s2hwm", "s2hwm_no_etm") for s in range(3)
    }
    for r in rows:
        assert (r.episodes, r.manager.changes, r.manager.hit) == (3, 12, 1.0)
        # 4 boundaries among 59 steps, 5-step windows
        assert r.manager.chance == pytest.approx(1 - math.comb(54, 4) / math.comb(59, 4))
        assert r.gate is not None and r.gate.hit == 1.0 and r.gate.chance > r.manager.chance
    assert "| s2hwm | 0 | single | 3 | 12 | 1.00 |" in (out / "event_alignment.md").read_text()
    # 4 methods x 3 seeds, 1 of 3 episodes each.
    assert len(list((out / "timelines").glob("*.png"))) == 12
    assert "| S²-HWM | **92.0 ± 4.0** |" in (out / "table1.md").read_text()
    page = (out / "index.html").read_text()
    images = re.findall(r"<img src='([^']+)'", page)
    assert len(images) == 2 + 1 + 2 + 12  # curves, event prediction, code-action, timelines
    for src in images:
        assert (out / src).is_file(), src
    assert "Table 1" in page and "92.0 ± 4.0" in page
    assert "<h2>Event alignment</h2>" in page and "event_alignment.md" in page
    checker = _TagBalance()
    checker.feed(page)
    assert checker.stack == []


def test_report_notes_unavailable_event_prediction(tmp_path, fake_run):
    _make_runs(tmp_path / "runs", fake_run, etm_errors=False)
    content = build_report(
        tmp_path / "runs", tmp_path / "out", evaluator=None, max_timelines=0, log=lambda s: None
    )
    assert content.event_prediction is None
    assert "not available" in content.event_prediction_message.lower()
    assert not (tmp_path / "out" / "event_prediction.png").exists()
    assert "hold no ETM/RSSM" in (tmp_path / "out" / "index.html").read_text()


def test_report_evaluates_missing_results_at_the_matched_step(tmp_path, fake_run):
    runs = tmp_path / "runs"
    fake_run(runs, "s2hwm", 0, {s: {3000: 50} for s in SETTINGS}, ckpts=(3000,))
    fake_run(runs, "s2hwm", 1, {"single": {3000: 40}}, ckpts=(2000, 3000))
    calls = []

    def evaluator(run, setting, step, episodes):
        calls.append((run.seed, setting, step, episodes))
        result = {"episodes": episodes, "success_rate": 0.5}
        eval_path(run.path, setting, step).write_text(json.dumps(result))

    content = build_report(
        runs, tmp_path / "out", episodes=50, evaluator=evaluator, log=lambda s: None
    )
    assert calls == [(1, "repeat", 3000, 50), (1, "perturb", 3000, 50)]
    assert content.table[("s2hwm", "repeat")].rates == {0: 1.0, 1: 0.5}
    # Fewer episodes than asked -> evaluated again.
    calls.clear()
    build_report(
        runs, tmp_path / "out", episodes=80, step=3000, evaluator=evaluator, log=lambda s: None
    )
    assert len(calls) == 6


def test_failed_evaluation_is_a_note_not_a_number(tmp_path, fake_run):
    fake_run(tmp_path / "runs", "s2hwm", 0, ckpts=(1000,))

    def broken(run, setting, step, episodes):
        raise RuntimeError("agent cannot load")

    content = build_report(
        tmp_path / "runs", tmp_path / "out", evaluator=broken, log=lambda s: None
    )
    assert content.table[("s2hwm", "single")].n == 0
    assert any("evaluation failed: agent cannot load" in n for n in content.notes)
    assert "| S²-HWM | missing |" in (tmp_path / "out" / "table1.md").read_text()


def test_code_action_groups_codes_by_dominant_phase():
    phase = np.array(["a"] * 6 + ["b"] * 4)
    code = np.array([3, 3, 3, 3, 7, 7, 7, 7, 7, 3])  # code 3: 5 steps in a; code 7: 3 in b, 2 in a
    action = np.array([0, 0, 1, 0, 2, 2, 2, 2, 8, 0])
    table = code_action_table([{"phase": phase, "extra_code": code, "action": action}])
    assert table.phases == ["a", "b"]
    assert table.groups == {"a": [3], "b": [7]}
    np.testing.assert_allclose(table.ratios[0, :3], [4 / 5, 1 / 5, 0])
    np.testing.assert_allclose(table.ratios[1, [2, 8]], [4 / 5, 1 / 5])
    np.testing.assert_allclose(table.ratios.sum(axis=1), 1.0)


def test_event_prediction_normalised_by_one_event_mse(tmp_path):
    err = np.array([[2.0, 4.0, 8.0], [4.0, 4.0, np.nan]])
    norm = normalise(err)
    np.testing.assert_allclose(norm[:, 0].mean(), 1.0)
    mean, std, count = summarise(norm)
    np.testing.assert_allclose(mean, [1.0, 4 / 3, 8 / 3])
    np.testing.assert_allclose(std[:2], [np.std([2 / 3, 4 / 3], ddof=1), 0.0])
    assert list(count) == [2, 2, 1]
    np.savez(tmp_path / "x.npz", action=np.zeros(3))
    with pytest.raises(NotAvailable):
        errors_from_archives([tmp_path / "x.npz"])


def test_episode_records_split_by_lengths(tmp_path):
    np.savez(
        tmp_path / "e.npz",
        lengths=np.array([2, 3]),
        action=np.arange(5),
        returns=np.array([0.0, 1.0]),
        phase=np.array(["a", "a", "b", "b", "b"]),
    )
    eps = load_episodes(tmp_path / "e.npz")
    assert [list(e["action"]) for e in eps] == [[0, 1], [2, 3, 4]]
    assert list(eps[1]["phase"]) == ["b", "b", "b"]


def test_report_cli(tmp_path, fake_run, capsys):
    from s2hwm.cli import main

    for seed in (0, 1):
        fake_run(tmp_path / "runs", "s2hwm", seed, {s: {3000: 40 + seed} for s in SETTINGS})
    out = tmp_path / "rep"
    argv = ["report", str(tmp_path / "runs"), "--out", str(out), "--no-eval", "--timelines", "0"]
    assert main(argv) == 0
    assert "| S²-HWM | **81.0 ± 1.4** |" in (out / "table1.md").read_text()
    assert main([*argv, "--settings", "single,bogus"]) == 2
    assert "unknown setting(s) bogus" in capsys.readouterr().err
