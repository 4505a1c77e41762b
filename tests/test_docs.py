"""The README and the pages under docs/: size, links that resolve, tables that match their command's output."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
PAGES = sorted((ROOT / "docs").rglob("*.md"))
#: The README's budget (characters): short enough to read in five minutes; the rest lives in docs/.
README_MAX_CHARS = 15_000
#: Pages the README's table of contents must link to.
REQUIRED_PAGES = (
    "environment",
    "physics",
    "scenarios",
    "controllers",
    "reproduction",
    "rl",
    "leaderboard",
    "speed",
)

_FENCE = re.compile(r"^```.*?^```", re.M | re.S)
_CODE_SPAN = re.compile(r"`[^`\n]*`")
_LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^#{1,6}\s+(.+?)\s*#*\s*$", re.M)


def _prose(text: str) -> str:
    """Markdown without fenced code blocks and code spans (links there are not links)."""
    return _CODE_SPAN.sub("", _FENCE.sub("", text))


def links(path: Path) -> list[str]:
    """The link and image targets of a Markdown file, code excluded."""
    return _LINK.findall(_prose(path.read_text(encoding="utf-8")))


def anchors(path: Path) -> set[str]:
    """GitHub's anchors of a Markdown file's headings (lower case, punctuation dropped, spaces → '-');
    a heading's code spans count as its text, as on GitHub."""
    out = set()
    for heading in _HEADING.findall(_FENCE.sub("", path.read_text(encoding="utf-8"))):
        text = re.sub(r"[`*_]", "", re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading))
        out.add(re.sub(r"[^\w\- ]", "", text.strip().lower()).replace(" ", "-"))
    return out


def broken_links(path: Path) -> list[str]:
    """Relative links of ``path`` whose file does not exist, or whose #anchor is not a heading there."""
    broken = []
    for target in links(path):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # https:, mailto:, ...
            continue
        file_part, _, anchor = target.partition("#")
        resolved = (path.parent / file_part).resolve() if file_part else path
        if not resolved.exists():
            broken.append(f"{target} (no file {resolved})")
        elif anchor and resolved.suffix == ".md" and anchor not in anchors(resolved):
            broken.append(f"{target} (no heading #{anchor} in {resolved.name})")
    return broken


@pytest.mark.parametrize("path", [README, *PAGES], ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_and_images_resolve(path: Path) -> None:
    assert broken_links(path) == []


def test_link_checker_catches_a_broken_link(tmp_path: Path) -> None:
    (tmp_path / "a.md").write_text("# Top\n\n## Sub part\n")
    page = tmp_path / "page.md"
    page.write_text(
        "[ok](a.md#sub-part) ![missing](img.png) [bad anchor](a.md#nope) [web](https://example.org)\n"
        "`[code](not-a-link.md)`\n"
    )
    assert broken_links(page) == [
        f"img.png (no file {tmp_path / 'img.png'})",
        "a.md#nope (no heading #nope in a.md)",
    ]


def test_readme_is_short() -> None:
    size = len(README.read_text(encoding="utf-8"))
    assert size <= README_MAX_CHARS, f"README.md has {size} characters; move detail into docs/"


def test_readme_links_every_docs_page() -> None:
    targets = set(links(README))
    missing = [name for name in REQUIRED_PAGES if f"docs/{name}.md" not in targets]
    assert missing == []


def _tables(text: str) -> list[str]:
    """The Markdown tables of a text, each as its lines joined."""
    return ["\n".join(m.group(0).strip().splitlines()) for m in re.finditer(r"(?:^\|.*\|\n)+", text, re.M)]


def test_reproduction_page_shows_the_generated_table() -> None:
    """docs/reproduction.md's table is what ``cspr reproduce --out docs/reproduction`` wrote."""
    generated = _tables((ROOT / "docs" / "reproduction" / "reproduction.md").read_text(encoding="utf-8"))
    page = _tables((ROOT / "docs" / "reproduction.md").read_text(encoding="utf-8"))
    assert len(generated) == 1
    assert generated[0] in page


def test_readme_loop_runs() -> None:
    """The README's reset/step loop, as printed."""
    code = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)[0]
    assert "env.step" in code and "env.reset" in code
    namespace: dict[str, object] = {}
    exec(compile(code, str(README), "exec"), namespace)
    assert namespace["info"]["tensions"].shape == (3,)  # type: ignore[index]


def test_every_readme_python_block_runs() -> None:
    """The README's examples (evaluate a controller, load the shipped agent into evaluate_policy), as printed."""
    pytest.importorskip("stable_baselines3")
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(encoding="utf-8"), re.S)
    assert len(blocks) >= 3
    for code in blocks[1:]:  # the first is test_readme_loop_runs
        exec(compile(code, str(README), "exec"), {})
