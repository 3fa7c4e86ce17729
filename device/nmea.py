"""NMEA 0183 in, one :class:`Fix` per epoch out: the sentence decoder and epoch dating of the GNSS driver.

:class:`NmeaParser` takes the sentences that :class:`~device.nmea_frame.Framer` finds in the byte stream
(resynchronised on every ``$``, checksums checked), decodes those that carry a fix (GGA, RMC, VTG, GST,
GSA, ZDA, plus GLL and GNS) from any talker (GP, GN, GL, GA, GB, BD, ...) and merges them into one fix per
epoch, an epoch being a run of sentences with the same UTC time of day. Nothing on the line is fatal:
every frame is counted by what it turned out to be.

Every fix carries a full UTC date-time. Only RMC and ZDA carry the date; a receiver often sends GGA or GLL
epochs before its first RMC (a u-blox rover at start-up). Such an epoch is *held* until a date is known,
then dated from the first dated epoch after it: the date that puts it nearest before that epoch, so a
held 23:59:59.8 followed by a first RMC at 00:00:00.0 on the 5th is the 4th. Once a date is known, later
undated epochs (a GGA-only stream) take it, plus a day where the time of day goes back by more than
12 hours (midnight passed). Where no date comes within ``hold_s`` seconds of GNSS time (a receiver set to
GGA only), or by ``flush`` (the end of a recorded log), the held epochs are dated from the host's clock at
their reception (the date nearest to it, which is right while the host clock is within 12 hours) and say
so: ``date_source == "host"``, against ``"gnss"`` for the rest. ``hold_s=None`` holds until ``flush``.

Counts (``NmeaParser.counts``) partition every frame, so they add up:
``frames = header + garbage + sentences`` and
``sentences = parsed + checksum + truncated + proprietary + unknown + malformed``.
Flags that overlap the partition: ``empty_fields``, ``demo_mode`` (quality 8 / mode S: no position unless
``accept_simulated``), ``few_sats`` (a GGA fix from fewer than 3 satellites, not a position: gpsd's rule),
``late`` (a sentence for an epoch already emitted), ``orphan`` (timeless sentences never joined to a timed
epoch), ``bad_date``, ``held`` (epochs that waited for their date), ``host_dated``, ``fixes``,
``fixes_no_position``, ``blank``, ``bytes``.

Decoding follows gpsd (``driver_nmea0183.c``) where a receiver is ambiguous, so a replay of gpsd's
regression logs agrees with gpsd's own decoding. Two decoders share the field code: a fast ``str.split``
path (default) and pynmea2's sentence grammar (``engine="pynmea2"``); tests check they agree.
"""

from __future__ import annotations

import datetime as dt
import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import pynmea2

from device import nmea_fields as fld
from device.nmea_frame import Framer

logger = logging.getLogger(__name__)

KNOTS_TO_MPS = 1852.0 / 3600.0
HOLD_S = 10.0  # seconds of GNSS time an undated epoch waits for a date before the host clock dates it
MAX_HELD = 100_000  # epochs held at most (hold_s=None): past this the host clock dates them
TALKERS = frozenset({"GP", "GN", "GL", "GA", "GB", "BD", "GQ", "GI", "QZ"})
FIX_TYPES = frozenset({"GGA", "RMC", "VTG", "GST", "GSA", "ZDA", "GLL", "GNS"})
PARTITION = ("parsed", "checksum", "truncated", "proprietary", "unknown", "malformed")
COUNT_KINDS = (
    "bytes", "frames", "blank", "header", "garbage", "sentences", *PARTITION,
    "empty_fields", "demo_mode", "few_sats", "late", "orphan", "bad_date", "held", "host_dated", "fixes",
    "fixes_no_position",
)  # fmt: skip
_DAY_US = 86_400_000_000
_MODE_QUALITY = {"A": 1, "D": 2, "P": 2, "R": 4, "F": 5, "E": 6, "M": 7, "S": 8}


