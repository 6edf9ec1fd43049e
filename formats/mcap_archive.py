"""MCAP archives of rotor recordings: writer and CRC-validating, salvaging reader.

An archive (layout in ``docs/mcap.md``) holds, besides MCAP's own header and summary:

- metadata ``tedas_header`` (the recording's full JSON header), ``tedas_damage`` (the
  source recording's damage report) and ``hhcctl_archive`` (layout: channel ids, topics,
  revolution count), each with a ``crc32`` entry over its ``json`` value, because MCAP
  metadata records carry no CRC of their own;
- one protobuf message per revolution on ``/balance/revolution`` (``hhcctl.Revolution``:
  rev_index, t_pulse_ns, period_ns, status and per channel the physical values as packed
  float32 and the raw ADC counts as packed sint32, so a reader gets the counts back
  bit for bit);
- one JSON message per revolution on ``/balance/harmonics`` (``hhcctl.Harmonics``, a flat
  object of scalar coefficients ``Z1_1c``, ``Z1_1s``, ``Z1_1amp``, ...) for Foxglove's
  Plot panel.

Both messages of a revolution are logged and published at its 1/rev pulse time
(``start_utc + t_pulse_ns``, ns since the Unix epoch). Chunks are zstd, lz4 or
uncompressed, with chunk CRCs, data-section CRC and summary CRC on.

The reader walks the file record by record with the mcap library's record parsers and
validates every chunk's CRC (``mcap.stream_reader.breakup_chunk(validate_crc=True)``;
the library skips that check by default and would hand back corrupted samples). A chunk
that fails is skipped and counted, never returned; a damaged record header is passed by
resynchronising on the next chunk that passes its CRC; an archive cut short (no footer)
gives every complete chunk before the cut and is reported truncated.
"""

from __future__ import annotations

import dataclasses
import json
import mmap
import os
import re
import struct
import tempfile
import zlib
from dataclasses import dataclass
from datetime import datetime, timezone
from io import BytesIO
from pathlib import Path

import numpy as np

from hhcctl import __version__
from hhcctl.errors import FormatError, InputError
from hhcctl.formats.protobuf_wire import (
    FieldSpec,
    MessageSpec,
    WireError,
    decode_varints,
    encode_varints,
    field_bytes,
    field_packed_float32,
    field_packed_varints,
    field_string,
    field_varint,
    file_descriptor_set,
    iter_fields,
    unzigzag32,
    zigzag32,
)
from hhcctl.formats.recording import ArraySource, DamageReport, Recording, open_recording

__all__ = [
    "write_mcap",
    "read_mcap",
    "McapWriteResult",
    "TOPIC_REVOLUTION",
    "TOPIC_HARMONICS",
    "SCHEMA_REVOLUTION",
    "SCHEMA_HARMONICS",
    "META_HEADER",
    "META_DAMAGE",
    "META_ARCHIVE",
    "DEFAULT_HARMONICS",
    "DEFAULT_CHUNK_SIZE",
    "revolution_descriptor_set",
    "harmonics_json_schema",
    "harmonic_keys",
]

MAGIC = b"\x89MCAP0\r\n"
TOPIC_REVOLUTION = "/balance/revolution"
TOPIC_HARMONICS = "/balance/harmonics"
SCHEMA_REVOLUTION = "hhcctl.Revolution"
SCHEMA_HARMONICS = "hhcctl.Harmonics"
META_HEADER = "tedas_header"
META_DAMAGE = "tedas_damage"
META_ARCHIVE = "hhcctl_archive"
ARCHIVE_FORMAT = "hhcctl-mcap"
ARCHIVE_VERSION = 1
#: Harmonic orders written to ``/balance/harmonics`` by default.
DEFAULT_HARMONICS = tuple(range(0, 9))
#: Uncompressed bytes per chunk (MCAP's own default): a damaged chunk costs a few revolutions.
DEFAULT_CHUNK_SIZE = 1 << 20
#: Bytes of int16 counts converted per batch while writing (bounds the writer's memory).
_WRITE_BATCH_BYTES = 8 << 20

_REC_HEAD = struct.Struct("<BQ")  # opcode, record length
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
_OP_CHUNK, _OP_MESSAGE_INDEX, _OP_DATA_END, _OP_METADATA = 0x06, 0x07, 0x0F, 0x0C
_KNOWN_OPCODES = frozenset(range(0x01, 0x10))

# hhcctl.Revolution / hhcctl.ChannelSamples field numbers (docs/mcap.md).
_F_REV_INDEX, _F_T_PULSE, _F_PERIOD, _F_STATUS, _F_SPR, _F_AZIMUTH, _F_CHANNELS = 1, 2, 3, 4, 5, 6, 7
_F_CH_NAME, _F_CH_UNIT, _F_CH_VALUES, _F_CH_COUNTS = 1, 2, 3, 4


