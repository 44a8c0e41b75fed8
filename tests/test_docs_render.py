"""The docs site renders: it builds with `mkdocs build --strict` and its HTML shows no
reStructuredText as text.

mkdocstrings renders the docstrings as Markdown, so a Sphinx role (`:class:` and kin), an RST
directive (`.. math::`, `.. note::`), an RST table (rows of `=====`) or a literal block opened by
a paragraph ending in `::` prints as written, and so does a Markdown list with no blank line
before it (or after a fenced block indented less than its item). The site is built once (about
10 s) and every page's text, outside code blocks, is searched for them. Each public object is
documented once across the API pages (its re-exports are not rendered again), and every
parameter's default in a docstring's table is the one of the signature.
"""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from collections import Counter
from html.parser import HTMLParser
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
ROLE = re.compile(r":(?:py:)?(?:class|func|meth|data|attr|mod|obj|exc|ref|const|math|doc|term):`")
DIRECTIVE = re.compile(r"^\s*\.\. [A-Za-z][\w-]*::", re.M)
TABLE_ROW = re.compile(r"^\s*(?:={3,}(?:\s+={3,})*|-{3,}(?:\s{2,}-{3,})+)\s*$", re.M)
LIST_ITEM = re.compile(r"\n\s*[-*+] \S")  # a list Markdown did not parse (no blank line before it)
BLOCKS = {"p", "li", "td", "th", "dd", "dt", "h1", "h2", "h3", "h4", "h5", "h6", "div", "summary"}
HEADING = re.compile(r'<h[1-6] id="([^"]+)" class="doc doc-heading"')


class _Text(HTMLParser):
    """The text of a page's blocks (paragraphs, list items, table cells), inline code as
    `` `code` ``, code blocks (`<pre>`) left out."""

    def __init__(self) -> None:
        super().__init__(convert_charrefs=True)
        self.blocks: list[str] = []
        self._parts: list[str] = []
        self._pre = 0
        self._skip = 0  # <script>, <style>

    def _flush(self) -> None:
        text = "".join(self._parts).strip()
        if text:
            self.blocks.append(text)
        self._parts = []

    def handle_starttag(self, tag: str, attrs) -> None:
        if tag == "pre":
            self._pre += 1
        elif tag in ("script", "style"):
            self._skip += 1
        elif tag in BLOCKS:
            self._flush()
        elif tag == "code" and not self._pre:
            self._parts.append("`")

    def handle_endtag(self, tag: str) -> None:
        if tag == "pre":
            self._pre -= 1
        elif tag in ("script", "style"):
            self._skip -= 1
        elif tag in BLOCKS:
            self._flush()
        elif tag == "code" and not self._pre:
            self._parts.append("`")

    def handle_data(self, data: str) -> None:
        if not self._pre and not self._skip:
            self._parts.append(data)


def _value(default) -> object:
    """A default as a value where it is a literal (`"auto"` and `'auto'` are one), else as text."""
    try:
        return ast.literal_eval(str(default))
    except (ValueError, SyntaxError):
        return str(default)


def page_blocks(html: str) -> list[str]:
    parser = _Text()
    parser.feed(html)
    parser.close()
    parser._flush()
    return parser.blocks


def rst_hits(blocks: list[str]) -> dict[str, list[str]]:
    """What of reStructuredText each kind finds in a page's text blocks."""
    hits: dict[str, list[str]] = {
        "role": [], "directive": [], "table row": [], "`::` block": [], "list in a paragraph": [],
    }  # fmt: skip
    for text in blocks:
        hits["role"] += ROLE.findall(text)
        hits["directive"] += DIRECTIVE.findall(text)
        hits["table row"] += TABLE_ROW.findall(text)
        hits["list in a paragraph"] += LIST_ITEM.findall(text)
        if text.endswith("::") and not DIRECTIVE.search(text):
            hits["`::` block"].append(text[-60:])
    return hits


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    pytest.importorskip("mkdocs", reason="mkdocs is not installed (the docs extra)")
    pytest.importorskip("mkdocstrings", reason="mkdocstrings is not installed (the docs extra)")
    site_dir = tmp_path_factory.mktemp("site")
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(site_dir)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-5000:]
    return site_dir


