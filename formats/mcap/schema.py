"""The layout of an hhcctl MCAP archive: names, schemas, wire constants (docs/mcap.md).

Everything the writer and the reader must agree on lives here and nowhere else: topic,
schema and metadata names, the MCAP record opcodes and the ``hhcctl.Revolution`` field
numbers, the protobuf and JSON schemas, the ``crc32`` entry of each metadata record
(MCAP metadata carry no CRC of their own) and the rule by which ADC counts are recovered
from the float32 values (the writer stores counts only where that rule fails).

The opcodes and record head are MCAP's own (mcap.dev specification); they are spelled out
here because the salvaging reader walks records by hand, where the mcap library's readers
stop at the first damaged byte.
"""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np

from hhcctl.errors import FormatError
from hhcctl.input_files import loads_bounded
from hhcctl.formats.mcap.protobuf_wire import FieldSpec, MessageSpec, file_descriptor_set

__all__ = [
    "MAGIC",
    "TOPIC_REVOLUTION",
    "TOPIC_HARMONICS",
    "SCHEMA_REVOLUTION",
    "SCHEMA_HARMONICS",
    "META_HEADER",
    "META_DAMAGE",
    "META_ARCHIVE",
    "ARCHIVE_FORMAT",
    "ARCHIVE_VERSION",
    "DEFAULT_CHUNK_SIZE",
    "revolution_descriptor_set",
    "harmonic_keys",
    "harmonics_json_schema",
    "signed_metadata",
    "unsigned_metadata",
    "counts_from_values",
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
#: Uncompressed bytes per chunk (MCAP's own default): a damaged chunk costs a few revolutions.
DEFAULT_CHUNK_SIZE = 1 << 20

REC_HEAD = struct.Struct("<BQ")  # opcode, record length
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE = 0x01, 0x02, 0x03, 0x04, 0x05
OP_CHUNK, OP_MESSAGE_INDEX, OP_DATA_END, OP_METADATA = 0x06, 0x07, 0x0F, 0x0C
KNOWN_OPCODES = frozenset(range(0x01, 0x10))

# hhcctl.Revolution / hhcctl.ChannelSamples field numbers (docs/mcap.md).
F_REV_INDEX, F_T_PULSE, F_PERIOD, F_STATUS, F_SPR, F_AZIMUTH, F_CHANNELS = 1, 2, 3, 4, 5, 6, 7
F_CH_NAME, F_CH_UNIT, F_CH_VALUES, F_CH_COUNTS = 1, 2, 3, 4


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
        FieldSpec("name", F_CH_NAME, "string"),
        FieldSpec("unit", F_CH_UNIT, "string"),
        FieldSpec("values", F_CH_VALUES, "float", repeated=True),
        FieldSpec("counts", F_CH_COUNTS, "sint32", repeated=True),
    ))
    revolution = MessageSpec("Revolution", (
        FieldSpec("rev_index", F_REV_INDEX, "uint32"),
        FieldSpec("t_pulse_ns", F_T_PULSE, "uint64"),
        FieldSpec("period_ns", F_PERIOD, "uint32"),
        FieldSpec("status", F_STATUS, "uint32"),
        FieldSpec("samples_per_rev", F_SPR, "uint32"),
        FieldSpec("azimuth_deg", F_AZIMUTH, "float", repeated=True),
        FieldSpec("channels", F_CHANNELS, ".hhcctl.ChannelSamples", repeated=True),
    ))
    return file_descriptor_set("hhcctl/revolution.proto", "hhcctl", [channel, revolution])


def harmonic_keys(signals, harmonics, phase: bool = False) -> list[str]:
    """Keys of the coefficient fields of a harmonics message, in message order.

    ``SIG_0`` is the mean; for n >= 1 ``SIG_nc``, ``SIG_ns`` and ``SIG_namp``
    (conventions.md: x_nc, x_ns and A_n = hypot(x_nc, x_ns)), and with ``phase``
    ``SIG_nphase`` (atan2(x_ns, x_nc) in degrees, [0, 360), the angle the clock plots use).
    """
    out = []
    for sig in signals:
        for n in harmonics:
            if n == 0:
                out.append(f"{sig}_0")
            else:
                out += [f"{sig}_{n}c", f"{sig}_{n}s", f"{sig}_{n}amp"]
                if phase:
                    out.append(f"{sig}_{n}phase")
    return out


def harmonics_json_schema(signals, units: dict, harmonics, phase: bool = False) -> bytes:
    """JSON Schema of ``hhcctl.Harmonics`` for the given signals and orders.

    ``phase`` adds the ``SIG_nphase`` fields (:func:`harmonic_keys`).
    """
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
            if phase:
                props[f"{sig}_{n}phase"] = {
                    "type": "number",
                    "description": f"{sig} {n}/rev phase atan2(s, c), deg in [0, 360)"}
    schema = {"$schema": "https://json-schema.org/draft/2020-12/schema",
              "title": SCHEMA_HARMONICS, "type": "object", "properties": props}
    return json.dumps(schema, separators=(",", ":")).encode("utf-8")


def signed_metadata(obj) -> dict:
    """The MCAP metadata entries of ``obj``: ``json`` (compact JSON) and ``crc32`` over it (hex)."""
    text = json.dumps(obj, ensure_ascii=False, separators=(",", ":"))
    return {"json": text, "crc32": f"{zlib.crc32(text.encode('utf-8')):08x}"}


def unsigned_metadata(name: str, entry: dict, path: str):
    """The object a :func:`signed_metadata` record holds, its ``crc32`` checked.

    Raises
    ------
    FormatError
        No ``json`` entry, a CRC mismatch or invalid JSON (one line naming ``path``).
    """
    text = entry.get("json")
    if not isinstance(text, str):
        raise FormatError(f"metadata {name!r} has no 'json' entry", path, fault="metadata")
    crc = entry.get("crc32")
    if crc is not None and crc != f"{zlib.crc32(text.encode('utf-8')):08x}":
        raise FormatError(f"metadata {name!r} fails its CRC-32 (stored {crc})", path,
                          fault="metadata_crc")
    try:
        return loads_bounded(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"metadata {name!r} is not valid JSON ({exc.msg} at {exc.pos})",
                          path, fault="metadata") from None
    except ValueError as exc:  # NaN/Infinity, an integer beyond 64 bits, nested too deep
        raise FormatError(f"metadata {name!r} is not valid JSON ({exc})", path, fault="metadata") from None


def counts_from_values(values: np.ndarray, scale: np.ndarray, offset: np.ndarray) -> np.ndarray:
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
