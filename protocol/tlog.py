"""MAVLink telemetry logs (``.tlog``), the format QGroundControl and pymavlink read.

A .tlog is a sequence of records: an 8-byte big-endian unsigned timestamp in
microseconds since the UNIX epoch, followed by one raw MAVLink frame. pymavlink's
``mavlogdump.py`` and QGroundControl replay it. No pymavlink here: frames are split by
their length fields (MAVLink 1 and 2, signed or not).
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

_STX_V2 = 0xFD
_STX_V1 = 0xFE


def split_frames(datagram: bytes) -> list[bytes]:
    """The complete MAVLink frames of a datagram, in order; bytes between frames skipped.

    Only the framing is checked (start byte and length); the decoder validates CRCs.
    """
    out: list[bytes] = []
    i, n = 0, len(datagram)
    while i < n:
        stx = datagram[i]
        if stx == _STX_V2 and i + 10 <= n:
            length = 12 + datagram[i + 1] + (13 if datagram[i + 2] & 0x01 else 0)
        elif stx == _STX_V1 and i + 6 <= n:
            length = 8 + datagram[i + 1]
        else:
            i += 1
            continue
        if i + length > n:
            break
        out.append(datagram[i : i + length])
        i += length
    return out


class TlogWriter:
    """Appends frames to a .tlog file; ``write`` takes the UNIX time in seconds."""

    def __init__(self, path: Path | str) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO | None = self.path.open("ab")
        self.frames = 0

    def write_frame(self, frame: bytes, unix_time: float) -> None:
        if self._fh is None:
            return
        self._fh.write(struct.pack(">Q", int(unix_time * 1e6)) + frame)
        self.frames += 1

    def write_datagram(self, datagram: bytes, unix_time: float) -> None:
        """Log every frame of a datagram with the same time stamp."""
        for frame in split_frames(datagram):
            self.write_frame(frame, unix_time)

    def flush(self) -> None:
        if self._fh is not None:
            self._fh.flush()

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