def test_no_page_shows_restructuredtext(site):
    found: dict[str, dict[str, int]] = {}
    examples: dict[str, str] = {}
    for page in sorted(site.rglob("*.html")):
        name = str(page.relative_to(site))
        for kind, hits in rst_hits(page_blocks(page.read_text())).items():
            if hits:
                found.setdefault(name, {})[kind] = len(hits)
                examples.setdefault(kind, f"{name}: {hits[0]!r}")
    total = Counter()
    for counts in found.values():
        total.update(counts)
    summary = f"{dict(total)} in all; first of each: {examples}"
    assert not found, f"markup left as text in the HTML, {summary}; {found}"


def test_each_public_object_is_documented_once(site):
    griffe = pytest.importorskip("griffe")
    loader = griffe.GriffeLoader(search_paths=[str(ROOT)])
    packages = {name: loader.load(name) for name in ("platoon_env", "baselines")}
    loader.resolve_aliases(external=False, implicit=False)

    def canonical(anchor: str) -> str:
        top, _, rest = anchor.partition(".")
        obj = packages[top][rest] if rest else packages[top]
        return obj.final_target.path if obj.is_alias else obj.path

    anchors = [
        anchor
        for page in sorted((site / "api").rglob("*.html"))
        for anchor in HEADING.findall(page.read_text())
    ]
    assert len(anchors) > 100  # the API pages were rendered
    by_object: dict[str, list[str]] = {}
    for anchor in anchors:
        by_object.setdefault(canonical(anchor), []).append(anchor)
    repeated = {path: names for path, names in by_object.items() if len(names) > 1}
    assert not repeated, f"{len(repeated)} objects rendered more than once: {repeated}"


def test_docstring_defaults_are_the_signatures():
    """A docstring entry naming several parameters (`a, b : float`) gives them all the first
    one's default in the rendered table; every entry must show its own parameter's default."""
    griffe = pytest.importorskip("griffe")
    loader = griffe.GriffeLoader(search_paths=[str(ROOT)], docstring_parser="numpy")
    wrong = []
    for package in ("platoon_env", "baselines"):
        stack = [loader.load(package)]
        while stack:
            obj = stack.pop()
            stack += [m for m in obj.members.values() if not m.is_alias]
            if not (obj.is_function or obj.is_class) or obj.docstring is None:
                continue
            signature = {p.name: p.default for p in obj.parameters}
            for section in obj.docstring.parsed:
                if section.kind.value != "parameters":
                    continue
                for param in section.value:
                    if param.name in signature and _value(param.default) != _value(
                        signature[param.name]
                    ):
                        shown, actual = param.default, signature[param.name]
                        wrong.append(f"{obj.path}({param.name}): {shown} for {actual}")
    assert not wrong, f"docstring defaults differ from the signature: {wrong}"


def test_the_patterns_catch_the_forms_they_name():
    rst = page_blocks(
        "<p>see :class:<code>X</code> and :py:func:<code>f</code></p>"
        "<p>.. math::</p><pre>u = k x</pre><p>a\n=====  =====\nb  c\n---  ---\n</p>"
        "<div><p>Made by name::</p></div><p>.. note::\n   text</p>"
        "<p>the first item ends here.\n- <strong>Second item.</strong> merged into it</p>"
    )
    assert {k: len(v) for k, v in rst_hits(rst).items()} == {
        "role": 2, "directive": 2, "table row": 2, "`::` block": 1, "list in a paragraph": 1,
    }  # fmt: skip
    clean = page_blocks(
        "<p>see <code>X</code>, <a>PlatoonPolicy</a>: a ratio 1:2, <code>a::b</code></p>"
        "<pre>.. math::\n=====  =====\nname::\n</pre><table><tr><td>---</td></tr></table>"
        "<p>a sentence: - and = signs,\n-1 and -x at a line's start</p><ul><li>an item</li></ul>"
    )
    assert not any(rst_hits(clean).values()), rst_hits(clean)
