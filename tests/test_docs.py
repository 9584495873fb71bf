"""The documentation builds and points where it says: the generated results pages match the
measurement JSON, `mkdocs build --strict` passes (it fails on a broken link, a missing anchor, an
unresolved cross-reference or a docstring griffe cannot read), and every relative link of the
README and the docs pages names a file that exists. The python blocks of these pages are run by
tests/test_experiments.py."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def run(command: list[str], **kwargs) -> subprocess.CompletedProcess:
    return subprocess.run(command, cwd=ROOT, capture_output=True, text=True, **kwargs)


def test_results_pages_are_what_the_measurements_give():
    result = run([sys.executable, "docs/render_results.py", "--check"])
    assert result.returncode == 0, result.stdout + result.stderr


def test_results_check_fails_on_a_stale_page(tmp_path, monkeypatch):
    """--check must notice a hand edit of a generated page (or the check above proves nothing)."""
    sys.path.insert(0, str(ROOT / "docs"))
    try:
        import render_results
    finally:
        sys.path.remove(str(ROOT / "docs"))
    pages = render_results.render_all()
    assert set(pages) >= {render_results.RESULTS / page.file for page in render_results.PAGES}
    for page in pages.values():   # every table cites its source file
        for heading in re.findall(r"^## .+$", page, re.M):
            section = page[page.index(heading):]
            assert section.split("\n", 3)[2].startswith("Source: `experiments/measurements/"), heading
    monkeypatch.setattr(render_results, "RESULTS", tmp_path)
    monkeypatch.setattr(render_results, "render_all", lambda: {tmp_path / "index.md": "generated\n"})
    (tmp_path / "index.md").write_text("edited by hand\n")
    monkeypatch.setattr(sys, "argv", ["render_results.py", "--check"])
    assert render_results.main() == 1


def test_mkdocs_builds_strict(tmp_path):
    """mkdocs and mkdocstrings come with `.[dev]` (the `docs` extra): missing, this fails, not skips."""
    result = run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")])
    assert result.returncode == 0, f"mkdocs build --strict failed:\n{result.stdout}\n{result.stderr}"
    assert (tmp_path / "site" / "api" / "controller" / "index.html").stat().st_size > 10_000  # docstrings rendered


LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def relative_links(page: Path) -> list[str]:
    """The relative link targets of a markdown page, code blocks and spans left out."""
    text = re.sub(r"^```.*?^```", "", page.read_text(), flags=re.S | re.M)
    text = re.sub(r"`[^`\n]*`", "", text)
    return [target for target in LINK.findall(text) if not re.match(r"[a-z]+:|#|/", target)]


def test_every_relative_link_names_an_existing_file():
    pages = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
    assert len(pages) > 10
    broken, checked = [], 0
    for page in pages:
        for target in relative_links(page):
            checked += 1
            if not (page.parent / target.split("#")[0]).exists():
                broken.append(f"{page.relative_to(ROOT)} -> {target}")
    assert checked > 20 and not broken, broken


def test_every_code_fence_is_closed():
    """An unclosed fence swallows the rest of a page (and its python blocks would not run)."""
    for page in [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]:
        fences = [line for line in page.read_text().splitlines() if line.lstrip().startswith("```")]
        assert len(fences) % 2 == 0, page
        opening = fences[0::2]
        assert all(line.strip() != "```" for line in opening), f"{page}: a fence opens without a language"


def test_readme_is_a_guide_of_at_most_400_lines():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 400
