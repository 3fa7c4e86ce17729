"""The line framer of the NMEA driver: bytes in, checksum-valid sentence bodies out, resynchronised on ``$``.

A u-blox receiver sends binary UBX messages and NMEA sentences on one port, often with no line break
between them: ``...\\x07\\xb9$GNGGA,155542.25,...*57``. As gpsd's lexer does, :class:`Framer` starts a
sentence at every ``$`` whatever came before it (and at a ``!`` that opens a line: an encapsulated AIS
sentence, well-formed but not ours), and a sentence runs over printable ASCII up to CR or LF. A byte
outside printable ASCII ends it too. Whatever ended it, it is judged as a sentence when it has its ``*``
or at least its address (a sentence glued *before* binary bytes still parses when its checksum holds; a
cut one is ``truncated``), or when text (CR, LF, ``$``, the end of the stream) cut it inside its address
(``$GP``); else it was a ``$`` byte inside a binary message and belongs to the junk around it. A ``#`` opening a line is a header or comment of a recorded log, up to the
end of the line (gpsd's regression logs); after a newline byte inside junk, ``#`` and ``!`` open nothing
(binary payloads hold such bytes, and a comment would swallow the sentence glued after them). Everything else is garbage: one frame per run of junk between
sentences and line ends, however long.

Each decision depends on the bytes alone, never on how they were cut into reads: the same stream fed in
any chunks gives the same frames and counts. Counts (into the parser's ``Counter``): ``frames = header +
garbage + sentences``; of the sentences, ``truncated`` (no ``*`` and two characters after it), ``checksum``
(they do not match) and ``unknown`` (``!``) are settled here, the rest by the decoder (``on_sentence``).
"""

from __future__ import annotations

import operator
import re
from collections import Counter
from collections.abc import Callable
from functools import reduce

MAX_SENTENCE = 512  # NMEA sentences are <= 82 characters; past this the candidate is cut and judged

_GROUND, _SENTENCE, _HEADER, _JUNK = range(4)
_WHITESPACE = b" \t\r\x0b\x0c"
_NON_WHITESPACE = re.compile(rb"[^ \t\r\x0b\x0c]")
_SENTENCE_END = re.compile(rb"[^\x20-\x23\x25-\x7e]")  # anything but printable ASCII other than '$'
_HEADER_END = re.compile(rb"[^\x20-\x7e\x80-\xff\t\r]")  # a comment runs over text (UTF-8 too) to its newline
_JUNK_END = re.compile(rb"[$\n]")
_ADDRESS = re.compile(rb"[A-Z][A-Z0-9]{2,7},")  # what a sentence starts with, after its '$'
_ADDRESS_CUT = re.compile(rb"[A-Z][A-Z0-9]{0,7}")  # a sentence cut inside its address ("$GP")


