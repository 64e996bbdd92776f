"""Self-contained HTML: one page, inline CSS, images embedded as ``data:`` URIs, no script, no link.

Building blocks only (:func:`page`, :func:`section`, :func:`table`, :func:`image`, :func:`paragraph`);
:mod:`hexcal.report` assembles the calibration and reproduction pages from them.
"""

from __future__ import annotations

import base64
import html
import math
from collections.abc import Iterable, Sequence

__all__ = ["Number", "cell", "decimals_for", "image", "page", "paragraph", "section", "table", "text"]

_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1200px; padding: 0 1em; color: #212529; }
p.note { font-size: 0.9em; color: #495057; max-width: 60em; }
h1 { font-size: 1.6em; } h2 { font-size: 1.25em; margin-top: 2em; border-bottom: 1px solid #dee2e6; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #dee2e6; padding: 0.25em 0.6em; text-align: right; }
th { background: #f1f3f5; } td:first-child, th:first-child, td.text, th.text { text-align: left; }
figure { margin: 1em 0; } figure img { display: block; width: 100%; height: auto; }
figcaption { font-size: 0.9em; color: #495057; }
.bad { color: #c92a2a; font-weight: bold; } .good { color: #2b8a3e; font-weight: bold; }
code { background: #f1f3f5; padding: 0 0.2em; }
"""


class Number(str):
    """An already formatted number: shown as given, right-aligned like the other numbers."""


def decimals_for(sigma: float) -> int | None:
    """Decimals that show a value to its standard deviation's second significant digit.

    None when ``sigma`` is not a positive finite number (the value is then shown in full).

    Examples
    --------
    >>> decimals_for(0.2), decimals_for(0.0977), decimals_for(15.0), decimals_for(0.0)
    (2, 3, 0, None)
    """
    if not (math.isfinite(sigma) and sigma > 0):
        return None
    return max(0, 1 - math.floor(math.log10(sigma)))


def text(value) -> str:
    """A table cell's plain text: floats to 4 significant digits, NaN empty, booleans yes/no.

    Examples
    --------
    >>> text(3.14159), text(float("nan")), text(False), text(7), text(Number("212.66"))
    ('3.142', '', 'no', '7', '212.66')
    """
    if isinstance(value, Number):
        return str(value)
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return "" if math.isnan(value) else f"{value:.4g}"
    return str(value)


def cell(value) -> str:
    """A table cell's HTML: :func:`text`, escaped."""
    return html.escape(text(value))


def table(headers: Sequence[str], rows: Iterable[Sequence]) -> str:
    """An HTML table; cells formatted by :func:`cell`.

    Examples
    --------
    >>> table(["a", "b"], [[1.23456, "x"]])
    '<table><tr><th>a</th><th class="text">b</th></tr>\\n<tr><td>1.235</td><td class="text">x</td></tr></table>'
    """
    rows = [list(row) for row in rows]
    # a header sits over its column: left over text, right over numbers (as the first row has them)
    kinds = [_is_text(v) for v in rows[0]] if rows else [False] * len(headers)
    head = "<tr>" + "".join(f'<th class="text">{html.escape(h)}</th>' if text else f"<th>{html.escape(h)}</th>"
                            for h, text in zip(headers, kinds, strict=False)) + "</tr>"
    body = ["<tr>" + "".join(f'<td class="text">{cell(v)}</td>' if _is_text(v) else f"<td>{cell(v)}</td>"
                             for v in row) + "</tr>" for row in rows]
    return "<table>" + "\n".join([head, *body]) + "</table>"


def _is_text(value) -> bool:
    return isinstance(value, str) and not isinstance(value, Number)


def image(png: bytes, caption: str) -> str:
    """A figure with the PNG embedded as a base64 ``data:`` URI and its caption (also the alt text)."""
    data = base64.b64encode(png).decode("ascii")
    text = html.escape(caption)
    return (f'<figure><img src="data:image/png;base64,{data}" alt="{text}">'
            f"<figcaption>{text}</figcaption></figure>")


def paragraph(text: str, css_class: str | None = None) -> str:
    """A paragraph of escaped text."""
    attribute = f' class="{css_class}"' if css_class else ""
    return f"<p{attribute}>{html.escape(text)}</p>"


def section(title: str, *parts: str) -> str:
    """A titled section of already-built HTML parts."""
    return f"<section><h2>{html.escape(title)}</h2>\n" + "\n".join(parts) + "\n</section>"


def page(title: str, sections: Sequence[str], subtitle: str = "") -> str:
    """A complete HTML document of ``sections`` (no external resource)."""
    lead = paragraph(subtitle) if subtitle else ""
    return ("<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n"
            f"<title>{html.escape(title)}</title>\n<style>{_CSS}</style>\n</head>\n<body>\n"
            f"<h1>{html.escape(title)}</h1>\n{lead}\n" + "\n".join(sections) + "\n</body>\n</html>\n")
