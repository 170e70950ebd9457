"""A captured block of steps and the pair-list rebuild (dpdem_warp.simulator).

The rebuild cannot sit in a CUDA graph's conditional node (HashGrid.build), so it runs between
blocks. Once a body has moved past the pair list's trigger (broad_phase.Motion.skin_used, zeroed
by the rebuild), the list no longer bounds which pairs may touch: each kernel of a block's steps
returns at once while that flag is up (their `halt` argument; the extra force phases sit in a
conditional node on it), so the block stops there, and the host rebuilds and launches the
block's graph again past the steps done (contact_candidates.StepGate). A captured run thus
rebuilds at the same step as a direct one. Before, the rebuild waited for the block's end, and
bodies closing fast could pass into each other unseen (tests/test_broad_phase.py). A lean block
(its steps past the first LISTING_STEPS without the listing's conditional node and the edge-pair
count) also stops where a list or keep is due or the count has live items, and the host goes on
with the full block's graph."""
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.kernel
def report_block(rebuild: wp.array(dtype=wp.int32), step: wp.array(dtype=wp.int32),
                 lists_made: wp.array(dtype=wp.int32), live: wp.array(dtype=wp.int32),
                 report: wp.array(dtype=wp.int32)):
    """Single thread, last in a block: the rebuild flag, the steps done (step[1],
    contact_candidates.begin_step), the sub-contact lists made so far and the count's live items
    (EdgeWork.live.n), for one read back."""
    report[0] = rebuild[0]
    report[1] = step[1]
    report[2] = lists_made[0]
    report[3] = live[0]
