"""Output.check_link's comparison (output.board_matches, compiled) is the rule it replaces: the
board's output equals, to MATCH_US per channel, a command sent in the last RECENT_S (or the newest
one when none was that recent); a non-finite channel is garbage."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from liva_fsw.app.daemon.output import MATCH_US, board_matches


def _numpy_rule(out, ring, ring_t, t_recent, match):
    if not np.all(np.isfinite(out)):
        return -1
    recent = ring_t > t_recent
    if not recent.any():
        recent = ring_t == ring_t.max()
    return 1 if np.any(np.all(np.abs(ring[recent] - out) <= match, axis=1)) else 0


@settings(max_examples=300, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_sent=st.integers(0, 80), t_now=st.floats(0.0, 5.0),
       near=st.booleans(), bad=st.sampled_from([None, math.nan, math.inf, -math.inf]))
def test_compiled_comparison_equals_the_numpy_rule(seed, n_sent, t_now, near, bad):
    rng = np.random.default_rng(seed)
    ring = np.full((64, 6), 1500.0)
    ring_t = np.full(64, -math.inf)
    for i in range(n_sent):                     # the Output's ring: newest overwrites the oldest
        ring[i % 64] = rng.uniform(1100, 1900, 6).round()
        ring_t[i % 64] = t_now - rng.uniform(0.0, 1.5)
    k = int(rng.integers(0, 64))
    out = ring[k] + (rng.uniform(-MATCH_US, MATCH_US, 6) if near else rng.uniform(-40, 40, 6))
    if bad is not None:
        out[int(rng.integers(0, 6))] = bad
    want = _numpy_rule(out, ring, ring_t, t_now - 0.5, MATCH_US)
    assert board_matches(out, ring, ring_t, t_now - 0.5, MATCH_US) == want


def test_the_three_answers():
    ring = np.full((4, 6), 1500.0)
    ring_t = np.array([-math.inf, 1.0, 1.9, -math.inf])
    ring[2] = 1600.0
    assert board_matches(np.full(6, 1600.0), ring, ring_t, 1.5, MATCH_US) == 1     # the recent one
    assert board_matches(np.full(6, 1500.0), ring, ring_t, 1.5, MATCH_US) == 0     # only an old one
    assert board_matches(np.full(6, 1600.0), ring, ring_t, 5.0, MATCH_US) == 1     # none recent: the newest
    out = np.full(6, 1600.0)
    out[3] = math.nan
    assert board_matches(out, ring, ring_t, 1.5, MATCH_US) == -1
