"""Table 1 maths on synthetic run directories with known success counts."""

from __future__ import annotations

import csv
import io
import json
import math

import numpy as np
import pytest

from s2hwm.analysis import tables
from s2hwm.analysis.rundirs import find_runs
from s2hwm.analysis.stats import format_cell, matched_step, mean_std, success_table


def test_mean_std_is_sample_std():
    mean, std = mean_std([0.98, 0.92, 0.86])
    assert mean == pytest.approx(0.92)
    assert std == pytest.approx(0.06)  # ddof=1; the population std would be 0.049
    assert math.isnan(mean_std([0.5])[1])


def test_table_cells_from_eval_results(tmp_path, fake_run):
    for seed, k in enumerate((49, 46, 43)):
        fake_run(tmp_path, "s2hwm", seed, {"single": {3000: k}, "repeat": {3000: 50 - seed}})
    runs = find_runs(tmp_path)
    table = success_table(runs, 3000, ["single", "repeat"])
    cell = table[("s2hwm", "single")]
    assert cell.rates == {0: 0.98, 1: 0.92, 2: 0.86}
    assert cell.mean == pytest.approx(0.92) and cell.std == pytest.approx(0.06)
    assert cell.episodes == {0: 50, 1: 50, 2: 50}
    assert format_cell(cell) == "92.0 ± 6.0"
    assert format_cell(table[("s2hwm", "repeat")]) == "98.0 ± 2.0"


def test_matched_step_is_largest_common_checkpoint(tmp_path, fake_run):
    fake_run(tmp_path, "s2hwm", 0, ckpts=(1000, 2000, 3000))
    fake_run(tmp_path, "s2hwm", 1, ckpts=(1000, 2000))
    fake_run(tmp_path, "ppo", 0, ckpts=(2000, 3000))
    runs = find_runs(tmp_path)
    assert matched_step(runs) == 2000
    assert matched_step(runs, step=3000) == 3000


def test_matched_step_without_common_step_prefers_most_runs(tmp_path, fake_run):
    fake_run(tmp_path, "s2hwm", 0, ckpts=(1000,))
    fake_run(tmp_path, "s2hwm", 1, ckpts=(1000, 1500))
    fake_run(tmp_path, "ppo", 0, ckpts=(500,))
    runs = find_runs(tmp_path)
    assert matched_step(runs) == 1000
    table = success_table(runs, 1000, ["single"])
    assert table[("ppo", "single")].missing == {
        0: "no checkpoint at step 1000",
        1: "no run directory",
    }
    assert table[("s2hwm", "single")].missing == {
        0: "not evaluated at step 1000",
        1: "not evaluated at step 1000",
    }


def test_missing_seeds_are_reported(tmp_path, fake_run):
    for seed in (0, 1, 2):
        fake_run(tmp_path, "s2hwm", seed, {"single": {3000: 40}}, ckpts=(3000,))
    for seed in (0, 1):
        fake_run(tmp_path, "gas_dreamerv3", seed, {"single": {3000: 20 + 10 * seed}}, ckpts=(3000,))
    fake_run(tmp_path, "ppo", 0, ckpts=(3000,))  # checkpoint but never evaluated
    runs = find_runs(tmp_path)
    table = success_table(runs, matched_step(runs), ["single"])
    gas = table[("gas_dreamerv3", "single")]
    assert (gas.n, gas.expected) == (2, 3)
    assert gas.missing == {2: "no run directory"}
    assert format_cell(gas) == "50.0 ± 14.1 (n=2 of 3)"
    assert format_cell(table[("ppo", "single")]) == "missing"
    md = tables.to_markdown(table)
    assert "| GASDreamerV3 | 50.0 ± 14.1 (n=2 of 3) |" in md
    assert "GASDreamerV3, single, seed 2: missing (no run directory)" in md
    assert "| PPO | missing |" in md
    tex = tables.to_latex(table)
    assert r"$\mathbf{80.0 \pm 0.0}$" in tex  # S2-HWM best, bold
    assert r"$50.0 \pm 14.1$ (n=2 of 3)" in tex
    rows = {
        (r["method"], r["setting"]): r for r in csv.DictReader(io.StringIO(tables.to_csv(table)))
    }
    gas_row = rows[("gas_dreamerv3", "single")]
    assert float(gas_row["mean_pct"]) == pytest.approx(50.0)
    assert float(gas_row["std_pct"]) == pytest.approx(np.std([40, 60], ddof=1), abs=1e-3)
    assert gas_row["n"] == "2" and gas_row["missing"] == "2:no run directory"
    assert rows[("ppo", "single")]["mean_pct"] == ""


def test_training_eval_json_counts_for_its_setting(tmp_path, fake_run):
    run = fake_run(tmp_path, "s2hwm", 0)
    summary = {"step": 500, "setting": "repeat", "episodes": 4, "success_rate": 0.25}
    (run / "eval" / "step_500.json").write_text(json.dumps(summary))
    runs = find_runs(tmp_path)
    assert matched_step(runs, settings=["repeat"]) == 500
    assert matched_step(runs) is None  # no checkpoint, and no results for single/perturb
    table = success_table(runs, 500, ["single", "repeat"])
    assert table[("s2hwm", "repeat")].rates == {0: 0.25}
    assert table[("s2hwm", "single")].n == 0


def test_curves_drop_episodes_that_straddle_the_prefill_end():
    from s2hwm.analysis.curves import straddles_prefill

    prefill = 2000
    assert not straddles_prefill({"step": 1900, "episode/length": 300}, prefill)  # prefill
    assert straddles_prefill({"step": 2100, "episode/length": 300}, prefill)  # started at 1800
    assert not straddles_prefill({"step": 2400, "episode/length": 300}, prefill)  # agent's
    assert not straddles_prefill({"step": 2100, "fps": 5.0}, prefill)  # not an episode row


def test_curve_bins_have_the_prefill_end_as_an_edge():
    from s2hwm.analysis.curves import step_edges

    edges = step_edges(4000, 2000, 5)
    assert 2000 in edges and edges[0] == 0 and edges[-1] == 4000 and len(edges) == 6
    assert (np.diff(edges) > 0).all()
    assert np.allclose(step_edges(4000, 0, 4), [0, 1000, 2000, 3000, 4000])
