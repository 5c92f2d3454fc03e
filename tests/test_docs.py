"""The documents: README.md is a short front door, every relative link in README.md and docs/
resolves to a file, and no file outside tests/ speaks of when or by whom it was written."""

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README_MAX_WORDS = 1200  # issue 32; counted as `wc -w` counts, code blocks included
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")  # [text](target "title")
SESSION_TALK = ("this round", "these machines", "i found")  # case-insensitive


def _documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _relative_links(doc: Path) -> list[str]:
    text = re.sub(r"```.*?```", "", doc.read_text(encoding="utf-8"), flags=re.DOTALL)
    text = re.sub(r"`[^`\n]*`", "", text)  # inline code is not a link
    targets = [m.group(1) for m in LINK.finditer(text)]
    return [t for t in targets if not re.match(r"[a-z][a-z0-9+.-]*:", t) and not t.startswith("#")]


def _repository_files() -> list[Path]:
    """The files of the repository: tracked and untracked-but-not-ignored (git), else a walk
    that skips .git, build caches and egg-info."""
    try:
        out = subprocess.run(["git", "ls-files", "-z", "--cached", "--others",
                              "--exclude-standard"], cwd=ROOT, capture_output=True,
                             check=True).stdout
        names = [n for n in out.decode().split("\0") if n]
        return [ROOT / n for n in names if (ROOT / n).is_file()]
    except (OSError, subprocess.CalledProcessError):
        skip = {".git", "__pycache__", ".mypy_cache", ".pytest_cache", ".ruff_cache", ".hypothesis"}
        return [p for p in ROOT.rglob("*") if p.is_file() and not skip & set(p.parts)
                and not any(part.endswith(".egg-info") for part in p.parts)]


def test_readme_is_at_most_1200_words():
    words = len((ROOT / "README.md").read_text(encoding="utf-8").split())  # = wc -w
    assert words <= README_MAX_WORDS, f"README.md has {words} words (at most {README_MAX_WORDS})"


@pytest.mark.parametrize("doc", _documents(), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file(doc):
    broken = [t for t in _relative_links(doc)
              if not (doc.parent / t.split("#", 1)[0]).exists()]
    assert not broken, f"{doc.relative_to(ROOT)}: links to missing files: {broken}"


def test_the_link_check_sees_links():
    """Independent check of the parser: the README links to docs/cli.md and the figure."""
    links = _relative_links(ROOT / "README.md")
    assert "docs/cli.md" in links and "docs/reproduction/fig2.png" in links


def test_no_file_outside_tests_speaks_of_when_or_by_whom_it_was_written():
    found = []
    for path in _repository_files():
        rel = path.relative_to(ROOT)
        if rel.parts[0] == "tests" or (rel.parts[0] == "docs" and len(rel.parts) > 2
                                       and rel.parts[1].startswith("sweep-")):
            continue  # tests, and the sweeps' data files
        data = path.read_bytes()
        if b"\0" in data[:8192]:
            continue  # binary
        text = data.decode("utf-8", errors="replace").lower()
        for n, line in enumerate(text.splitlines(), 1):
            found += [f"{rel}:{n}: {p!r}" for p in SESSION_TALK if p in line]
    assert not found, "session talk outside tests/:\n" + "\n".join(found)
