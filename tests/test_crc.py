"""protocol.crc: pymavlink's scalar CRC-16/MCRF4XX and the batched numpy form agree."""

from __future__ import annotations

import numpy as np
import pytest

from protocol import crc


def test_scalar_crc_is_mcrf4xx_with_its_check_value():
    assert crc.mcrf4xx(b"123456789") == 0x6F91  # the CRC catalogue's check value
    assert crc.mcrf4xx(b"") == 0xFFFF


def test_pure_python_fallback_agrees_with_the_scalar_crc():
    rng = np.random.default_rng(1)
    for _ in range(200):
        data = rng.integers(0, 256, int(rng.integers(0, 300)), dtype=np.uint8).tobytes()
        seed = int(rng.integers(0, 1 << 16))
        assert crc._x25crc_slow(data, seed) == crc.mcrf4xx(data, seed)
        assert crc._x25crc_slow(data) == crc.mcrf4xx(data)


@pytest.mark.parametrize("n", [0, 1, 7, crc._SMALL_ROWS, crc._SMALL_ROWS + 1, 300])
@pytest.mark.parametrize("start", [0, 1])
def test_batched_crc_agrees_with_the_scalar_crc_on_random_rows(n, start):
    rng = np.random.default_rng(n * 10 + start)
    for width in (start + 1, 12, 280):
        data = rng.integers(0, 256, (n, width), dtype=np.uint8)
        stop = rng.integers(start, width + 1, n)
        extra = int(rng.integers(0, 256))
        got = crc.mcrf4xx_rows(data, stop, extra, start=start)
        assert got.shape == (n,)
        want = [
            crc.mcrf4xx(bytes((extra,)), crc.mcrf4xx(data[i, start : stop[i]].tobytes()))
            for i in range(n)
        ]
        assert got.tolist() == want


@pytest.mark.parametrize("lengths", [1, 2, crc._FEW_LENGTHS, crc._FEW_LENGTHS + 1])
@pytest.mark.parametrize("start", [0, 1])
def test_batched_crc_of_rows_of_a_few_lengths_agrees_with_the_scalar_crc(lengths, start):
    # a batch of one message type is rows of one or a few lengths (MAVLink 2 trims a
    # payload's trailing zeros): those take slice copies, more lengths a gather
    rng = np.random.default_rng(lengths * 10 + start)
    for width in (start + 1, 13, 51, 280):
        n = 200
        data = rng.integers(0, 256, (n, width), dtype=np.uint8)
        if width > 20:
            data[:, width // 2 :] = 0  # zero tails, as a truncated payload has
        stop = rng.choice(rng.integers(start, width + 1, lengths), n)
        extra = int(rng.integers(0, 256))
        got = crc.mcrf4xx_rows(data, stop, extra, start=start)
        want = [
            crc.mcrf4xx(bytes((extra,)), crc.mcrf4xx(data[i, start : stop[i]].tobytes()))
            for i in range(n)
        ]
        assert got.dtype == np.uint32 and got.tolist() == want
        assert got.tolist() == crc._column_loop(data, stop, extra, start).tolist()
