"""What the ``lab_*`` benchmark scripts share: the results folder and the
Markdown table they write there and print."""

from __future__ import annotations

import os

OUT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "results")


def write_markdown(name: str, lines) -> None:
    """Write ``lines`` to ``results/<name>`` (one per line) and print them."""
    md = "\n".join(lines) + "\n"
    os.makedirs(OUT, exist_ok=True)
    with open(os.path.join(OUT, name), "w", encoding="utf-8") as fh:
        fh.write(md)
    print(md)