# ------------------------------------------------------------------------------------
# schemas
# ------------------------------------------------------------------------------------
def revolution_descriptor_set() -> bytes:
    """The serialized ``FileDescriptorSet`` of ``hhcctl.Revolution`` (MCAP schema data).

    Equivalent ``.proto``::

        syntax = "proto3";
        package hhcctl;
        message ChannelSamples {
          string name = 1;              // channel name, e.g. "Z1"
          string unit = 2;              // physical unit of values, e.g. "N"
          repeated float values = 3;    // counts * scale + offset, one per sample
          repeated sint32 counts = 4;   // raw int16 ADC counts, one per sample
        }
        message Revolution {
          uint32 rev_index = 1;         // DAQ revolution counter
          uint64 t_pulse_ns = 2;        // 1/rev pulse, ns after start_utc
          uint32 period_ns = 3;         // revolution period, ns
          uint32 status = 4;            // status bits (tedas-like-format.md)
          uint32 samples_per_rev = 5;   // S
          repeated float azimuth_deg = 6;  // psi_j = 360 j / S, for a plot x axis
          repeated ChannelSamples channels = 7;  // header channel order
        }
    """
    channel = MessageSpec("ChannelSamples", (
        FieldSpec("name", _F_CH_NAME, "string"),
        FieldSpec("unit", _F_CH_UNIT, "string"),
        FieldSpec("values", _F_CH_VALUES, "float", repeated=True),
        FieldSpec("counts", _F_CH_COUNTS, "sint32", repeated=True),
    ))
    revolution = MessageSpec("Revolution", (
        FieldSpec("rev_index", _F_REV_INDEX, "uint32"),
        FieldSpec("t_pulse_ns", _F_T_PULSE, "uint64"),
        FieldSpec("period_ns", _F_PERIOD, "uint32"),
        FieldSpec("status", _F_STATUS, "uint32"),
        FieldSpec("samples_per_rev", _F_SPR, "uint32"),
        FieldSpec("azimuth_deg", _F_AZIMUTH, "float", repeated=True),
        FieldSpec("channels", _F_CHANNELS, ".hhcctl.ChannelSamples", repeated=True),
    ))
    return file_descriptor_set("hhcctl/revolution.proto", "hhcctl", [channel, revolution])


def _signals_for_harmonics(rec: Recording) -> tuple[list[str], list]:
    """Channel names, then hub loads from the calibration (if any) not named like a channel."""
    names = rec.channel_names
    loads = []
    try:
        cal = rec.calibration
    except FormatError:
        cal = None  # a broken calibration is archived as written, without hub loads
    if cal is not None:
        loads = [(l, i) for i, l in enumerate(cal[0]) if l not in names]
    return names, loads


def harmonic_keys(signals, harmonics) -> list[str]:
    """Keys of the coefficient fields of a harmonics message, in message order.

    ``SIG_0`` is the mean; for n >= 1 ``SIG_nc``, ``SIG_ns`` and ``SIG_namp``
    (conventions.md: x_nc, x_ns and A_n = hypot(x_nc, x_ns)).
    """
    out = []
    for sig in signals:
        for n in harmonics:
            if n == 0:
                out.append(f"{sig}_0")
            else:
                out += [f"{sig}_{n}c", f"{sig}_{n}s", f"{sig}_{n}amp"]
    return out


_HARM_META_KEYS = ("rev_index", "t_pulse_ns", "period_ns", "status", "overrange", "rotor_hz")


def harmonics_json_schema(signals, units: dict, harmonics) -> bytes:
    """JSON Schema of ``hhcctl.Harmonics`` for the given signals and orders."""
    props = {
        "rev_index": {"type": "integer", "description": "DAQ revolution counter"},
        "t_pulse_ns": {"type": "integer", "description": "1/rev pulse, ns after start_utc"},
        "period_ns": {"type": "integer", "description": "revolution period, ns"},
        "status": {"type": "integer", "description": "status bits"},
        "overrange": {"type": "integer",
                      "description": "channels with a saturated sample in this revolution"},
        "rotor_hz": {"type": "number", "description": "rotor frequency 1e9 / period_ns, Hz"},
    }
    for sig in signals:
        unit = units.get(sig, "")
        for n in harmonics:
            if n == 0:
                props[f"{sig}_0"] = {"type": "number", "description": f"{sig} mean, {unit}"}
                continue
            props[f"{sig}_{n}c"] = {"type": "number",
                                    "description": f"{sig} {n}/rev cosine coefficient, {unit}"}
            props[f"{sig}_{n}s"] = {"type": "number",
                                    "description": f"{sig} {n}/rev sine coefficient, {unit}"}
            props[f"{sig}_{n}amp"] = {"type": "number",
                                      "description": f"{sig} {n}/rev amplitude, {unit}"}
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema",
              "title": SCHEMA_HARMONICS, "type": "object", "properties": props}
    return json.dumps(schema, separators=(",", ":")).encode("utf-8")