class Framer:
    """Frames a byte stream into sentences; ``on_sentence(body)`` gets each checksum-valid one, without
    its ``$`` and ``*hh``, as ASCII text."""

    def __init__(self, counts: Counter[str], on_sentence: Callable[[str], None]) -> None:
        self.counts = counts
        self.on_sentence = on_sentence
        self._state = _GROUND
        self._bol = True  # at the beginning of a line: nothing but whitespace on it yet
        self._after_junk = False  # the line began after a newline inside junk (a binary message)
        self._buf = bytearray()  # the open sentence, after its '$'
        self._bang = False  # the open sentence began with '!'
        self._from_junk = False  # the open sentence began inside a run of junk

    def feed(self, data: bytes) -> None:
        i, n = 0, len(data)
        while i < n:
            state = self._state
            if state == _SENTENCE:
                i = self._in_sentence(data, i)
            elif state == _JUNK:
                m = _JUNK_END.search(data, i)
                if m is None:
                    return
                i = m.start() + 1
                if data[i - 1] == 0x24:
                    self._open_sentence(bang=False)
                else:
                    self._state, self._bol, self._after_junk = _GROUND, True, True
            elif state == _HEADER:
                m = _HEADER_END.search(data, i)
                if m is None:
                    return
                i = m.start()
                if data[i] == 0x0A:
                    self._state, self._bol, self._after_junk = _GROUND, True, False
                    i += 1
                else:  # binary in a comment: it was junk from here on
                    self._junk()
            else:
                i = self._in_ground(data, i)

    def flush(self) -> None:
        """End of the stream (end of a file, loss of the port): judge the open sentence; a new line starts."""
        if self._state == _SENTENCE:  # cut by the end of the stream: a sentence, however short
            self._end_sentence(ended_by_binary=False, cut=True)
        self._state, self._bol, self._after_junk = _GROUND, True, False

    # -- states ---------------------------------------------------------------------------------------
    def _in_ground(self, data: bytes, i: int) -> int:
        c = data[i]
        if c == 0x24:  # the usual case: the next sentence right away
            self._open_sentence(bang=False)
            return i + 1
        m = _NON_WHITESPACE.search(data, i)
        if m is None:
            return len(data)
        i = m.start()
        c = data[i]
        if c == 0x0A:  # newline
            if self._bol:
                self.counts["blank"] += 1  # (a blank line does not end the suspicion of binary)
            else:
                self._after_junk = False
            self._bol = True
            return i + 1
        line_start = self._bol and not self._after_junk  # a 0x0A in a binary message starts no line
        if c == 0x24:  # '$'
            self._open_sentence(bang=False)
        elif line_start and c == 0x21:  # '!'
            self._open_sentence(bang=True)
        elif line_start and c == 0x23:  # '#'
            self.counts["frames"] += 1
            self.counts["header"] += 1
            self._state, self._bol = _HEADER, False
        else:
            self._junk()
            return i  # the junk state looks at this byte again (it is no '$' or newline)
        return i + 1

    def _in_sentence(self, data: bytes, i: int) -> int:
        m = _SENTENCE_END.search(data, i)
        end = len(data) if m is None else m.start()
        room = MAX_SENTENCE - len(self._buf)
        if end - i > room:  # too long for a sentence: judge what we have, junk up to the next '$'
            self._buf += data[i : i + room]
            self._end_sentence(ended_by_binary=False)
            self._junk(continued=self._state == _JUNK)
            return i + room
        self._buf += data[i:end]
        if m is None:
            return end
        c = data[end]
        if c == 0x24:
            self._end_sentence(ended_by_binary=False)
            self._open_sentence(bang=False)
        elif c in (0x0A, 0x0D):
            self._end_sentence(ended_by_binary=False)
            self._state = _GROUND
            if c == 0x0D and data[end + 1 : end + 2] == b"\n":  # CR LF: the line is done too
                end += 1
                c = 0x0A
            if c == 0x0A:
                self._bol, self._after_junk = True, False
        else:
            self._end_sentence(ended_by_binary=True)
        return end + 1

    # -- frames ---------------------------------------------------------------------------------------
    def _open_sentence(self, *, bang: bool) -> None:
        self._from_junk = self._state == _JUNK
        self._state = _SENTENCE
        self._bol = False
        self._bang = bang
        self._buf.clear()

    def _junk(self, *, continued: bool = False) -> None:
        if not continued:
            self.counts["frames"] += 1
            self.counts["garbage"] += 1
        self._state = _JUNK
        self._bol = False

    def _end_sentence(self, *, ended_by_binary: bool, cut: bool = False) -> None:
        body = bytes(self._buf).rstrip(_WHITESPACE)
        self._buf.clear()
        self._state = _GROUND
        counts = self.counts
        text_cut = not ended_by_binary and _ADDRESS_CUT.fullmatch(body)
        if not (cut or self._bang or b"*" in body or _ADDRESS.match(body) or text_cut):  # a '$' byte of binary
            self._junk(continued=self._from_junk)
            return
        if ended_by_binary:
            self._junk()  # the binary bytes after a sentence: a run of junk of their own
        counts["frames"] += 1
        counts["sentences"] += 1
        if self._bang:
            counts["unknown"] += 1
            return
        star = body.rfind(b"*")
        if star < 0 or len(body) - star - 1 < 2:
            counts["truncated"] += 1
            return
        cs = body[star + 1 :]
        try:
            expected = int(cs, 16) if len(cs) == 2 else -1
        except ValueError:
            expected = -1
        if expected != reduce(operator.xor, body[:star], 0):
            counts["checksum"] += 1
            return
        self.on_sentence(body[:star].decode("ascii"))
