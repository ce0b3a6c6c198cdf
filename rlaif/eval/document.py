"""A report page: HTML (self-contained) and markdown written side by side."""

from __future__ import annotations

import base64
import html
import shutil
from pathlib import Path
from typing import Any

from rlaif.utils.io import atomic_write_text

__all__ = ["ReportDocument", "CSS"]

CSS = """body{font-family:system-ui,sans-serif;max-width:1100px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;text-align:right}
td:first-child,th:first-child{text-align:left}caption{text-align:left;font-style:italic;margin-bottom:4px}
img,video{max-width:100%;image-rendering:pixelated}figure{margin:1em 0}pre{background:#f6f6f6;padding:8px;
white-space:pre-wrap;font-size:13px}.missing{color:#a00}.note{background:#fff8e0;padding:8px}"""


class ReportDocument:
    """An HTML page and its markdown twin built side by side, so the two never disagree.

    Figures and videos are embedded in the HTML as data URIs (one self-contained file) and copied beside the
    markdown (``figures/``). :meth:`write` saves ``report.html`` and ``report.md``.
    """

    def __init__(self, out: Path) -> None:
        self.out, self.html, self.md = out, [], []

    def heading(self, text: str, level: int = 2) -> None:
        self.html.append(f"<h{level}>{html.escape(text)}</h{level}>")
        self.md.append(f"{'#' * level} {text}\n")

    def para(self, text: str) -> None:
        self.html.append(f"<p>{html.escape(text)}</p>")
        self.md.append(text + "\n")

    def pre(self, text: str, cls: str = "") -> None:
        self.html.append(f"<pre class='{cls}'>{html.escape(text)}</pre>")
        self.md.append("```\n" + text + "\n```\n")

    def table(self, header: list[str], rows: list[list[Any]], caption: str = "") -> None:
        fmt = lambda v: f"{v:.3f}" if isinstance(v, float) else ("–" if v is None else str(v))  # noqa: E731
        cells = "".join(f"<th>{html.escape(h)}</th>" for h in header)
        body = "".join("<tr>" + "".join(f"<td>{html.escape(fmt(v))}</td>" for v in row) + "</tr>" for row in rows)
        cap = f"<caption>{html.escape(caption)}</caption>" if caption else ""
        self.html.append(f"<table>{cap}<thead><tr>{cells}</tr></thead><tbody>{body}</tbody></table>")
        lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in rows]
        self.md.append((caption + "\n\n" if caption else "") + "\n".join(lines) + "\n")

    def image(self, path: Path, alt: str) -> None:
        name = f"figures/{len(list((self.out / 'figures').glob('*.png'))):02d}_{path.name}"
        (self.out / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, self.out / name)
        data = base64.b64encode(path.read_bytes()).decode()
        self.html.append(f"<figure><img alt='{html.escape(alt)}' src='data:image/png;base64,{data}'>"
                         f"<figcaption>{html.escape(alt)}</figcaption></figure>")
        self.md.append(f"![{alt}]({name})\n")

    def video(self, path: Path, caption: str) -> None:
        data = base64.b64encode(path.read_bytes()).decode()
        self.html.append(f"<figure><video controls loop muted autoplay playsinline "
                         f"src='data:video/webm;base64,{data}'></video><figcaption>{html.escape(caption)}"
                         f"</figcaption></figure>")
        self.md.append(f"[{caption}]({path.relative_to(self.out).as_posix()})\n")

    def missing(self, what: str) -> None:
        self.html.append(f"<p class='missing'>Not available: {html.escape(what)}</p>")
        self.md.append(f"*Not available: {what}*\n")

    def write(self, title: str) -> tuple[Path, Path]:
        """``OUT/report.html`` (self-contained) and ``OUT/report.md``, written atomically."""
        page = (f"<!doctype html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
                f"<style>{CSS}</style></head><body>" + "\n".join(self.html) + "</body></html>\n")
        return (atomic_write_text(self.out / "report.html", page),
                atomic_write_text(self.out / "report.md", "\n".join(self.md)))