# ------------------------------------------------------------------------------------
# metadata with their own CRC
# ------------------------------------------------------------------------------------
def _signed(obj) -> dict:
    text = json.dumps(obj, ensure_ascii=False, separators=(",", ":"))
    return {"json": text, "crc32": f"{zlib.crc32(text.encode('utf-8')):08x}"}


def _unsigned(name: str, entry: dict, path: str):
    text = entry.get("json")
    if not isinstance(text, str):
        raise FormatError(f"metadata {name!r} has no 'json' entry", path, fault="metadata")
    crc = entry.get("crc32")
    if crc is not None and crc != f"{zlib.crc32(text.encode('utf-8')):08x}":
        raise FormatError(f"metadata {name!r} fails its CRC-32 (stored {crc})", path,
                          fault="metadata_crc")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"metadata {name!r} is not valid JSON ({exc.msg} at {exc.pos})",
                          path, fault="metadata") from None


_ISO = re.compile(r"^(\d{4})-(\d\d)-(\d\d)[T ](\d\d):(\d\d):(\d\d)(?:[.,](\d{1,9}))?"
                  r"(Z|[+-]\d\d:?\d\d)?$")


def _epoch_ns(start_utc: str) -> int | None:
    """``start_utc`` in ns since the Unix epoch (ns precision), or None if unparseable."""
    m = _ISO.match(start_utc.strip()) if isinstance(start_utc, str) else None
    if not m:
        return None
    y, mo, d, h, mi, s, frac, tz = m.groups()
    try:
        dt = datetime(int(y), int(mo), int(d), int(h), int(mi), int(s), tzinfo=timezone.utc)
    except ValueError:
        return None
    ns = (int(dt.timestamp()) * 10**9) + (int(frac.ljust(9, "0")) if frac else 0)
    if tz and tz != "Z":
        sign = 1 if tz[0] == "+" else -1
        hh, mm = int(tz[1:3]), int(tz[-2:])
        ns -= sign * (hh * 3600 + mm * 60) * 10**9
    return ns if ns >= 0 else None


# ------------------------------------------------------------------------------------
# writing
# ------------------------------------------------------------------------------------
@dataclass
class McapWriteResult:
    """What :func:`write_mcap` wrote.

    Attributes
    ----------
    path : str
        The archive.
    source : str
        The recording it was made from.
    revolutions : int
        Revolutions written (one protobuf and one JSON message each).
    messages : int
        Messages written.
    chunks : int
        MCAP chunks written.
    compression : str
        ``"zstd"``, ``"lz4"`` or ``"none"``.
    harmonics : list of int
        Orders on the harmonics topic.
    bytes_written : int
        Size of the archive, bytes.
    source_bytes : int
        Size of the source file, bytes (0 when it was not read from a file).
    time_base_ns : int
        ``start_utc`` in ns since the Unix epoch; 0 when start_utc could not be parsed
        (log times are then ns after start_utc).
    """

    path: str
    source: str
    revolutions: int
    messages: int
    chunks: int
    compression: str
    harmonics: list
    bytes_written: int
    source_bytes: int
    time_base_ns: int

    @property
    def ratio(self) -> float:
        """Archive size over source size (nan without a source file)."""
        return self.bytes_written / self.source_bytes if self.source_bytes else float("nan")


def _compression_type(compression: str):
    from mcap.writer import CompressionType

    table = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
             "none": CompressionType.NONE}
    if compression not in table:
        raise InputError(f"unknown compression {compression!r} (use zstd, lz4 or none)")
    if compression == "lz4":
        try:
            import lz4.frame  # noqa: F401
        except ImportError:
            raise InputError("lz4 compression needs the lz4 package (pip install lz4)") from None
    return table[compression]


