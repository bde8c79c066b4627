"""A small PDF reader for the browser test: the text and the internal links of a PDF that
Chromium (Skia) printed. Not a general PDF parser: uncompressed cross-reference-free
scanning of ``N 0 obj ... endobj``, Flate streams, Type0 fonts with a ``ToUnicode`` CMap
(``bfchar`` and ``bfrange``), ``Tf``, ``Tj`` and ``TJ``.
"""

from __future__ import annotations

import re
import unicodedata
import zlib
from dataclasses import dataclass, field

_OBJ = re.compile(rb"(\d+) 0 obj(.*?)endobj", re.S)
_STREAM = re.compile(rb"stream\r?\n(.*)\r?\nendstream", re.S)
_HEX = re.compile(rb"<([0-9A-Fa-f\s]*)>")


@dataclass
class Pdf:
    """Objects of a PDF: ``objects`` (number -> body) and decoded ``streams``."""

    objects: dict[int, bytes] = field(default_factory=dict)
    streams: dict[int, bytes] = field(default_factory=dict)


def parse(data: bytes) -> Pdf:
    """Split a PDF into its objects and inflate their Flate streams."""
    pdf = Pdf()
    for num, body in _OBJ.findall(data):
        n = int(num)
        pdf.objects[n] = body
        m = _STREAM.search(body)
        if m:
            raw = m.group(1)
            pdf.streams[n] = zlib.decompress(raw) if b"/FlateDecode" in body[:m.start()] else raw
    return pdf


def _cmap(text: bytes) -> dict[int, str]:
    out: dict[int, str] = {}
    for block in re.findall(rb"beginbfchar(.*?)endbfchar", text, re.S):
        pairs = _HEX.findall(block)
        for src, dst in zip(pairs[::2], pairs[1::2], strict=False):
            out[int(src, 16)] = bytes.fromhex(dst.decode()).decode("utf-16-be", "replace")
    for block in re.findall(rb"beginbfrange(.*?)endbfrange", text, re.S):
        for lo, hi, dst in re.findall(rb"<([0-9A-Fa-f]+)>\s*<([0-9A-Fa-f]+)>\s*<([0-9A-Fa-f]+)>", block):
            base = int(dst, 16)
            for k, code in enumerate(range(int(lo, 16), int(hi, 16) + 1)):
                out[code] = chr(base + k)
    return out


def _fonts(pdf: Pdf) -> dict[bytes, dict[int, str]]:
    """Resource name (``F4``) -> glyph code -> text, over every page's font dictionary."""
    by_obj: dict[int, dict[int, str]] = {}
    for n, body in pdf.objects.items():
        m = re.search(rb"/ToUnicode (\d+) 0 R", body)
        if m and int(m.group(1)) in pdf.streams:
            by_obj[n] = _cmap(pdf.streams[int(m.group(1))])
    names: dict[bytes, dict[int, str]] = {}
    for body in pdf.objects.values():
        for name, ref in re.findall(rb"/(F\d+) (\d+) 0 R", body):
            if int(ref) in by_obj:
                names[name] = by_obj[int(ref)]
    return names


def text(data: bytes) -> str:
    """The text drawn on the pages, a line per text object (``BT ... ET``), spaces as drawn."""
    pdf = parse(data)
    fonts = _fonts(pdf)
    lines: list[str] = []
    for stream in pdf.streams.values():
        if b"BT" not in stream or b"Tf" not in stream:
            continue
        for block in re.findall(rb"BT(.*?)ET", stream, re.S):
            cmap: dict[int, str] = {}
            parts: list[str] = []
            for tok in re.finditer(rb"/(F\d+) [\d.]+ Tf|\[(.*?)\]\s*TJ|<([0-9A-Fa-f]*)>\s*Tj", block, re.S):
                if tok.group(1):
                    cmap = fonts.get(tok.group(1), {})
                    continue
                hexes = _HEX.findall(tok.group(2)) if tok.group(2) is not None else [tok.group(3)]
                for h in hexes:
                    raw = bytes.fromhex(h.decode())
                    parts.extend(cmap.get(int.from_bytes(raw[k:k + 2], "big"), "") for k in range(0, len(raw), 2))
            if parts:
                lines.append("".join(parts))
    return unicodedata.normalize("NFKC", "\n".join(lines))


def squashed(s: str) -> str:
    """``s`` without whitespace (the printed text wraps lines anywhere), NFKC-normalised."""
    return re.sub(r"\s+", "", unicodedata.normalize("NFKC", s))


def links(data: bytes) -> tuple[list[str], set[str]]:
    """``(destinations of the internal link annotations, named destinations defined)``."""
    pdf = parse(data)
    used = [d.decode() for body in pdf.objects.values() if b"/Subtype /Link" in body
            for d in re.findall(rb"/Dest /([^\s/>\]]+)", body)]
    defined: set[str] = set()
    for body in pdf.objects.values():
        for name in re.findall(rb"/([^\s/<>\[\]]+) \[\d+ 0 R /XYZ", body):
            defined.add(name.decode())
    return used, defined
