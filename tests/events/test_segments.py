"""ETM target construction on hand-made sequences (paper Eq. event-segments)."""

import torch

from s2hwm.events.segments import boundary_targets, etm_segments, next_boundary_index


def test_next_boundary_index():
    b = torch.tensor([[1, 0, 0, 1, 0, 1, 0]], dtype=torch.bool)
    assert next_boundary_index(b).tolist() == [[3, 3, 3, 5, 5, 7, 7]]


def test_durations_and_summed_rewards():
    #        t:  0    1    2    3    4    5    6    7
    b = torch.tensor([[1, 0, 0, 1, 0, 1, 0, 0]], dtype=torch.bool)
    r = torch.tensor([[9.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0]])
    seg = etm_segments(b, r)
    # Segments [0, 3) and [3, 5) end inside the sequence; [5, ...) leaves it.
    assert seg["valid"].tolist() == [[True, False, False, True, False, False, False, False]]
    assert seg["duration"][0, 0] == 3 and seg["duration"][0, 3] == 2
    # reward[t] arrives at t, so segment [0, 3) collects reward[1..3] (not reward[0]).
    assert seg["reward"][0, 0] == 1 + 2 + 3
    assert seg["reward"][0, 3] == 4 + 5
    assert seg["end"][0, 0] == 3 and seg["end"][0, 3] == 5


def test_segments_do_not_cross_episode_resets():
    b = torch.tensor([[1, 0, 1, 1, 0, 1]], dtype=torch.bool)
    r = torch.tensor([[0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    first = torch.tensor([[1, 0, 0, 1, 0, 0]], dtype=torch.bool)
    last = torch.tensor([[0, 0, 1, 0, 0, 0]], dtype=torch.bool)
    term = last.clone()
    seg = etm_segments(b, r, is_first=first, is_last=last, is_terminal=term)
    # [0, 2) ends on the terminal step (valid, terminal); [2, 3) would end on a reset: invalid.
    assert seg["valid"].tolist() == [[True, False, False, True, False, False]]
    assert seg["reward"][0, 0] == 1.0
    assert seg["terminal"][0, 0] == 1.0
    assert seg["terminal"][0, 3] == 0.0


def test_boundary_targets_pick_state_at_next_boundary():
    b = torch.tensor([[1, 0, 1, 0]], dtype=torch.bool)
    x = torch.arange(4.0).reshape(1, 4, 1) * 10
    target, valid = boundary_targets(b, x)
    assert target[0, :, 0].tolist() == [20.0, 20.0, 30.0, 30.0]
    assert valid.tolist() == [[True, True, False, False]]
