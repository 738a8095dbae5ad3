"""MkDocs hook: the docstrings cross-reference with Sphinx roles (:class:`~a.b.C`), which
mkdocstrings renders literally; show them as code, shortened as Sphinx would for ``~``."""
from __future__ import annotations

import re

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|attr|data|exc|obj):<code>(~?)([^<]*)</code>")


def _code(match: re.Match) -> str:
    tilde, target = match.groups()
    return f"<code>{target.rsplit('.', 1)[-1] if tilde else target}</code>"


def on_page_content(html: str, **kwargs) -> str:
    return ROLE.sub(_code, html)
