"""geometry.BitWalk (bit_walk, bit_walk_next, lowest_bit): the walk visits exactly the set bits of
a uint64, lowest first, with each bit's index and mask, bit 63 and empty words included; and
geometry.set_bits counts them."""
import numpy as np
import warp as wp

from dpdem_warp.kernels.geometry import bit_walk, bit_walk_next, set_bits

MAX_BITS = 64


@wp.kernel
def _walk(words: wp.array(dtype=wp.uint64), index: wp.array2d(dtype=wp.int32), mask_ok: wp.array2d(dtype=wp.int32),
          count: wp.array(dtype=wp.int32), popcount: wp.array(dtype=wp.int32)):
    i = wp.tid()
    popcount[i] = set_bits(words[i])
    w = bit_walk(words[i])
    n = int(0)
    while w.rest != wp.uint64(0):
        index[i, n] = w.index
        mask_ok[i, n] = wp.where(w.mask == (wp.uint64(1) << wp.uint64(w.index)), 1, 0)
        n += 1
        w = bit_walk_next(w)
    count[i] = n


def test_bit_walk_visits_the_set_bits_in_order(device):
    rng = np.random.default_rng(11)
    words = [0, 1, 1 << 63, (1 << 64) - 1, 0x8000000000000001, 0x00F0000000000F00]
    words += [int(x) for x in rng.integers(0, 2 ** 63, 200, dtype=np.int64)]
    words += [int(x) | (1 << 63) for x in rng.integers(0, 2 ** 20, 50, dtype=np.int64)]  # sparse, top bit set
    w = wp.array(np.array(words, dtype=np.uint64), dtype=wp.uint64, device=device)
    index = wp.full((len(words), MAX_BITS), -1, dtype=wp.int32, device=device)
    mask_ok = wp.zeros((len(words), MAX_BITS), dtype=wp.int32, device=device)
    count = wp.zeros(len(words), dtype=wp.int32, device=device)
    popcount = wp.full(len(words), -1, dtype=wp.int32, device=device)
    wp.launch(_walk, len(words), [w, index, mask_ok, count, popcount], device=device)
    index, mask_ok, count, popcount = index.numpy(), mask_ok.numpy(), count.numpy(), popcount.numpy()
    for k, word in enumerate(words):
        bits = [b for b in range(64) if (word >> b) & 1]
        assert count[k] == len(bits), hex(word)
        assert popcount[k] == len(bits), hex(word)
        assert list(index[k, : len(bits)]) == bits, hex(word)
        assert mask_ok[k, : len(bits)].all(), hex(word)
