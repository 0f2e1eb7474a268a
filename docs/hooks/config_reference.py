"""mkdocs hook: the key tables of the mission and machine file references, generated at
build time from the declarations (agentd.config.reference).

The pages docs/reference/mission.md and machine.md hold the prose; each
``<!-- keys: TABLE -->`` line on them becomes that TOML table's key table (key, type, unit,
default, bounds, meaning), so a key's type, unit, default and bounds are written once, in
its declaration.
"""

from __future__ import annotations

import sys
from pathlib import Path

PAGES = {"reference/mission.md": "mission", "reference/machine.md": "machine"}


def on_page_markdown(markdown: str, page, config, files) -> str:
    kind = PAGES.get(page.file.src_uri)
    if kind is None:
        return markdown
    root = str(Path(__file__).resolve().parents[2])
    if root not in sys.path:
        sys.path.insert(0, root)
    from agentd.config.reference import expand_markers

    return expand_markers(kind, markdown)
