"""OOTX: the base stations' slow data channel carrying their factory calibration.

Bit stream: a preamble of 17 zeros then a one; after every 16 data bits a stuffing one-bit;
bytes MSB first; a 2-byte little-endian payload length, the payload (padded to even length),
then a little-endian CRC32 (zlib) of the payload. LH1 carries one bit per sync pulse (the pulse's
`data` bit), LH2 one bit per rotor turn in the sync word's ootx bit.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

MAX_PAYLOAD = 64

# (name, struct code); the LH2 frame adds the four ogee fields after `faults`
_FIELDS = [
    ("fw_version", "H"), ("id", "I"), ("phase0", "e"), ("phase1", "e"), ("tilt0", "e"), ("tilt1", "e"),
    ("unlock_count", "B"), ("hw_version", "B"), ("curve0", "e"), ("curve1", "e"),
    ("accel_x", "b"), ("accel_y", "b"), ("accel_z", "b"),
    ("gibphase0", "e"), ("gibphase1", "e"), ("gibmag0", "e"), ("gibmag1", "e"),
    ("mode", "B"), ("faults", "B"),
    ("ogeephase0", "e"), ("ogeephase1", "e"), ("ogeemag0", "e"), ("ogeemag1", "e"),
]
_LH1_FIELDS = 19


@dataclass
class OotxFrame:
    payload: bytes
    fields: dict = field(default_factory=dict)

    @property
    def cal(self) -> np.ndarray:
        """(2,7) calibration in basestation.CAL_FIELDS order."""
        f = self.fields
        names = ("phase", "tilt", "curve", "gibphase", "gibmag", "ogeephase", "ogeemag")
        return np.array([[float(f.get(f"{n}{a}", 0.0)) for n in names] for a in (0, 1)])


def decode_payload(payload: bytes) -> OotxFrame:
    """Fields of a base-station info block (LH1 33 bytes, LH2 longer with ogee terms)."""
    out = {}
    off = 0
    for i, (name, code) in enumerate(_FIELDS):
        size = struct.calcsize("<" + code)
        if off + size > len(payload):
            break
        out[name] = struct.unpack_from("<" + code, payload, off)[0]
        off += size
    return OotxFrame(bytes(payload), out)


class OotxDecoder:
    """Bit pump: feed bits with `push(bit)`; complete, CRC-checked frames come back from it."""

    def __init__(self):
        self.frames: list[OotxFrame] = []
        self.bad_crc = 0
        self.sync_errors = 0
        self._zeros = 0
        self._synced = False
        self._reset()

    def _reset(self):
        self._bits_in_word = 0
        self._word = 0
        self._words: list[int] = []
        self._expect_stuff = False

    def push(self, bit: int) -> OotxFrame | None:
        bit = 1 if bit else 0
        preamble = self._zeros >= 17 and bit == 1
        self._zeros = self._zeros + 1 if bit == 0 else 0
        if preamble:
            self._synced = True
            self._reset()
            return None
        if not self._synced:
            return None
        if self._expect_stuff:
            self._expect_stuff = False
            if bit != 1:
                self.sync_errors += 1
                self._synced = False
            return None
        self._word = (self._word << 1) | bit
        self._bits_in_word += 1
        if self._bits_in_word < 16:
            return None
        self._words.append(self._word)
        self._word = 0
        self._bits_in_word = 0
        self._expect_stuff = True
        return self._check()

    def _check(self) -> OotxFrame | None:
        w = self._words
        # words arrive MSB first: byte order within a word is [high, low]
        length = ((w[0] & 0xFF) << 8) | (w[0] >> 8)
        if length > MAX_PAYLOAD:
            self._synced = False
            return None
        n_payload_words = (length + 1) // 2
        if len(w) < 1 + n_payload_words + 2:
            return None
        raw = b"".join(struct.pack(">H", x) for x in w[1:1 + n_payload_words + 2])
        payload = raw[:length]
        crc = struct.unpack_from("<I", raw, 2 * n_payload_words)[0]
        self._synced = False
        if zlib.crc32(payload) & 0xFFFFFFFF != crc:
            self.bad_crc += 1
            return None
        frame = decode_payload(payload)
        self.frames.append(frame)
        return frame
