"""Shared helpers of the run and sweep reports: the Report bundle, markdown tables, PNG bytes of a
matplotlib figure, and the data-URI thumbnails the Prefect UI shows."""

from __future__ import annotations

import base64
import io
import re
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
import pandas as pd


@dataclass(frozen=True)
class Report:
    """Tables (Parquet-able), figures (PNG bytes, by file name) and the markdown text."""

    tables: dict[str, pd.DataFrame]
    figures: dict[str, bytes]
    markdown: str


def png(fig) -> bytes:
    """The figure as PNG bytes at 100 dpi (no Software tag: the same figure gives the same bytes).

    zlib level 3 instead of PIL's 6: encoding a smoke run's 15 pictures took 0.47 instead of 1.27
    CPU-s, for 12 % more bytes (docs/measurements.md, Report, "the cost of drawing the report").
    """
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, metadata={"Software": None}, pil_kwargs={"compress_level": 3})
    return buf.getvalue()


def fixed_margins(fig, nrows: int, ncols: int, *, left: float, right: float, top: float, bottom: float,
                  wgap: float = 0.0, hgap: float = 0.0) -> None:
    """Place a figure's grid of subplots with margins and gaps given in inches.

    The report sets its layout this way instead of with matplotlib's layout engines (``tight_layout``,
    ``layout="constrained"``), which measure every label's extent at each draw: with them the report's
    pictures took about a third more CPU time (bench/bench_report.py prints the cost per picture kind).
    """
    w, h = fig.get_size_inches()
    aw = max((w - left - right - (ncols - 1) * wgap) / ncols, 1e-3)
    ah = max((h - top - bottom - (nrows - 1) * hgap) / nrows, 1e-3)
    fig.subplots_adjust(left=left / w, right=1 - right / w, bottom=bottom / h, top=1 - top / h,
                        wspace=wgap / aw, hspace=hgap / ah)


def _fmt(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return "–"
    if isinstance(v, (float, np.floating)):
        return f"{v:.3f}"
    return str(v)


def markdown_table(df: pd.DataFrame) -> str:
    """A DataFrame as a GitHub-flavoured markdown table (floats to 3 decimals, NaN as –)."""
    if df.empty:
        return "_(none)_\n"
    head = "| " + " | ".join(map(str, df.columns)) + " |"
    sep = "|" + "|".join("---" for _ in df.columns) + "|"
    rows = ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join([head, sep, *rows]) + "\n"


def n_scenes(n: int) -> str:
    return f"{n} scene" if n == 1 else f"{n} scenes"


def data_uri(png: bytes) -> str:
    """PNG bytes as a ``data:image/png;base64,...`` URI (Prefect's UI shows such images in markdown)."""
    return "data:image/png;base64," + base64.b64encode(png).decode()


def thumbnail_png(png: bytes, max_width: int = 800) -> bytes:
    """The picture at most ``max_width`` px wide as a 256-colour PNG, or the input when that is not smaller.

    Pictures wider than ``max_width`` are downscaled (Lanczos); colours are reduced with PIL's
    fast-octree quantizer, which keeps small areas of a distinct colour (the legend's patches).
    Bytes that do not decode as an image are returned unchanged.
    """
    from PIL import Image, UnidentifiedImageError

    try:
        img = Image.open(io.BytesIO(png))
        img.load()
    except (UnidentifiedImageError, OSError, ValueError):
        return png
    img = img.convert("RGB")
    resized = img.width > max_width
    if resized:
        img = img.resize((max_width, max(1, round(img.height * max_width / img.width))), Image.Resampling.LANCZOS)
    buf = io.BytesIO()
    # PIL's default compression, not optimize=True: half the CPU time for 2.6 % more bytes
    # (docs/measurements.md, Report, "the cost of drawing the report")
    img.quantize(colors=256, method=Image.Quantize.FASTOCTREE).save(buf, format="PNG")
    out = buf.getvalue()
    return out if resized or len(out) < len(png) else png


_IMAGE = re.compile(r"!\[([^\]]*)\]\(([^()\s]+\.png)\)")


_FILE_LINK = re.compile(r"(?<!!)\[([^\]]*)\]\(([^()\s:]+\.(?:glb|png|parquet))\)")

#: Size bound of the report as the Prefect UI shows it (:func:`inline_pictures`), bytes: the pictures
#: embedded in order until the next would pass it.
UI_REPORT_BYTES = 4_500_000


def inline_pictures(markdown: str, pictures: Mapping[str, bytes], max_width: int = 800,
                    budget: int = UI_REPORT_BYTES) -> str:
    """report.md as the Prefect UI shows it: its images embedded as data URIs, within ``budget`` bytes.

    Each image ``![text](name.png)`` of one of ``pictures`` (by relative name) becomes
    ``![text](data:image/png;base64,...)`` of a thumbnail at most ``max_width`` px wide
    (:func:`thumbnail_png`), in the order the text shows them, as long as the whole text stays under
    ``budget`` bytes; a later image is named instead (``name``, in the run's report folder). The UI
    has no file server for relative links, so links to the report's files (``[text](name.glb)``,
    ``.png``, ``.parquet``) become their names in the report folder, as code; other links stay.
    """
    cache: dict[str, str] = {}
    size = len(markdown.encode())

    def sub(m: re.Match) -> str:
        nonlocal size
        name = m.group(2)
        if name not in pictures:
            return m.group(0)
        if name not in cache:
            cache[name] = data_uri(thumbnail_png(pictures[name], max_width))
        if size + len(cache[name]) > budget:
            return (f"`{name}` (in the run's report folder; not embedded, to keep this page under "
                    f"{budget / 1e6:.1f} MB)")
        size += len(cache[name])
        return f"![{m.group(1)}]({cache[name]})"

    def link(m: re.Match) -> str:
        text, name = m.group(1), m.group(2)
        if name.endswith(".png") and name not in pictures:
            return m.group(0)
        return f"`{name}` (in the run's report folder)" if text in (name, f"`{name}`") else \
            f"{text} (`{name}` in the run's report folder)"

    return _FILE_LINK.sub(link, _IMAGE.sub(sub, markdown))
