"""The event-alignment measure (s2hwm.analysis.alignment) on hand-made episodes."""

from __future__ import annotations

import math

import numpy as np
import pytest

from s2hwm.analysis.alignment import (
    boundary_alignment,
    episode_alignment,
    phase_changes,
    window_chance,
)


def _mask(length, steps):
    b = np.zeros(length, bool)
    b[list(steps)] = True
    return b


KEYDOOR = ["key"] * 3 + ["door"] * 7  # pickup at step 3, 10 steps


def test_hit_and_hypergeometric_chance_at_the_key_pickup():
    # One boundary among steps 1..9; the window [1, 5] holds 5 of those 9 steps.
    a = boundary_alignment([(KEYDOOR, _mask(10, [0, 3]))])
    assert (a.hit, a.changes) == (1.0, 1) and a.chance == pytest.approx(5 / 9)
    a = boundary_alignment([(KEYDOOR, _mask(10, [0, 9]))])
    assert a.hit == 0.0 and a.chance == pytest.approx(5 / 9)
    # Two boundaries: chance = 1 - C(4, 2) / C(9, 2).
    a = boundary_alignment([(KEYDOOR, _mask(10, [0, 8, 9]))])
    assert a.hit == 0.0 and a.chance == pytest.approx(1 - 6 / 36)
    # The window's edges: step 5 = pickup + 2 hits, step 6 does not; window 1 ends at step 4.
    assert boundary_alignment([(KEYDOOR, _mask(10, [5]))]).hit == 1.0
    assert boundary_alignment([(KEYDOOR, _mask(10, [6]))]).hit == 0.0
    assert boundary_alignment([(KEYDOOR, _mask(10, [5]))], window=1).hit == 0.0


def test_episode_starts_and_episodes_without_a_change_do_not_count():
    only_start = _mask(10, [0])
    a = boundary_alignment([(KEYDOOR, only_start), (["key"] * 10, _mask(10, [0, 3]))])
    assert (a.hit, a.chance, a.changes) == (0.0, 0.0, 1)
    assert boundary_alignment([]).changes == 0


def test_every_phase_change_counts_with_the_window_clipped_at_step_1():
    phases = ["a", "b", "b", "b", "c", "c", "c", "c", "d"]  # changes at 1, 4, 8
    assert phase_changes(phases).tolist() == [1, 4, 8]
    hits, chances = episode_alignment(phases, _mask(9, [0, 2]), window=1)
    assert hits == [1.0, 0.0, 0.0]
    # 8 steps >= 1, one boundary: windows {1, 2}, {3, 4, 5}, {7, 8}.
    assert chances == pytest.approx([2 / 8, 3 / 8, 2 / 8])
    a = boundary_alignment([(phases, _mask(9, [0, 2]))], window=1)
    assert a.hit == pytest.approx(1 / 3) and a.changes == 3
    assert a.as_dict() == {"hit": a.hit, "chance": a.chance, "changes": 3}


def test_window_chance_matches_counting():
    for steps, window, n in [(9, 5, 1), (9, 5, 2), (12, 3, 4), (5, 5, 1), (6, 0, 3)]:
        want = 1 - math.comb(steps - window, n) / math.comb(steps, n)
        assert window_chance(steps, window, n) == pytest.approx(want)
    assert window_chance(9, 5, 0) == 0.0


def test_bad_inputs_name_the_problem():
    with pytest.raises(ValueError, match="3 boundary flags for 10 phase labels"):
        episode_alignment(KEYDOOR, [True, False, False])
    with pytest.raises(ValueError, match="window -1"):
        episode_alignment(KEYDOOR, _mask(10, [0]), window=-1)
    with pytest.raises(ValueError, match="10 boundaries among 9 steps"):
        window_chance(9, 2, 10)
