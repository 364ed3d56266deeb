"""The docs travel with the repository: every relative link in README.md and docs/ resolves, and
no page points to notes that a clone does not have."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
LINK = re.compile(r"\]\(([^)\s]+)\)")
# the team's working notes live outside the repository; a page must not send a reader there
OUTSIDE = re.compile(r"paper-notes|design\.md|anchor-openpilot|perf-probe|shared/spec|shared/seed")


def test_docs_index_lists_every_page():
    index = (ROOT / "docs" / "README.md").read_text()
    for page in PAGES[1:]:
        if page.name != "README.md":
            assert f"({page.name})" in index, f"docs/README.md does not link {page.name}"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    for target in LINK.findall(page.read_text()):
        if re.match(r"^[a-z]+:", target) or target.startswith("#"):
            continue                                  # web address or in-page anchor
        path = (page.parent / target.split("#", 1)[0]).resolve()
        assert path.exists(), f"{page.relative_to(ROOT)} links {target}, which does not exist"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_no_reference_to_notes_outside_the_repository(page):
    hits = [line for line in page.read_text().splitlines() if OUTSIDE.search(line)]
    assert not hits, f"{page.relative_to(ROOT)} refers to notes outside the repository: {hits[0]!r}"


def _repository_files():
    """Every tracked source, data and doc file (git ls-files: what a user's clone holds)."""
    import subprocess
    out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout.split()
    suffixes = (".py", ".toml", ".dbc", ".sh", ".md", ".cfg", ".txt")
    return [ROOT / f for f in out if f.endswith(suffixes) and f != "tests/test_docs.py"]


def test_no_file_of_the_repository_points_outside_it():
    hits = [f"{path.relative_to(ROOT)}:{i}: {line.strip()}"
            for path in _repository_files() if path.is_file()
            for i, line in enumerate(path.read_text(errors="replace").splitlines(), 1) if OUTSIDE.search(line)]
    assert not hits, "references to documents a clone does not have:\n" + "\n".join(hits[:20])
