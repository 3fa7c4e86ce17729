"""Property tests: whatever arrives on the line, the parser never raises, and its counts add up."""

from __future__ import annotations

import datetime as dt

from hypothesis import given, settings
from hypothesis import strategies as st

from device.gnss import PARTITION, Fix, NmeaParser
from sim import nmea

T0 = dt.datetime(2026, 5, 4, 10, 11, 12, 300000, tzinfo=dt.UTC)
VALID = [
    *nmea.epoch_sentences(T0, 46.78, 6.64, 435.2, quality=4, sats=14, hdop=0.7, speed_mps=1.2, course_deg=35.0,
                          sigma_lat_m=0.014, sigma_lon_m=0.015, sigma_alt_m=0.03),  # fmt: skip
    *nmea.epoch_sentences(T0 + dt.timedelta(seconds=0.1), -45.8, 170.5, 14.2, quality=1),
    "$GNGSA,A,3,13,16,21,15,10,29,27,20,,,,,1.05,0.64,0.83,1*03\r\n",
    "$GPZDA,193913.00,07,09,2018,00,00*63\r\n",
    "$GPGLL,4404.1295864,N,12118.8685453,W,213121.000,A,D*47\r\n",
    "$GPGNS,112257.00,3844.24011,N,00908.43828,W,AN,03,10.5,,,,*57\r\n",
    nmea.sentence("PUBX,00,000941.00,4404.13387,N,12118.85628,W"),
    "# a header line\r\n",
]
ALPHABET = "0123456789.,-*$ABCDEFGHNSWEPVTQZ\r\n \x00\xff"


def _check(parser: NmeaParser, fixes: list[Fix], fed: int) -> None:
    c = parser.counts
    assert c["bytes"] == fed
    assert c["frames"] == c["header"] + c["garbage"] + c["sentences"]
    assert c["sentences"] == sum(c[k] for k in PARTITION)
    assert c["fixes"] == len(fixes)
    assert c["fixes_no_position"] == sum(not f.has_position for f in fixes)
    assert all(v >= 0 for v in c.values())
    for f in fixes:
        assert (f.lat is None) == (f.lon is None)
        assert f.lat is None or (-90 <= f.lat <= 90 and -180 <= f.lon <= 180)  # type: ignore[operator]
        assert 0 <= f.tod_us < 86_400_000_000 + 1_000_000  # a leap second is allowed


def _run(chunks: list[bytes], engine: str = "fast") -> tuple[NmeaParser, list[Fix]]:
    parser = NmeaParser(engine=engine)  # type: ignore[arg-type]
    fixes: list[Fix] = []
    for chunk in chunks:
        fixes += parser.feed(chunk, recv_mono=1.0, recv_wall="w")
    fixes += parser.flush()
    return parser, fixes


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=300), max_size=8), st.sampled_from(["fast", "pynmea2"]))
def test_random_bytes_never_raise(chunks: list[bytes], engine: str) -> None:
    parser, fixes = _run(chunks, engine)
    _check(parser, fixes, sum(map(len, chunks)))


@st.composite
def mutated(draw: st.DrawFn) -> bytes:
    """Valid sentences, then edits: a character replaced, inserted or deleted, a line cut, fields emptied;
    the checksum recomputed half of the time so the damage reaches the field decoders."""
    out = []
    for line in draw(st.lists(st.sampled_from(VALID), min_size=1, max_size=12)):
        body = line.rstrip("\r\n")
        for _ in range(draw(st.integers(0, 3))):
            op = draw(st.sampled_from(["replace", "insert", "delete", "cut", "empty"]))
            i = draw(st.integers(0, max(len(body) - 1, 0)))
            ch = draw(st.sampled_from(ALPHABET))
            if op == "replace":
                body = body[:i] + ch + body[i + 1 :]
            elif op == "insert":
                body = body[:i] + ch + body[i:]
            elif op == "delete":
                body = body[:i] + body[i + 1 :]
            elif op == "cut":
                body = body[:i]
            else:
                fields = body.split(",")
                fields[i % len(fields)] = ""
                body = ",".join(fields)
        if draw(st.booleans()) and body.startswith("$") and "*" in body:
            core = body[1 : body.rfind("*")]
            body = f"${core}*{nmea.checksum(core)}"
        out.append(body + draw(st.sampled_from(["\r\n", "\n", "", "\r\n\r\n"])))
    return "".join(out).encode("latin-1")


@settings(max_examples=400, deadline=None)
@given(mutated(), st.lists(st.integers(1, 64), max_size=10), st.sampled_from(["fast", "pynmea2"]))
def test_mutated_sentences_never_raise_and_chunking_does_not_matter(
    data: bytes, cuts: list[int], engine: str
) -> None:
    whole, fixes = _run([data], engine)
    _check(whole, fixes, len(data))
    chunks, i = [], 0
    for n in cuts:
        chunks.append(data[i : i + n])
        i += n
    chunks.append(data[i:])
    split, split_fixes = _run(chunks, engine)
    assert split_fixes == fixes
    assert {k: v for k, v in split.counts.items()} == {k: v for k, v in whole.counts.items()}


@settings(max_examples=100, deadline=None)
@given(st.binary(min_size=600, max_size=3000), st.integers(1, 700))
def test_long_lines_without_newline_are_framed_the_same_however_they_arrive(noise: bytes, step: int) -> None:
    data = noise.replace(b"\n", b"") + b"".join(s.encode() for s in VALID[:4])
    whole, fixes = _run([data])
    split, split_fixes = _run([data[i : i + step] for i in range(0, len(data), step)])
    assert split_fixes == fixes and split.counts == whole.counts
    _check(whole, fixes, len(data))


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=1500), st.integers(1, 700))
def test_a_sentence_glued_after_any_binary_is_found(noise: bytes, step: int) -> None:
    """Binary bytes (a UBX message) of any content, then a sentence with no line break between: gpsd's
    lexer resynchronises on its '$', and so does ours, however the reads cut the stream."""
    data = b"\xb5\x62" + noise + "".join(VALID[:4]).encode()
    for chunks in ([data], [data[i : i + step] for i in range(0, len(data), step)]):
        parser, fixes = _run(chunks)
        assert any(f.lat is not None and abs(f.lat - 46.78) < 1e-6 for f in fixes), fixes
        assert parser.counts["parsed"] >= 4


def test_valid_sentences_all_parse() -> None:
    data = "".join(VALID).encode()
    parser, fixes = _run([data])
    c = parser.counts
    assert c["checksum"] == c["malformed"] == c["truncated"] == c["garbage"] == 0
    assert c["header"] == 1 and c["proprietary"] == 1
    assert c["parsed"] == len(VALID) - 2
