"""The CTA mask, enumerated against the rule in docs/design.md ("The CTA mask")."""
import itertools

import pytest
import torch

from cdp.modules import cta_mask

L, C, M = 8, 4, 6


def rule(q, k, valid):
    """docs/design.md's rule, one pair at a time: q, k index [history (L), targets (M)]."""
    q_hist, k_hist = q < L, k < L
    if q_hist:
        if q == k:
            return True  # a token always sees itself (keeps empty rows finite)
        return k_hist and q // C == k // C and valid[k]
    return (k_hist and valid[k]) or not k_hist


@pytest.fixture
def valid():
    v = torch.ones(L, dtype=torch.bool)
    v[:2] = False  # two empty slots: the episode started 6 steps ago
    return v


def test_training_mask_matches_rule(valid):
    mask = cta_mask(valid[None], M, C)[0]
    assert mask.shape == (L + M, L + M)
    for q, k in itertools.product(range(L + M), range(L + M)):
        assert bool(mask[q, k]) == rule(q, k, valid.tolist()), (q, k)


@pytest.mark.parametrize("n_cached", [0, 4, 8])
def test_cached_mask_is_rows_of_training_mask(valid, n_cached):
    full = cta_mask(valid[None], M, C)[0]
    cached = cta_mask(valid[None], M, C, n_cached=n_cached)[0]
    assert cached.shape == (L - n_cached + M, L + M)
    rows = list(range(n_cached, L + M))
    assert torch.equal(cached, full[rows])
    for r, q in enumerate(rows):
        for k in range(L + M):
            assert bool(cached[r, k]) == rule(q, k, valid.tolist())


def test_empty_slots_are_never_keys_of_others(valid):
    mask = cta_mask(valid[None], M, C)[0]
    for k in (0, 1):
        others = [q for q in range(L + M) if q != k]
        assert not mask[others, k].any()


def test_history_never_sees_targets_and_chunks_are_isolated(valid):
    mask = cta_mask(torch.ones(1, L, dtype=torch.bool), M, C)[0]
    assert not mask[:L, L:].any()
    assert not mask[:4, 4:8].any() and not mask[4:8, :4].any()
    assert mask[L:].all()


def test_batch_rows_follow_their_own_history_mask():
    hm = torch.tensor([[True] * L, [False] * 4 + [True] * 4])
    mask = cta_mask(hm, M, C)
    assert mask[0, L:, :4].all()
    assert not mask[1, L:, :4].any()
