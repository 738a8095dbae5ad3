"""The README and the documentation site: the README stays short and its links resolve,
the site builds with ``mkdocs build --strict`` (a broken link or anchor, a missing page or
a docstring mkdocstrings cannot render fails it), and the architecture page names every
module of the package."""
from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
DOCS = REPO / "docs"
MAX_README_LINES = 300

# [text](target) and ![alt](target); the target ends at whitespace or ")"
LINK = re.compile(r"!?\[[^\]]*\]\(\s*([^)\s]+)(?:\s+\"[^\"]*\")?\s*\)")


def _relative_links(text: str) -> list[str]:
    """Link targets that point into the repository (no scheme, no pure anchor)."""
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def _installed(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is not None
    except ModuleNotFoundError:  # the parent package is missing
        return False


def test_readme_is_at_most_300_lines():
    n = len(README.read_text(encoding="utf-8").splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines; move detail into docs/"


def test_every_relative_readme_link_points_at_a_file():
    links = _relative_links(README.read_text(encoding="utf-8"))
    assert links, "no relative links found in README.md: the link pattern is broken"
    missing = [t for t in links if not (REPO / t).exists()]
    assert not missing, f"README.md links to files that do not exist: {missing}"


def test_link_pattern_finds_links_and_skips_urls_and_anchors():
    text = '[a](docs/x.md#s) ![b](docs/f.png "t") [c](https://e.org/y) [d](#top) [e](mailto:a@b.c)'
    assert _relative_links(text) == ["docs/x.md", "docs/f.png"]


def test_architecture_page_names_every_module():
    """docs/architecture.md describes the code as it is: a module added to (or renamed in)
    mobile_nn/ must appear on it."""
    page = (DOCS / "architecture.md").read_text(encoding="utf-8")
    pkg = REPO / "mobile_nn"
    names = {p.name for p in pkg.glob("*.py") if p.name != "__init__.py"}
    names |= {f"{p.name}/" for p in pkg.iterdir() if p.is_dir() and (p / "__init__.py").is_file()}
    missing = sorted(n for n in names if f"`{n}`" not in page and f"`mobile_nn/{n}`" not in page)
    assert not missing, f"docs/architecture.md does not name {missing}"


@pytest.mark.parametrize("path", [README, *sorted(DOCS.rglob("*.md"))], ids=lambda p: str(p.relative_to(REPO)))
def test_user_docs_cite_no_issue_numbers(path):
    text = path.read_text(encoding="utf-8")
    hits = re.findall(r"\bissues?[ -]#?\d+", text, re.I)
    assert not hits, f"{path.name} cites {hits}; history belongs in CHANGELOG.md"


def test_mkdocs_build_strict(tmp_path):
    missing = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python") if not _installed(m)]
    if missing:
        pytest.skip(f"the docs extra is not installed ({', '.join(missing)} missing): pip install -e '.[docs]'")
    env = dict(os.environ, NO_MKDOCS_2_WARNING="1")
    # cwd = the repo: the snippets extension includes README sections relative to it
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict",
                           "-f", str(REPO / "mkdocs.yml"), "-d", str(tmp_path / "site")],
                          cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"mkdocs build --strict failed:\n{proc.stdout}\n{proc.stderr}"
    assert (tmp_path / "site" / "index.html").is_file()
    assert (tmp_path / "site" / "api" / "control" / "index.html").is_file()