# -- the record --------------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Fix:
    """One epoch: GNSS UTC time plus the host's monotonic and wall-clock receive times."""

    utc: str  # "2026-05-04T10:11:12.300Z", always with its date
    time: dt.datetime  # aware UTC
    lat: float | None
    lon: float | None
    alt: float | None  # metres above mean sea level (GGA)
    quality: int  # GGA quality: 0 none, 1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float, 6 DR, 8 simulated
    sats: int | None
    hdop: float | None
    speed_mps: float | None
    course_deg: float | None
    sigma_lat_m: float | None
    sigma_lon_m: float | None
    sigma_alt_m: float | None
    recv_mono: float  # time.monotonic() when the epoch's first sentence arrived
    recv_wall: str  # ISO 8601 UTC wall clock at the same moment
    sentences: int = 0  # sentences merged into this epoch
    tod_us: int = 0  # UTC time of day, microseconds
    date_source: str = "gnss"  # where the date came from: "gnss" (RMC/ZDA) or "host" (the host clock)

    @property
    def has_position(self) -> bool:
        return self.lat is not None and self.lon is not None

    def to_json(self) -> dict[str, Any]:
        """The keys of ``vinemap gnss replay --jsonl``."""
        return {
            "utc": self.utc,
            "lat": self.lat,
            "lon": self.lon,
            "alt": self.alt,
            "quality": self.quality,
            "sats": self.sats,
            "hdop": self.hdop,
            "speed_mps": self.speed_mps,
            "course_deg": self.course_deg,
            "sigma_lat_m": self.sigma_lat_m,
            "sigma_lon_m": self.sigma_lon_m,
            "sigma_alt_m": self.sigma_alt_m,
            "date_source": self.date_source,
        }


# -- the epoch being assembled ----------------------------------------------------------------------------
class _Epoch:
    __slots__ = (
        "tod", "date", "recv_mono", "recv_wall", "sentences", "pos_rank", "lat", "lon", "alt", "quality",
        "explicit_no_fix", "simulated", "sats", "gsa_sats", "hdop", "gsa_hdop", "speed", "vtg_speed", "course",
        "vtg_course", "sig_lat", "sig_lon", "sig_alt",
    )  # fmt: skip

    def __init__(self, tod: int | None, recv_mono: float, recv_wall: str) -> None:
        self.tod = tod
        self.date: dt.date | None = None
        self.recv_mono = recv_mono
        self.recv_wall = recv_wall
        self.sentences = 0
        self.pos_rank = 0  # 4 GGA, 3 RMC, 2 GNS, 1 GLL: the best source of the position so far
        self.lat: float | None = None
        self.lon: float | None = None
        self.alt: float | None = None
        self.quality = 0
        self.explicit_no_fix = False
        self.simulated = False
        self.sats: int | None = None
        self.gsa_sats: int | None = None
        self.hdop: float | None = None
        self.gsa_hdop: float | None = None
        self.speed: float | None = None
        self.vtg_speed: float | None = None
        self.course: float | None = None
        self.vtg_course: float | None = None
        self.sig_lat: float | None = None
        self.sig_lon: float | None = None
        self.sig_alt: float | None = None

    def position(self, rank: int, lat: float, lon: float, alt: float | None, quality: int) -> None:
        if rank >= self.pos_rank:
            self.pos_rank = rank
            self.lat, self.lon, self.quality = lat, lon, quality
            if rank == 4 or alt is not None:
                self.alt = alt

    def absorb(self, other: _Epoch) -> None:
        """Take the timeless sentences collected before this epoch's first timed one."""
        self.sentences += other.sentences
        self.recv_mono, self.recv_wall = other.recv_mono, other.recv_wall
        if other.pos_rank > self.pos_rank:
            self.position(other.pos_rank, other.lat or 0.0, other.lon or 0.0, other.alt, other.quality)
        for name in ("gsa_sats", "gsa_hdop", "vtg_speed", "vtg_course"):
            if getattr(self, name) is None:
                setattr(self, name, getattr(other, name))


Engine = Literal["fast", "pynmea2"]


