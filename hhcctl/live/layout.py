"""The Foxglove layout shipped with hhcctl (``hhcctl-layout.json`` beside this module).

Panels (docs/live.md): the 1/rev amplitude of each Z transducer against time (rig and
recordings), the clock view of the Z 1/rev vectors (a Plot of ``_1s`` against ``_1c``),
the controls against their limits, the raw revolution, the loop's state and proposal, the
log and the rig state.
"""

from __future__ import annotations

import json
from importlib import resources

from hhcctl.atomic_files import check_output_path, write_bytes_atomic

__all__ = ["LAYOUT_FILE", "layout_bytes", "write_layout", "layout_topics"]

LAYOUT_FILE = "hhcctl-layout.json"


def layout_bytes() -> bytes:
    """The layout file's bytes as shipped."""
    return resources.files("hhcctl.live").joinpath(LAYOUT_FILE).read_bytes()


def _paths(node):
    if isinstance(node, dict):
        for k, v in node.items():
            if k in ("value", "topicPath", "topicToRender") and isinstance(v, str):
                yield v
            else:
                yield from _paths(v)
    elif isinstance(node, list):
        for v in node:
            yield from _paths(v)


def layout_topics() -> set[str]:
    """Every topic a panel of the layout reads (for the test that they all exist)."""
    doc = json.loads(layout_bytes())
    return {"/" + p.lstrip("/").split(".", 1)[0] for p in _paths(doc["configById"])}


def write_layout(out) -> dict:
    """Write the layout to ``out`` (atomically); ``{"path", "panels"}``."""
    check_output_path(out)
    data = layout_bytes()
    write_bytes_atomic(out, data)
    return {"path": str(out), "panels": sorted(json.loads(data)["configById"])}