def _counts_from_values(values: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
    """ADC counts recovered from float32 physical values, ``rint((v - offset) / scale)``.

    ``values`` has shape ``(..., C, S)``; scale and offset have shape (C,). Writer and
    reader run this same IEEE computation, so where the writer found it exact the reader
    gets the counts back bit for bit.
    """
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        v = values.astype(np.float64)
        v -= offset[:, None]
        v /= scale[:, None]
        return np.rint(v)


def _revolution_messages(counts: np.ndarray, rev_index, t_pulse, period, status,
                         scale, offset, channel_heads, azimuth_field) -> list[bytes]:
    """Encode R revolutions as ``hhcctl.Revolution`` messages (one vectorised pass per batch).

    The counts field of a channel is written only where the float32 values do not give
    the counts back exactly (:func:`_counts_from_values`), so the archive is lossless
    without storing every sample twice.
    """
    R, S, C = counts.shape
    by_channel = np.ascontiguousarray(counts.transpose(0, 2, 1))  # (R, C, S)
    values = (by_channel * scale[None, :, None] + offset[None, :, None]).astype("<f4")
    exact = (_counts_from_values(values, scale, offset) == by_channel).all(axis=2)  # (R, C)
    vbytes = values.tobytes()
    vb = 4 * S
    need = np.flatnonzero(~exact.ravel())
    cseg = {}
    if need.size:
        data, nbytes = encode_varints(zigzag32(by_channel.reshape(R * C, S)[need]))
        ends = np.cumsum(nbytes.reshape(need.size, S).sum(axis=1))
        starts = ends - nbytes.reshape(need.size, S).sum(axis=1)
        cbytes = data.tobytes()
        cseg = {int(k): cbytes[a:b] for k, a, b in zip(need, starts.tolist(), ends.tolist())}
    out = []
    k = 0
    for r in range(R):
        # proto3 canonical form: scalars in field order, zero values omitted.
        parts = []
        for num, val in ((_F_REV_INDEX, rev_index[r]), (_F_T_PULSE, t_pulse[r]),
                         (_F_PERIOD, period[r]), (_F_STATUS, status[r]), (_F_SPR, S)):
            if val:
                parts.append(field_varint(num, int(val)))
        parts.append(azimuth_field)
        for c in range(C):
            sub = channel_heads[c] + field_bytes(_F_CH_VALUES, vbytes[k * vb:(k + 1) * vb])
            if k in cseg:
                sub += field_packed_varints(_F_CH_COUNTS, cseg[k])
            parts.append(field_bytes(_F_CHANNELS, sub))
            k += 1
        out.append(b"".join(parts))
    return out


def _harmonic_messages(counts, rec, orders, keys, loads, rev_index, t_pulse, period,
                       status) -> list[bytes]:
    """Encode R revolutions' coefficients as flat JSON objects (analysis scaling)."""
    from hhcctl.pipelines.harmonics import block_coefficients

    scale, offset = rec.scale, rec.offset
    c, s = block_coefficients(counts.astype(np.float64), orders)  # (R, K, C)
    c *= scale
    s *= scale
    zero = np.asarray(orders) == 0
    c[:, zero, :] += offset
    if loads:
        cal_loads, trans, C = rec.calibration
        tidx = [rec.channel_names.index(t) for t in trans]
        rows = C[[i for _, i in loads]]  # (L, T)
        c = np.concatenate([c, c[:, :, tidx] @ rows.T], axis=2)
        s = np.concatenate([s, s[:, :, tidx] @ rows.T], axis=2)
    R, K, N = c.shape
    # Row layout per signal and order: n = 0 -> [c]; n >= 1 -> [c, s, amp] (harmonic_keys).
    cols = []
    for i in range(N):
        for k in range(K):
            if zero[k]:
                cols.append(c[:, k, i][:, None])
            else:
                cols.append(np.stack([c[:, k, i], s[:, k, i], np.hypot(c[:, k, i], s[:, k, i])],
                                     axis=1))
    table = np.concatenate(cols, axis=1)
    over = ((counts == -32768) | (counts == 32767)).any(axis=1).sum(axis=1)
    hz = np.where(period > 0, 1e9 / np.maximum(period, 1), 0.0)
    out = []
    for r in range(R):
        doc = {"rev_index": int(rev_index[r]), "t_pulse_ns": int(t_pulse[r]),
               "period_ns": int(period[r]), "status": int(status[r]),
               "overrange": int(over[r]), "rotor_hz": float(hz[r])}
        doc.update(zip(keys, table[r].tolist()))
        out.append(json.dumps(doc, separators=(",", ":"), allow_nan=False).encode("utf-8"))
    return out


def write_mcap(recording_or_path, out_path, *, compression: str = "zstd",
               harmonics=DEFAULT_HARMONICS, chunk_size: int = DEFAULT_CHUNK_SIZE) -> McapWriteResult:
    """Write a recording as an MCAP archive (atomically: temporary file, then rename).

    Parameters
    ----------
    recording_or_path : Recording, str or Path
        A recording, or a ``.tdx`` / ``.mcap`` file to read.
    out_path : str or Path
        The archive to write.
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    harmonics : str or sequence of int
        Orders on ``/balance/harmonics`` (``"0-8"``, ``(1, 4)``); 0..8 by default.
    chunk_size : int
        Uncompressed bytes per chunk, approximately (bytes).

    Returns
    -------
    McapWriteResult

    Raises
    ------
    InputError, FormatError
        Unreadable source, bad option, a harmonic at or above Nyquist.
    """
    from mcap.writer import Writer

    from hhcctl.pipelines.harmonics import parse_harmonics

    rec = (recording_or_path if isinstance(recording_or_path, Recording)
           else open_recording(recording_or_path))
    ctype = _compression_type(compression)
    if not isinstance(chunk_size, int) or isinstance(chunk_size, bool) or chunk_size < 1024:
        raise InputError(f"chunk_size must be an integer of at least 1024 bytes, got {chunk_size!r}")
    S, C = rec.samples_per_rev, len(rec.channels)
    orders = parse_harmonics(harmonics, S)
    names, loads = _signals_for_harmonics(rec)
    signals = names + [l for l, _ in loads]
    units = {ch.name: ch.unit for ch in rec.channels}
    units.update({l: ("N" if l.startswith("F") else "N*m") for l, _ in loads})
    keys = harmonic_keys(signals, orders)

    base = _epoch_ns(rec.start_utc)
    time_base = base if base is not None else 0
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{out.name}.", suffix=".part", dir=out.parent)
    messages = 0
    try:
        with os.fdopen(fd, "wb") as f:
            w = Writer(f, chunk_size=chunk_size, compression=ctype, enable_crcs=True,
                       enable_data_crcs=True)
            w.start(profile="", library=f"hhcctl {__version__}")
            rev_schema = w.register_schema(SCHEMA_REVOLUTION, "protobuf",
                                           revolution_descriptor_set())
            rev_ch = w.register_channel(TOPIC_REVOLUTION, "protobuf", rev_schema)
            harm_schema = w.register_schema(SCHEMA_HARMONICS, "jsonschema",
                                            harmonics_json_schema(signals, units, orders))
            harm_ch = w.register_channel(TOPIC_HARMONICS, "json", harm_schema)
            w.add_metadata(META_HEADER, _signed(rec.header))
            w.add_metadata(META_DAMAGE, _signed(dataclasses.asdict(rec.damage)))
            w.add_metadata(META_ARCHIVE, _signed({
                "format": ARCHIVE_FORMAT, "version": ARCHIVE_VERSION,
                "revolutions": rec.n_revolutions, "samples_per_rev": S,
                "channels": names, "harmonics": orders,
                "revolution_topic": TOPIC_REVOLUTION, "revolution_channel_id": rev_ch,
                "harmonics_topic": TOPIC_HARMONICS, "harmonics_channel_id": harm_ch,
                "time_base_ns": time_base, "time_base_known": base is not None,
                "source": rec.path, "writer": f"hhcctl {__version__}",
            }))

            scale = rec.scale
            offset = rec.offset
            # Empty strings are omitted, as proto3 serializers do (canonical bytes).
            heads = [field_string(_F_CH_NAME, ch.name)
                     + (field_string(_F_CH_UNIT, ch.unit) if ch.unit else b"")
                     for ch in rec.channels]
            azimuth = field_packed_float32(_F_AZIMUTH, 360.0 * np.arange(S) / S)
            per_batch = max(1, _WRITE_BATCH_BYTES // (2 * S * C))
            for pos, counts in rec.iter_chunks(per_batch):
                ri = rec.rev_index[pos]
                tp = rec.t_pulse_ns[pos]
                pe = rec.period_ns[pos]
                st = rec.status[pos]
                revs = _revolution_messages(counts, ri, tp, pe, st, scale, offset, heads,
                                            azimuth)
                harms = _harmonic_messages(counts, rec, orders, keys, loads, ri, tp, pe, st)
                times = (np.uint64(time_base) + tp.astype(np.uint64)).tolist()
                seqs = ri.tolist()
                for t, seq, rb, hb in zip(times, seqs, revs, harms):
                    w.add_message(rev_ch, log_time=t, data=rb, publish_time=t,
                                  sequence=seq & 0xFFFFFFFF)
                    w.add_message(harm_ch, log_time=t, data=hb, publish_time=t,
                                  sequence=seq & 0xFFFFFFFF)
                messages += 2 * len(revs)
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, out)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    size = out.stat().st_size
    src_bytes = 0
    try:
        src_bytes = os.path.getsize(rec.path)
    except (OSError, TypeError):
        pass
    return McapWriteResult(path=str(out), source=rec.path, revolutions=rec.n_revolutions,
                           messages=messages, chunks=_count_chunks(out),
                           compression=compression, harmonics=orders, bytes_written=size,
                           source_bytes=src_bytes, time_base_ns=time_base)


def _count_chunks(path: Path) -> int:
    """Chunk records in a freshly written archive (a walk over record headers only)."""
    n = 0
    with open(path, "rb") as f:
        f.seek(len(MAGIC))
        while True:
            head = f.read(_REC_HEAD.size)
            if len(head) < _REC_HEAD.size:
                return n
            op, length = _REC_HEAD.unpack(head)
            if op == _OP_CHUNK:
                n += 1
            if op == _OP_FOOTER:
                return n
            f.seek(length, os.SEEK_CUR)


# ------------------------------------------------------------------------------------
# reading
# ------------------------------------------------------------------------------------
class _Walk:
    """What a record-by-record walk over an archive found."""

    def __init__(self):
        self.metadata: dict[str, dict] = {}
        self.bad_metadata = 0
        self.messages: list = []          # mcap Message records from intact chunks
        self.channels: list = []          # mcap Channel records from intact chunks
        self.damage_sites: list[int] = []  # len(messages) when a damaged region was met
        self.damaged_records = 0
        self.lost_regions = 0
        self.lost_bytes = 0
        self.truncated = False
        self.truncated_bytes = 0
        self.footer = False
        self.data_crc_ok: bool | None = None
        self.summary_crc_ok: bool | None = None
        self._damage_end = -1

    def damage(self, start: int, stop: int) -> None:
        """Count the bytes start..stop as lost; a region that continues the last one
        (a damaged chunk whose wrong length led into garbage) is the same damage."""
        if start != self._damage_end:
            self.damaged_records += 1
            self.lost_regions += 1
            self.damage_sites.append(len(self.messages))
        self.lost_bytes += stop - start
        self._damage_end = stop


def _parse(cls, body):
    from mcap.data_stream import ReadDataStream

    return cls.read(ReadDataStream(BytesIO(body)))


class _MissingCodec(Exception):
    """A chunk's compression library is not installed."""


def _chunk_records(mm, pos: int, length: int):
    """The records of the chunk at ``pos`` if it parses and passes its CRC, else None."""
    from mcap.exceptions import UnsupportedCompressionError
    from mcap.records import Chunk
    from mcap.stream_reader import breakup_chunk

    body = mm[pos + _REC_HEAD.size:pos + _REC_HEAD.size + length]
    try:
        chunk = _parse(Chunk, body)
        if 8 + 8 + 8 + 4 + 4 + len(chunk.compression) + 8 + len(chunk.data) != length:
            return None
        if chunk.compression not in ("", "zstd", "lz4"):
            return None
        return breakup_chunk(chunk, validate_crc=True)
    except UnsupportedCompressionError as exc:
        # Not damage: this installation cannot decompress the archive at all.
        raise _MissingCodec(str(exc)) from None
    except Exception:  # noqa: BLE001 - corrupt bytes raise anything: zstd, lz4, struct, CRC
        return None


def _resync(mm, size: int, start: int):
    """Offset of the next record a walk can resume at after damage, or None.

    A resume point is a chunk whose lengths are consistent and which passes its CRC, a
    DataEnd record followed by a known record, or the footer that ends the file.
    """
    data_end = b"\x0f" + struct.pack("<Q", 4)
    footer = b"\x02" + struct.pack("<Q", 20)
    pos = start
    while pos < size:
        hits = [h for h in (mm.find(b"\x06", pos), mm.find(data_end, pos),
                            mm.find(footer, pos)) if h >= 0]
        if not hits:
            return None
        p = min(hits)
        op = mm[p]
        if op == _OP_DATA_END and mm[p:p + 9] == data_end:
            if p + 13 < size and mm[p + 13] in _KNOWN_OPCODES:
                return p
        elif op == _OP_FOOTER and mm[p:p + 9] == footer:
            if p + 29 + len(MAGIC) == size and mm[p + 29:] == MAGIC:
                return p
        elif op == _OP_CHUNK and p + _REC_HEAD.size <= size:
            _, length = _REC_HEAD.unpack_from(mm, p)
            if (40 <= length <= size - p - _REC_HEAD.size
                    and _chunk_records(mm, p, length) is not None):
                return p
        pos = p + 1
    return None


def _walk(mm, size: int, path: str) -> _Walk:
    from mcap.records import Channel, DataEnd, Footer, Message, Metadata

    wk = _Walk()
    pos = len(MAGIC)
    while True:
        if pos == size:
            wk.truncated = not wk.footer
            break
        if pos + _REC_HEAD.size > size:
            wk.truncated, wk.truncated_bytes = True, size - pos
            break
        op, length = _REC_HEAD.unpack_from(mm, pos)
        end = pos + _REC_HEAD.size + length
        if op not in _KNOWN_OPCODES or end > size:
            resume = _resync(mm, size, pos + 1)
            if resume is None and op in _KNOWN_OPCODES:
                # A record that runs past the end of the file: the archive was cut short.
                wk.truncated, wk.truncated_bytes = True, size - pos
                break
            stop = size if resume is None else resume
            wk.damage(pos, stop)
            if resume is None:
                wk.truncated = True  # no footer was reached
                break
            pos = resume
            continue
        body = mm[pos + _REC_HEAD.size:end]
        if op == _OP_CHUNK:
            records = _chunk_records(mm, pos, length)
            if records is None:
                wk.damage(pos, end)
            else:
                wk.messages.extend(r for r in records if isinstance(r, Message))
                wk.channels.extend(r for r in records if isinstance(r, Channel))
        elif op == _OP_METADATA:
            try:
                md = _parse(Metadata, body)
                wk.metadata.setdefault(md.name, md.metadata)
            except Exception:  # noqa: BLE001 - a damaged metadata record
                wk.bad_metadata += 1
        elif op == _OP_DATA_END:
            try:
                stored = _parse(DataEnd, body).data_section_crc
            except Exception:  # noqa: BLE001
                stored = None
            if stored:
                wk.data_crc_ok = zlib.crc32(memoryview(mm)[:pos]) == stored
        elif op == _OP_FOOTER:
            try:
                footer = _parse(Footer, body)
            except Exception:  # noqa: BLE001
                footer = None
            if footer is not None and footer.summary_crc:
                a = footer.summary_start or pos
                wk.summary_crc_ok = zlib.crc32(memoryview(mm)[a:pos + 25]) == footer.summary_crc
            wk.footer = True
            tail = size - end
            if tail < len(MAGIC) or mm[end:end + len(MAGIC)] != MAGIC:
                wk.truncated, wk.truncated_bytes = True, tail
            break
        pos = end
    return wk


def _decode_revolutions(msgs, S: int, channels, path: str):
    """Per-revolution arrays and (R, S, C) int16 counts from ``hhcctl.Revolution`` messages."""
    names = [c.name for c in channels]
    scale = np.array([c.scale for c in channels], dtype=float)
    offset = np.array([c.offset for c in channels], dtype=float)
    R, C = len(msgs), len(names)
    heads = np.zeros((R, 4), dtype=np.uint64)
    counts = np.empty((R, S, C), dtype=np.int16)
    batch = max(1, (4 << 20) // (S * C))  # revolutions per vectorised step (bounds memory)
    for b0 in range(0, R, batch):
        rows = msgs[b0:b0 + batch]
        values, stored = [], {}
        for r, m in enumerate(rows, start=b0):
            try:
                got = []
                for num, wt, val in iter_fields(m.data):
                    if num in (_F_REV_INDEX, _F_T_PULSE, _F_PERIOD, _F_STATUS) and wt == 0:
                        heads[r, num - 1] = val
                    elif num == _F_SPR and wt == 0 and val != S:
                        raise WireError(f"samples_per_rev {val}, header says {S}")
                    elif num == _F_CHANNELS and wt == 2:
                        name, vals = None, None
                        for n2, w2, v2 in iter_fields(val):
                            if n2 == _F_CH_NAME and w2 == 2:
                                name = bytes(v2).decode("utf-8")
                            elif n2 == _F_CH_VALUES and w2 == 2:
                                vals = v2
                            elif n2 == _F_CH_COUNTS and w2 == 2:
                                stored[(r - b0) * C + len(got)] = v2
                        if vals is None or len(vals) != 4 * S:
                            raise WireError(f"channel {name!r} holds "
                                            f"{0 if vals is None else len(vals) // 4} values, "
                                            f"expected {S}")
                        got.append(name)
                        values.append(vals)
                if got != names:
                    raise WireError(f"channels {got} differ from the header's {names}")
            except (WireError, UnicodeDecodeError) as exc:
                raise FormatError(f"revolution message {r} (log_time {m.log_time}) does not "
                                  f"decode: {exc}", path, fault="message") from None
        n = len(rows)
        v32 = np.frombuffer(b"".join(values), dtype="<f4").reshape(n, C, S)
        rec = _counts_from_values(v32, scale, offset).reshape(n * C, S)
        for k, payload in stored.items():
            try:
                c = unzigzag32(decode_varints(payload))
            except WireError as exc:
                raise FormatError(f"revolution message {b0 + k // C}, channel "
                                  f"{names[k % C]}: {exc}", path, fault="message") from None
            if c.size != S:
                raise FormatError(f"revolution message {b0 + k // C}, channel {names[k % C]}: "
                                  f"counts hold {c.size} values, expected {S}", path,
                                  fault="message")
            rec[k] = c
        if not np.isfinite(rec).all() or rec.min() < -32768 or rec.max() > 32767:
            raise FormatError(f"revolution messages {b0}..{b0 + n - 1}: samples outside the "
                              "int16 count range", path, fault="message")
        counts[b0:b0 + n] = rec.reshape(n, C, S).transpose(0, 2, 1)
    return heads, counts


def read_mcap(path) -> Recording:
    """Read an hhcctl MCAP archive with every CRC checked, salvaging what is intact.

    Parameters
    ----------
    path : str or Path
        The archive.

    Returns
    -------
    Recording
        Header from the ``tedas_header`` metadata, the revolutions of every chunk that
        passed its CRC (counts in memory, :class:`ArraySource`), over-range computed from
        the counts, and a :class:`DamageReport` that adds what the archive lost (damaged
        records, bytes, revolutions, truncation) to the source recording's own report.

    Raises
    ------
    InputError
        The file does not exist or cannot be read.
    FormatError
        Not an MCAP file, no (or a damaged) ``tedas_header`` metadata, or messages that do
        not follow the archive's schema.
    """
    from hhcctl.formats.tedas import parse_channels, validate_header

    path = str(path)
    try:
        size = os.path.getsize(path)
        f = open(path, "rb")
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except IsADirectoryError:
        raise InputError("is a directory, not a recording", path) from None
    except PermissionError:
        raise InputError("permission denied", path) from None
    with f:
        if size == 0:
            raise FormatError("empty file", path, fault="empty")
        magic = f.read(len(MAGIC))
        if magic != MAGIC:
            if MAGIC.startswith(magic):
                raise FormatError("file ends inside the MCAP magic", path, fault="magic")
            raise FormatError(f"not an MCAP file (magic {magic!r}, expected {MAGIC!r})", path,
                              fault="magic")
        with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
            try:
                wk = _walk(mm, size, path)
            except _MissingCodec as exc:
                raise InputError(f"cannot read the archive's chunks: {exc} (pip install "
                                 "lz4 / zstandard)", path) from None

    if META_HEADER not in wk.metadata:
        if wk.bad_metadata:
            why = f"{wk.bad_metadata} metadata record(s) are damaged"
        elif wk.truncated and not wk.metadata and not wk.messages:
            why = f"the archive ends at byte {size} before it"
        else:
            why = "not an hhcctl recording archive"
        raise FormatError(f"no {META_HEADER!r} metadata ({why})", path, fault="no_header")
    header = _unsigned(META_HEADER, wk.metadata[META_HEADER], path)
    validate_header(header, path)
    # Layout and source damage only refine the reading: if damaged, count it and go on.
    bad_optional = 0
    optional = {}
    for name in (META_ARCHIVE, META_DAMAGE):
        if name in wk.metadata:
            try:
                value = _unsigned(name, wk.metadata[name], path)
            except FormatError:
                value, bad_optional = None, bad_optional + 1
            optional[name] = value if isinstance(value, dict) else {}
    layout = optional.get(META_ARCHIVE, {})
    source_damage = optional.get(META_DAMAGE, {})

    S = int(header["samples_per_rev"])
    channels = parse_channels(header)
    names = [c.name for c in channels]
    rev_id = layout.get("revolution_channel_id")
    if rev_id is None:
        ids = [c.id for c in wk.channels if c.topic == TOPIC_REVOLUTION]
        rev_id = ids[0] if ids else 1
    is_rev = np.fromiter((m.channel_id == rev_id for m in wk.messages), dtype=bool,
                         count=len(wk.messages))
    msgs = [m for m, keep in zip(wk.messages, is_rev) if keep]
    heads, counts = _decode_revolutions(msgs, S, channels, path)
    rev_index = heads[:, 0].astype(np.uint32)
    status = heads[:, 3].astype(np.uint16)
    overrange = ((counts == -32768) | (counts == 32767)).any(axis=1)

    # What the archive lost: exact from the revolution count the writer recorded, else
    # at least one revolution per damaged region (the rev_index jump across it if known).
    expected = layout.get("revolutions")
    if isinstance(expected, int):
        archive_lost = max(expected - len(msgs), 0)
    else:
        before = np.concatenate(([0], np.cumsum(is_rev)))
        archive_lost = 0
        for site in wk.damage_sites:
            k = int(before[site])
            if 0 < k < len(rev_index):
                archive_lost += max(int(rev_index[k]) - int(rev_index[k - 1]) - 1, 1)
            else:
                archive_lost += 1
    damaged = wk.damaged_records + wk.bad_metadata + bad_optional
    if wk.data_crc_ok is False and not (wk.damage_sites or wk.bad_metadata or bad_optional):
        damaged += 1  # a record outside the chunks (e.g. a message index) was damaged
    if wk.summary_crc_ok is False:
        damaged += 1

    def src(name, default=0):
        v = source_damage.get(name, default)
        return v if isinstance(v, type(default)) else default

    orange = overrange.any(axis=1)
    flagged = (status != 0) | orange
    report = DamageReport(
        damaged_blocks=src("damaged_blocks") + damaged,
        lost_regions=src("lost_regions") + wk.lost_regions,
        lost_bytes=src("lost_bytes") + wk.lost_bytes,
        lost_revolutions=src("lost_revolutions") + archive_lost,
        truncated=bool(src("truncated", False) or wk.truncated),
        truncated_bytes=src("truncated_bytes") + wk.truncated_bytes,
        gaps=src("gaps"),
        dropped_revolutions=src("dropped_revolutions"),
        flagged_revolutions=rev_index[flagged].astype(int).tolist(),
        overrange_revolutions=rev_index[orange].astype(int).tolist(),
    )
    return Recording(
        path=path, header=header, samples_per_rev=S, channels=channels,
        rev_index=rev_index, t_pulse_ns=heads[:, 1].astype(np.uint64),
        period_ns=heads[:, 2].astype(np.uint32), status=status, overrange=overrange,
        damage=report, source=ArraySource(counts),
    )
