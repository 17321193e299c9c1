"""A griffe extension (mkdocs.yml, mkdocstrings ``extensions:``): plain-text docstrings.

The package's docstrings are plain text laid out for ``help()``: equations on their own
indented lines, columns aligned with spaces, products written ``s*A``. Read as Markdown,
the columns would run together and the stars turn into italics. So before rendering, each
docstring is converted, paragraph by paragraph:

* a paragraph with indented lines, aligned columns, list items or ``name : meaning`` lines
  stays exactly as written,
  in a plain-text code block;
* a numpy-style section title (a line underlined with dashes) becomes a bold line;
* any other paragraph is prose: its lines are joined, ``literal`` becomes inline code, and
  the characters Markdown would act on are escaped.
"""

from __future__ import annotations

import re
import textwrap

import griffe

_ALIGNED = re.compile(r"\S {2,}\S")  # two or more spaces inside a line: a column
_ITEM = re.compile(r"^\s*(?:[*-] |\d+\. )")  # a list item
_DEFINITION = re.compile(r"^[\w.]+(?:, [\w.]+)* : ")  # numpy style "name : what it is"
_UNDERLINE = re.compile(r"^\s*-{3,}\s*$")
_LITERAL = re.compile(r"``(.+?)``|:\w+:`(.+?)`|`(.+?)`")
_MARKDOWN = re.compile(r"([\\*_\[\]<>|#])")


def _preformatted(lines: list[str]) -> bool:
    return any(line[:1].isspace() or _ALIGNED.search(line) or _ITEM.match(line)
               or _DEFINITION.match(line) for line in lines)


def _prose(lines: list[str]) -> str:
    text = " ".join(line.strip() for line in lines)
    out, pos = [], 0
    for m in _LITERAL.finditer(text):
        out.append(_MARKDOWN.sub(r"\\\1", text[pos:m.start()]))
        out.append("`" + next(g for g in m.groups() if g is not None) + "`")
        pos = m.end()
    out.append(_MARKDOWN.sub(r"\\\1", text[pos:]))
    return "".join(out)


def to_markdown(text: str) -> str:
    """The Markdown that shows the plain-text docstring ``text`` as it was written."""
    blocks = []
    for block in re.split(r"\n[ \t]*\n", text.strip("\n")):
        lines = block.splitlines()
        if len(lines) >= 2 and _UNDERLINE.match(lines[1]):
            blocks.append(f"**{lines[0].strip()}**")
            lines = lines[2:]
            if not lines:
                continue
        if _preformatted(lines):
            body = textwrap.dedent("\n".join(lines)).replace("```", "'''")
            blocks.append(f"```text\n{body}\n```")
        else:
            blocks.append(_prose(lines))
    return "\n\n".join(blocks)


class PlainTextDocstrings(griffe.Extension):
    """Convert every docstring with ``to_markdown`` as griffe loads it."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = to_markdown(obj.docstring.value)
