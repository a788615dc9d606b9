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
