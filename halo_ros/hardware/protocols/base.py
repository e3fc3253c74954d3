"""What both codecs share: the codec interface, link counters and sequence-number tracking."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Protocol

from halo_ros.hardware.protocols.messages import Message


@dataclass
class CodecStats:
    """Counters of one codec (one direction pair of a link). All counts since creation."""

    rx_frames: int = 0         # good frames delivered
    rx_bytes: int = 0
    tx_frames: int = 0
    tx_bytes: int = 0
    crc_errors: int = 0        # checksum mismatch
    framing_errors: int = 0    # bad COBS / bad MAVLink header or length
    garbage_bytes: int = 0     # bytes skipped between frames while resynchronising
    truncated: int = 0         # partial frames discarded (end of datagram / next delimiter)
    oversized: int = 0         # frames longer than the protocol allows
    bad_length: int = 0        # payload length wrong for its message type
    unknown: int = 0           # unknown message type / id
    duplicates: int = 0        # duplicated or reordered (old sequence number), dropped
    seq_gaps: int = 0          # frames missing according to the sequence numbers
    signature_errors: int = 0  # MAVLink 2 signing: bad, missing or replayed signature
    foreign: int = 0           # valid frames from another system/component, ignored
    invalid_values: int = 0    # decoded but unusable (e.g. array count out of range)

    @property
    def dropped(self) -> int:
        """Frames received but not delivered (every reason except a sequence gap)."""
        return (self.crc_errors + self.framing_errors + self.truncated + self.oversized
                + self.bad_length + self.unknown + self.duplicates + self.signature_errors
                + self.foreign + self.invalid_values)

    def as_dict(self) -> dict[str, int]:
        d = asdict(self)
        d["dropped"] = self.dropped
        return d


class Codec(Protocol):
    """Turns :mod:`messages <halo_ros.hardware.protocols.messages>` into bytes and bytes back.

    ``decode`` accepts any chunking of the byte stream and never raises; bad input is counted
    in ``stats`` and skipped. ``flush`` ends a datagram: a pending partial frame is resynchronised
    past (so a good frame hidden inside it is still found) or dropped as truncated.
    """

    stats: CodecStats

    def encode(self, msg: Message) -> bytes: ...

    def decode(self, data: bytes) -> list[Message]: ...

    def flush(self) -> list[Message]: ...


class SeqTracker:
    """Per-sender sequence numbers modulo ``2**bits``: gaps, duplicates and reordering.

    ``check(seq)`` returns True to accept a frame. A frame whose number is not ahead of the last
    accepted one (within half the range) is a duplicate or reordered and is rejected; a jump ahead
    counts the skipped numbers as a gap. After ``resync_after`` consecutive rejections the sender is
    assumed to have restarted and the next number is accepted as the new start.
    """

    def __init__(self, bits: int, resync_after: int = 4) -> None:
        self.modulo = 1 << bits
        self.half = self.modulo // 2
        self.resync_after = resync_after
        self.last: int | None = None
        self.rejected_run = 0
        self.gaps = 0
        self.duplicates = 0

    def check(self, seq: int) -> bool:
        """Accept or reject ``seq``; updates ``gaps`` and ``duplicates``."""
        if self.last is None:
            self.last = seq
            return True
        d = (seq - self.last) % self.modulo
        if d == 0 or d >= self.half:
            self.duplicates += 1
            self.rejected_run += 1
            if self.rejected_run >= self.resync_after:
                self.last = None
                self.rejected_run = 0
            return False
        self.gaps += d - 1
        self.last = seq
        self.rejected_run = 0
        return True