class NmeaParser:
    """Bytes in, fixes out: a line framer, checksum check, sentence decoding and per-epoch merging.

    ``feed`` returns the fixes of the epochs that the new data closed; ``flush`` frames what is left
    (an unterminated last line) and closes the open epoch. Never raises on any input.
    """

    def __init__(
        self, *, engine: Engine = "fast", accept_simulated: bool = False, hold_s: float | None = HOLD_S
    ) -> None:
        if engine not in ("fast", "pynmea2"):
            raise ValueError(f"unknown NMEA engine {engine!r}")
        if hold_s is not None and not hold_s >= 0:
            raise ValueError(f"hold_s must be >= 0 or None, got {hold_s!r}")
        self.engine = engine
        self.accept_simulated = accept_simulated  # demo-mode positions are not fixes unless asked for
        self.hold_s = hold_s
        self.counts: Counter[str] = Counter({kind: 0 for kind in COUNT_KINDS})
        self._framer = Framer(self.counts, self._sentence)
        self._epoch: _Epoch | None = None
        self._pending: _Epoch | None = None  # timeless sentences waiting for a timed one
        self._held: list[_Epoch] = []  # closed epochs waiting for a date, in receive order
        self._date: dt.date | None = None  # the date of the last dated epoch
        self._date_source = "gnss"
        self._last_tod: int | None = None
        self._emitted_tod: int | None = None
        self._out: list[Fix] = []
        self._now_mono = 0.0
        self._now_wall = ""
        self._handlers: dict[str, Callable[[str, Sequence[str]], None]] = {
            "GGA": self._gga,
            "RMC": self._rmc,
            "VTG": self._vtg,
            "GST": self._gst,
            "GSA": self._gsa,
            "ZDA": self._zda,
            "GLL": self._gll,
            "GNS": self._gns,
        }

    @property
    def epoch_open(self) -> bool:
        return self._epoch is not None

    # -- input ----------------------------------------------------------------------------------------
    def feed(
        self, data: bytes | str, recv_mono: float | None = None, recv_wall: str | None = None
    ) -> list[Fix]:
        """Frame and decode ``data``; return the fixes of the epochs it completed and could date."""
        if isinstance(data, str):
            data = data.encode("latin-1", "replace")
        self._now_mono = time.monotonic() if recv_mono is None else recv_mono
        self._now_wall = wall_now() if recv_wall is None else recv_wall
        self.counts["bytes"] += len(data)
        self._framer.feed(data)
        out, self._out = self._out, []
        return out

    def flush(self) -> list[Fix]:
        """Frame the unterminated rest, emit the open epoch and any still waiting for a date (dated from
        the host clock: see the module doc) -- the end of a file, the loss of the port."""
        self._framer.flush()
        self._close_epoch()
        if self._pending is not None:
            self.counts["orphan"] += self._pending.sentences
            self._pending = None
        self._date_held_from_host()
        out, self._out = self._out, []
        return out

    def flush_epoch(self) -> list[Fix]:
        """Emit the open epoch now (the line went quiet), keeping any partial line buffered."""
        self._close_epoch()
        out, self._out = self._out, []
        return out

    # -- sentences in ---------------------------------------------------------------------------------
    def _sentence(self, text: str) -> None:
        """``text``: a checksum-valid sentence without ``$`` and ``*hh`` (from the framer): decode it."""
        counts = self.counts
        if self.engine == "fast":
            parts = text.split(",")
            address = parts[0]
            if len(parts) < 2 or "*" in text or not (address.isalnum() and address.isascii()):
                if address[:1] == "P" and len(address) >= 4 and address.isalnum():
                    counts["proprietary"] += 1
                else:
                    counts["malformed"] += 1
                return
            if address[0] == "P":
                counts["proprietary"] += 1
                return
            if len(address) != 5:
                counts["malformed"] += 1
                return
            talker, kind, data = address[:2], address[2:], parts[1:]
        else:
            try:
                msg = pynmea2.parse("$" + text)
            except pynmea2.SentenceTypeError:
                counts["unknown"] += 1
                return
            except (pynmea2.ParseError, ValueError):
                counts["malformed"] += 1
                return
            if isinstance(msg, pynmea2.ProprietarySentence):
                counts["proprietary"] += 1
                return
            if not isinstance(msg, pynmea2.TalkerSentence):
                counts["unknown"] += 1
                return
            talker, kind, data = msg.talker, msg.sentence_type, msg.data
        handler = self._handlers.get(kind)
        if handler is None or talker not in TALKERS:
            counts["unknown"] += 1
            return
        try:
            handler(talker, data)
        except (ValueError, IndexError, OverflowError) as err:
            logger.log(5, "malformed %s: %s (%s)", kind, text, err)
            counts["malformed"] += 1
            return
        counts["parsed"] += 1

    # -- epochs ---------------------------------------------------------------------------------------
    def _epoch_for(self, tod: int | None) -> _Epoch | None:
        """The epoch a sentence with ``tod`` (None: timeless) belongs to; None if it comes too late."""
        epoch = self._epoch
        if tod is None:
            if epoch is not None:
                epoch.sentences += 1
                return epoch
            if self._pending is None:
                self._pending = _Epoch(None, self._now_mono, self._now_wall)
            self._pending.sentences += 1
            return self._pending
        if epoch is not None and epoch.tod == tod:
            epoch.sentences += 1
            return epoch
        if epoch is None and tod == self._emitted_tod:
            self.counts["late"] += 1  # its epoch went out when the line was idle
            return None
        self._close_epoch()
        epoch = self._epoch = _Epoch(tod, self._now_mono, self._now_wall)
        epoch.sentences = 1
        if self._pending is not None:
            epoch.absorb(self._pending)
            self._pending = None
        return epoch

    def _close_epoch(self) -> None:
        epoch, self._epoch = self._epoch, None
        if epoch is None or epoch.tod is None:
            return
        tod = epoch.tod
        self._emitted_tod = tod
        date, source = epoch.date, "gnss"
        if date is None and self._date is not None:
            date, source = self._date, self._date_source
            if self._last_tod is not None and tod < self._last_tod - _DAY_US // 2:
                date += dt.timedelta(days=1)  # midnight passed since the last dated epoch
        if date is None:
            self._hold(epoch)
            return
        if self._held:
            self._date_held(date, tod, source)
        self._date, self._date_source, self._last_tod = date, source, tod
        self._out.append(self._fix(epoch, date, source))

    def _hold(self, epoch: _Epoch) -> None:
        """Keep an epoch that no date reached yet; past ``hold_s`` of GNSS time the host clock dates them."""
        self._held.append(epoch)
        self.counts["held"] += 1
        first = self._held[0].tod or 0
        waited_us = ((epoch.tod or 0) - first) % _DAY_US
        if len(self._held) >= MAX_HELD or (self.hold_s is not None and waited_us >= self.hold_s * 1e6):
            self._date_held_from_host()

    def _date_held(self, date: dt.date, tod: int, source: str) -> None:
        """Date the held epochs from the first dated one after them: each the date that puts it nearest
        to (normally just before) that epoch, so a hold across midnight takes the day before."""
        anchor = _at(date, tod)
        for e in self._held:
            self._out.append(self._fix(e, _nearest_day(e.tod or 0, anchor), source))
        self._held = []

    def _date_held_from_host(self) -> None:
        """No date from the receiver: date the held epochs from the host clock at the reception of the last
        (the date nearest to it), the others from that one as :meth:`_date_held` does."""
        if not self._held:
            return
        last = self._held[-1]
        host = _parse_wall(last.recv_wall) or dt.datetime.now(dt.UTC)
        tod = last.tod or 0
        date = _nearest_day(tod, host)
        self.counts["host_dated"] += len(self._held)
        self._date_held(date, tod, "host")
        self._date, self._date_source, self._last_tod = date, "host", tod

    def _fix(self, e: _Epoch, date: dt.date, source: str) -> Fix:
        tod = e.tod or 0
        ms = min((tod + 500) // 1000, 86_399_999)
        hh, rem = divmod(ms, 3_600_000)
        mm, rem = divmod(rem, 60_000)
        ss, ms3 = divmod(rem, 1000)
        has_pos = e.pos_rank > 0
        self.counts["fixes"] += 1
        if not has_pos:
            self.counts["fixes_no_position"] += 1
        return Fix(
            utc=f"{date.isoformat()}T{hh:02d}:{mm:02d}:{ss:02d}.{ms3:03d}Z",
            time=_at(date, tod),
            lat=e.lat if has_pos else None,
            lon=e.lon if has_pos else None,
            alt=e.alt if has_pos else None,
            quality=e.quality if has_pos else (8 if e.simulated else 0),
            sats=e.sats if e.sats is not None else e.gsa_sats,
            hdop=e.hdop if e.hdop is not None else e.gsa_hdop,
            speed_mps=e.speed if e.speed is not None else e.vtg_speed,
            course_deg=e.course if e.course is not None else e.vtg_course,
            sigma_lat_m=e.sig_lat,
            sigma_lon_m=e.sig_lon,
            sigma_alt_m=e.sig_alt,
            recv_mono=e.recv_mono,
            recv_wall=e.recv_wall,
            sentences=e.sentences,
            tod_us=tod,
            date_source=source,
        )

    # -- sentences ------------------------------------------------------------------------------------
    def _timed(self, field: str) -> _Epoch | None:
        tod = fld.time_of_day(field)
        if tod is None and field:
            raise ValueError(f"bad time {field!r}")
        if tod is None:
            self.counts["empty_fields"] += 1
        return self._epoch_for(tod)

    def _gga(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 9:
            raise ValueError("short GGA")
        quality = fld.integer(d[5])
        lat, lon = fld.lat(d[1], d[2]), fld.lon(d[3], d[4])
        sats, hdop, alt = fld.integer(d[6]), fld.num(d[7]), fld.num(d[8])
        epoch = self._timed(d[0])
        if epoch is None:
            return
        if sats is not None:
            epoch.sats = sats
        if hdop is not None and hdop < 99.0:  # 99.99 means unknown
            epoch.hdop = hdop
        if quality == 8:
            self.counts["demo_mode"] += 1
            epoch.simulated = True
            if not self.accept_simulated:
                return
        if lat is None or lon is None:
            if quality:
                self.counts["empty_fields"] += 1
            if quality == 0:
                epoch.explicit_no_fix = True
            return
        if not quality:
            epoch.explicit_no_fix = True
            return
        if sats is None or sats < 3:
            self.counts["few_sats"] += 1  # gpsd: fewer than 3 satellites is no fix
            return
        epoch.position(4, lat, lon, alt, quality)

    def _rmc(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 9:
            raise ValueError("short RMC")
        status = d[1]
        lat, lon = fld.lat(d[2], d[3]), fld.lon(d[4], d[5])
        speed, course = fld.num(d[6]), fld.num(d[7])
        date = fld.ddmmyy(d[8])
        mode = fld.get(d, 11)[:1]
        epoch = self._timed(d[0])
        if epoch is None:
            return
        if date is not None:
            epoch.date = date
        elif d[8]:
            self.counts["bad_date"] += 1
        if mode == "S":
            self.counts["demo_mode"] += 1
            epoch.simulated = True
            if not self.accept_simulated:
                return
        if status != "A" or mode == "N":
            return
        if speed is not None:
            epoch.speed = speed * KNOTS_TO_MPS
        if course is not None:
            epoch.course = course
        if lat is None or lon is None:
            self.counts["empty_fields"] += 1
            return
        epoch.position(3, lat, lon, None, _MODE_QUALITY.get(mode, 1))

    def _vtg(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 4:
            raise ValueError("short VTG")
        if len(d) >= 8 and d[1] == "T":  # NMEA 2.3+: value, unit pairs
            course, knots, kmh, mode = fld.num(d[0]), fld.num(d[4]), fld.num(d[6]), fld.get(d, 8)[:1]
        else:  # NMEA 2.0: course true, course magnetic, knots, km/h
            course, knots, kmh, mode = fld.num(d[0]), fld.num(d[2]), fld.num(d[3]), ""
        epoch = self._epoch_for(None)
        if epoch is None or mode in ("N", "E"):
            return
        if knots is not None:
            epoch.vtg_speed = knots * KNOTS_TO_MPS
        elif kmh is not None:
            epoch.vtg_speed = kmh / 3.6
        if course is not None:
            epoch.vtg_course = course

    def _gst(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 8:
            raise ValueError("short GST")
        sig = fld.num(d[5]), fld.num(d[6]), fld.num(d[7])
        epoch = self._timed(d[0])
        if epoch is None:
            return
        epoch.sig_lat, epoch.sig_lon, epoch.sig_alt = sig

    def _gsa(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 5:
            raise ValueError("short GSA")
        dops = d[14:17] if len(d) == 18 else d[-3:]  # NMEA 4.10 adds a system id after VDOP
        prns = d[2 : len(d) - (4 if len(d) == 18 else 3)]
        hdop = fld.num(dops[1])
        used = sum(1 for p in prns if p)
        epoch = self._epoch_for(None)
        if epoch is None:
            return
        if hdop is not None and hdop < 99.0:
            epoch.gsa_hdop = hdop
        if used:
            epoch.gsa_sats = (epoch.gsa_sats or 0) + used  # GPGSA + BDGSA of one epoch add up

    def _zda(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 4:
            raise ValueError("short ZDA")
        date = None
        if d[1] and d[2] and d[3]:
            try:
                date = dt.date(int(d[3]), int(d[2]), int(d[1]))
            except ValueError:
                self.counts["bad_date"] += 1
        epoch = self._timed(d[0])
        if epoch is not None and date is not None:
            epoch.date = date

    def _gll(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 6:
            raise ValueError("short GLL")
        lat, lon = fld.lat(d[0], d[1]), fld.lon(d[2], d[3])
        status, mode = d[5], fld.get(d, 6)[:1]
        epoch = self._timed(d[4])
        if epoch is None or status != "A" or mode == "N" or lat is None or lon is None:
            return
        if mode == "S" and not self.accept_simulated:
            epoch.simulated = True
            return
        epoch.position(1, lat, lon, None, _MODE_QUALITY.get(mode, 1))

    def _gns(self, talker: str, d: Sequence[str]) -> None:
        if len(d) < 9:
            raise ValueError("short GNS")
        lat, lon = fld.lat(d[1], d[2]), fld.lon(d[3], d[4])
        modes, sats, alt = d[5], fld.integer(d[6]), fld.num(d[8])
        epoch = self._timed(d[0])
        if epoch is None or lat is None or lon is None:
            return
        valid = [m for m in modes if m != "N"]
        if "S" in valid and not self.accept_simulated:
            epoch.simulated = True
            return
        if not valid or sats is None or sats < 3:
            return
        epoch.position(2, lat, lon, alt, max(_MODE_QUALITY.get(m, 1) for m in valid))


def parse_lines(
    lines: Iterable[bytes | str], *, engine: Engine = "fast", accept_simulated: bool = False
) -> tuple[list[Fix], dict[str, int]]:
    """Every fix of a recorded log (an iterable of lines or chunks) and the counts."""
    parser = NmeaParser(engine=engine, accept_simulated=accept_simulated)
    fixes: list[Fix] = []
    for chunk in lines:
        fixes += parser.feed(chunk, recv_mono=0.0, recv_wall="")
    fixes += parser.flush()
    return fixes, dict(parser.counts)


def _at(date: dt.date, tod_us: int) -> dt.datetime:
    return dt.datetime(date.year, date.month, date.day, tzinfo=dt.UTC) + dt.timedelta(microseconds=tod_us)


def _nearest_day(tod_us: int, near: dt.datetime) -> dt.date:
    """The date that puts the time of day ``tod_us`` nearest to ``near`` (the day before, of, or after)."""
    days = (near.date() + dt.timedelta(days=k) for k in (-1, 0, 1))
    return min(days, key=lambda d: abs(_at(d, tod_us) - near))


def _parse_wall(text: str) -> dt.datetime | None:
    """A ``recv_wall`` stamp back to a datetime; None when it is not one (a replay passes "")."""
    try:
        when = dt.datetime.fromisoformat(text)
    except ValueError:
        return None
    return when if when.tzinfo is not None else None


def utc_text(when: dt.datetime) -> str:
    """An aware datetime as ISO 8601 UTC with milliseconds: ``2026-05-04T10:11:12.300Z``."""
    return when.astimezone(dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def wall_now() -> str:
    """The host's wall clock, ISO 8601 UTC with milliseconds (record times; never for timeouts)."""
    return utc_text(dt.datetime.now(dt.UTC))
