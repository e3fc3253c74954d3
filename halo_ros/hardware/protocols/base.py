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
    foreign_peer: int = 0      # datagrams from an address other than the pinned peer (link)

    @property
    def dropped(self) -> int:
        """Frames received but not delivered (every reason except a sequence gap)."""
        return (self.crc_errors + self.framing_errors + self.truncated + self.oversized
                + self.bad_length + self.unknown + self.duplicates + self.signature_errors
                + self.foreign + self.invalid_values + self.foreign_peer)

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

    ``check(seq, now)`` returns True to accept a frame (``now``: monotonic s, from the codec's
    injected clock). A frame whose number is not ahead of the last accepted one (within half the
    range) is a duplicate, a replay or reordered and is rejected; a jump ahead counts the skipped
    numbers as a gap. The sender is taken to have restarted (the next number accepted as the new
    start) only after ``resync_after`` consecutive rejections AND ``resync_silence`` s without an
    accepted frame: replayed frames interleaved with a live sender never re-synchronise it.
    """

    def __init__(self, bits: int, resync_after: int = 4, resync_silence: float = 0.5) -> None:
        self.modulo = 1 << bits
        self.half = self.modulo // 2
        self.resync_after = resync_after
        self.resync_silence = float(resync_silence)
        self.last: int | None = None
        self.last_accepted_at = -float("inf")
        self.rejected_run = 0
        self.gaps = 0
        self.duplicates = 0
        self.resyncs = 0

    def check(self, seq: int, now: float) -> bool:
        """Accept or reject ``seq`` at ``now``; updates ``gaps`` and ``duplicates``."""
        if self.last is None:
            return self._accept(seq, now)
        d = (seq - self.last) % self.modulo
        if d == 0 or d >= self.half:
            self.rejected_run += 1
            if self.rejected_run >= self.resync_after and \
                    now - self.last_accepted_at >= self.resync_silence:
                self.resyncs += 1  # the sender restarted: its numbers start again here
                return self._accept(seq, now)
            self.duplicates += 1
            return False
        self.gaps += d - 1
        return self._accept(seq, now)

    def next_in_order(self, seq: int, now: float) -> bool:
        """Accept ``seq`` at ``now`` if it is the one after the last accepted (what
        :meth:`check` does with it, cheaper); False, and nothing changed, otherwise."""
        if self.last is None or seq != (self.last + 1) % self.modulo:
            return False
        return self._accept(seq, now)

    def _accept(self, seq: int, now: float) -> bool:
        self.last = seq
        self.last_accepted_at = now
        self.rejected_run = 0
        return True
