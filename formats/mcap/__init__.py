"""MCAP archives of rotor recordings (layout and guarantees: docs/mcap.md).

The public names are re-exported here; import them from this package
(``from hhcctl.formats.mcap import read_mcap, write_mcap``). The modules, one per concept:

- :mod:`~hhcctl.formats.mcap.schema` — topic, schema and metadata names, the MCAP record
  and ``hhcctl.Revolution`` wire constants, the protobuf and JSON schemas, metadata CRCs,
  the counts-from-values rule;
- :mod:`~hhcctl.formats.mcap.writer` — :func:`write_mcap`, :class:`McapWriteResult`,
  :class:`HarmonicsTopic` (the caller's harmonics for ``/balance/harmonics``),
  :class:`ArchiveEncoder` (the messages of revolutions, without a file; the live view's too);
- :mod:`~hhcctl.formats.mcap.reader` — :func:`read_mcap`: the record walk, every CRC
  checked, salvage of damaged and truncated archives;
- :mod:`~hhcctl.formats.mcap.samples` — :class:`McapChunks`, the lazy chunked sample source;
- :mod:`~hhcctl.formats.mcap.chunks` — one chunk record: parse, decompress, CRC, counts
  (shared by the reader and the sample source);
- :mod:`~hhcctl.formats.mcap.protobuf_wire` — the protobuf wire format, vectorised.
"""

from hhcctl.formats.mcap.reader import read_mcap
from hhcctl.formats.mcap.samples import McapChunks
from hhcctl.formats.mcap.schema import (
    DEFAULT_CHUNK_SIZE,
    META_ARCHIVE,
    META_DAMAGE,
    META_HEADER,
    SCHEMA_HARMONICS,
    SCHEMA_REVOLUTION,
    TOPIC_HARMONICS,
    TOPIC_REVOLUTION,
    harmonic_keys,
    harmonics_json_schema,
    revolution_descriptor_set,
)
from hhcctl.formats.mcap.writer import (
    DEFAULT_PRODUCER,
    ArchiveEncoder,
    HarmonicsTopic,
    McapWriteResult,
    write_mcap,
)

__all__ = [
    "write_mcap",
    "read_mcap",
    "McapChunks",
    "McapWriteResult",
    "HarmonicsTopic",
    "ArchiveEncoder",
    "DEFAULT_PRODUCER",
    "TOPIC_REVOLUTION",
    "TOPIC_HARMONICS",
    "SCHEMA_REVOLUTION",
    "SCHEMA_HARMONICS",
    "META_HEADER",
    "META_DAMAGE",
    "META_ARCHIVE",
    "DEFAULT_CHUNK_SIZE",
    "revolution_descriptor_set",
    "harmonics_json_schema",
    "harmonic_keys",
]
