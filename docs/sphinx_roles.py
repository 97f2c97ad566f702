"""A Griffe extension for the API pages: the docstrings' Sphinx roles as Markdown code spans.

The package's docstrings cross-reference in Sphinx style (``:class:`~scenecl.mapping.Volume```);
mkdocstrings renders them as Markdown, where the role would show as text. A leading ``~`` keeps
the last name only, as in Sphinx.
"""

import re

import griffe

ROLE = re.compile(r":(?:attr|class|data|exc|func|meth|mod|obj):`(~?)([^`]+)`")


def _code_span(m: re.Match) -> str:
    name = m.group(2).rsplit(".", 1)[-1] if m.group(1) else m.group(2)
    return f"`{name}`"


class SphinxRoles(griffe.Extension):
    def on_object(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None:
            obj.docstring.value = ROLE.sub(_code_span, obj.docstring.value)
