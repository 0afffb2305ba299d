"""One self-contained HTML page: inline CSS, images as base64 data URIs, no scripts.

Self-contained so the page can be mailed, attached to an MLflow run, or opened offline and look
the same everywhere.
"""

from __future__ import annotations

import base64
import html
from dataclasses import dataclass, field
from pathlib import Path

_CSS = """
body { font-family: -apple-system, "Segoe UI", Helvetica, Arial, sans-serif; margin: 2em auto;
       max-width: 1150px; color: #222; line-height: 1.45; padding: 0 1em; }
h1 { font-size: 1.7em; margin-bottom: 0.2em; }
h2 { font-size: 1.3em; border-bottom: 1px solid #ddd; padding-bottom: 0.2em; margin-top: 1.8em; }
table { border-collapse: collapse; font-size: 0.88em; margin: 0.8em 0; }
th, td { border: 1px solid #ccc; padding: 4px 7px; text-align: right; }
td { white-space: nowrap; }
.scroll { overflow-x: auto; max-width: 100%; }
th { background: #f3f3f3; }
td.text, th.text { text-align: left; }
td.paper { background: #fff8e1; }
td.missing { color: #999; font-style: italic; }
.note { background: #f6f8fa; border-left: 4px solid #888; padding: 0.5em 0.9em; margin: 0.8em 0; }
.warn { background: #fff4f4; border-left: 4px solid #c00; padding: 0.5em 0.9em; margin: 0.8em 0; }
.verdict { font-weight: 600; background: #eef6ff; border-left: 4px solid #1f77b4;
           padding: 0.5em 0.9em; }
img { max-width: 100%; border: 1px solid #eee; }
.meta { color: #666; font-size: 0.9em; }
code { background: #f3f3f3; padding: 0 3px; }
"""


@dataclass
class Section:
    title: str
    parts: list[str] = field(default_factory=list)

    def text(self, s: str, cls: str | None = None) -> Section:
        c = f' class="{cls}"' if cls else ""
        self.parts.append(f"<p{c}>{html.escape(s, quote=False)}</p>")
        return self

    def table(
        self, header: list[str], rows: list[list[str]], paper_cols=(), text_cols=(0,)
    ) -> Section:
        """A table; `text_cols` are left-aligned, `paper_cols` shaded as the paper's values."""

        def attr(i: int, c: str | None = None) -> str:
            cls = []
            if i in paper_cols:
                cls.append("paper")
            if i in text_cols:
                cls.append("text")
            if c in ("no runs", "n/a"):
                cls.append("missing")
            return f' class="{" ".join(cls)}"' if cls else ""

        out = ['<div class="scroll"><table><thead><tr>']
        out += [f"<th{attr(i)}>{html.escape(h, quote=False)}</th>" for i, h in enumerate(header)]
        out.append("</tr></thead><tbody>")
        for r in rows:
            out.append("<tr>")
            for i, c in enumerate(r):
                out.append(f"<td{attr(i, c)}>{html.escape(str(c), quote=False)}</td>")
            out.append("</tr>")
        out.append("</tbody></table></div>")
        self.parts.append("".join(out))
        return self

    def image(self, path: Path, alt: str) -> Section:
        path = Path(path)
        if not path.exists():
            return self.text(f"(missing image: {path.name})", "warn")
        mime = {".png": "image/png", ".gif": "image/gif", ".jpg": "image/jpeg"}[path.suffix.lower()]
        data = base64.b64encode(path.read_bytes()).decode("ascii")
        self.parts.append(
            f'<figure><img src="data:{mime};base64,{data}" alt="{html.escape(alt)}">'
            f'<figcaption class="meta">{html.escape(alt)}</figcaption></figure>'
        )
        return self

    def raw(self, s: str) -> Section:
        self.parts.append(s)
        return self


def render_page(title: str, meta: list[str], sections: list[Section]) -> str:
    body = [f"<h1>{html.escape(title)}</h1>"]
    body += [f'<p class="meta">{html.escape(m)}</p>' for m in meta]
    for s in sections:
        body.append(f"<h2>{html.escape(s.title)}</h2>")
        body += s.parts
    return (
        '<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">'
        f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
        + "\n".join(body)
        + "\n</body></html>\n"
    )
