"""The edge-family spring of last step, found where the crossing pair's entry was
(contact_candidates.previous_edge_entry_at): any guess gives the walk along the pair's list, and
while the list is kept the guess is the answer."""
import os
import sys

import numpy as np
import warp as wp

from dpdem_warp.kernels import contact as ck
from dpdem_warp.kernels.contact_candidates import previous_edge_entry_at

sys.path.insert(0, os.path.dirname(__file__))
from dem_scenes import falling_pour  # noqa: E402


@wp.kernel
def lookups(hist_in: ck.History, hist_out: ck.History, guesses: wp.array2d(dtype=wp.int32),
            out: wp.array2d(dtype=wp.int32)):
    """For edge entry q of this step: [0] the walk's answer, [1 + g] previous_edge_entry_at with guess g."""
    q, g = wp.tid()
    if q >= hist_out.used[1]:
        return
    e = hist_out.v_cap + q
    slot = hist_out.slot[e]
    k = hist_out.feature[e]
    if g == 0:
        out[q, 0] = ck.previous_edge_entry(hist_in, slot, k)
    out[q, 1 + g] = previous_edge_entry_at(hist_in, guesses[q, g], slot, k)


def test_any_guess_gives_the_walks_answer(device, landed_pour):
    """Every edge entry of a step of the landed pour, looked up in last step's list with six
    guesses each (the right entry, the entry's own index, -1, random entries of last step's edge
    family, one past it, a vertex entry): all find last step's entry with the entry's slot and
    feature, -1 where there is none. (The step's edge force kernel empties last step's heads: they
    are put back from the lists' links first.)"""
    arrays, scalars = landed_pour(device)
    sim = falling_pour(device, list_margin=3e-3)
    sim.restore(arrays, scalars)
    sim.run(3)
    c = sim.collision
    h_in, h_out = c.hist[1 - c.parity], c.hist[c.parity]  # last step's side, this step's
    n = int(h_out.used.numpy()[1])
    n_in = int(h_in.used.numpy()[1])
    v_cap = h_out.v_cap
    assert n > 100 and n_in > 100
    slot_in = h_in.slot.numpy()[v_cap:v_cap + n_in]
    linked = h_in.e_next.numpy()[:n_in]
    head = np.full(h_in.e_head.shape[0], -1, dtype=np.int32)
    first = ~np.isin(v_cap + np.arange(n_in), linked)
    head[slot_in[first]] = v_cap + np.flatnonzero(first)
    h_in.e_head.assign(head)
    last = {(int(s), int(k)): v_cap + q for q, (s, k) in enumerate(zip(slot_in, h_in.feature.numpy()[v_cap:v_cap + n_in]))}
    keys = zip(h_out.slot.numpy()[v_cap:v_cap + n], h_out.feature.numpy()[v_cap:v_cap + n])
    expected = np.array([last.get((int(s), int(k)), -1) for s, k in keys])
    rng = np.random.default_rng(1)
    g = np.stack([expected, v_cap + np.arange(n), np.full(n, -1), v_cap + rng.integers(0, n_in, n),
                  np.full(n, v_cap + n_in), np.zeros(n)], axis=1).astype(np.int32)
    out = wp.zeros((n, 7), dtype=wp.int32, device=device)
    wp.launch(lookups, (n, 6), [h_in, h_out, wp.array(g, dtype=wp.int32, device=device), out], device=device)
    o = out.numpy()
    assert (o == expected[:, None]).all()
    assert (expected >= 0).mean() > 0.9  # most entries had one last step


def test_a_kept_list_finds_the_spring_at_the_guess(device, landed_pour):
    """Steps that keep their list (the landed pour brought to rest, 3 mm list margins): every kept crossing
    pair (they keep their places while the list is kept) that gives an entry and had one last step
    found it where it had it."""
    arrays, scalars = landed_pour(device)
    sim = falling_pour(device, list_margin=3e-3)
    sim.restore(arrays, scalars)
    sim.state.v.zero_()  # at rest, as a settled pile: a list made now keeps its pairs that may cross
    sim.state.w.zero_()
    sim.collision.list_due.fill_(1)
    sim.run(2)
    c = sim.collision
    assert int(c.edge_work.kept.numpy()[0]) > 500
    hits = found = 0
    for _ in range(10):
        lists = int(c.lists_made.numpy()[0])
        guess = c.edge_work.cross_entry.numpy().copy()
        sim.step()
        if int(c.lists_made.numpy()[0]) != lists:
            continue
        h = c.hist[c.parity]
        n = int(h.used.numpy()[1])
        kept = int(c.edge_work.kept.numpy()[0])
        entry = c.edge_work.cross_entry.numpy()[:kept]
        prev = h.e_prev.numpy()[:n]
        took = np.flatnonzero(entry >= 0)
        q = entry[took] - h.v_cap
        had = prev[q] >= 0
        found += int(had.sum())
        hits += int((prev[q][had] == guess[took][had]).sum())
    assert found > 500
    assert hits == found, (hits, found)
