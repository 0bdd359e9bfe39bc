"""Griffe extension for the API pages: render a docstring as plain text where numpy parsing fails.

lfdeconv's docstrings use numpy sections (``Parameters``, ``Attributes``) and reST roles in prose.
A section whose lines are prose rather than ``name : text`` entries (a ``Modules`` overview, a
paragraph after ``Attributes``) gives entries without a name, which the mkdocstrings templates
cannot render, or complaints that would fail the strict build. Such a docstring is shown as text instead (its section headers become bold
lines, which no parser reads as sections); every other docstring keeps its numpy rendering.
"""
from __future__ import annotations

import logging
import re

import griffe

_NAME = re.compile(r"^[A-Za-z_*][\w.*]*(\s*,\s*[A-Za-z_*][\w.*]*)*$")
_NAMED = {"parameters", "other parameters", "attributes", "modules", "classes", "functions",
          "type aliases", "raises", "warns"}


class _Count(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.count = 0

    def emit(self, record: logging.LogRecord) -> None:
        self.count += 1


def _is_clean(docstring: griffe.Docstring) -> bool:
    """Whether numpy parsing reads this docstring without complaint and every entry has a name."""
    counter = _Count()
    trial = logging.getLogger("lfdeconv.docs.griffe_trial")
    trial.handlers, trial.propagate = [counter], False  # the trial parse must not print its complaints
    shared = griffe.logger._logger  # griffe's one logger (mkdocstrings patches it to MkDocs' log)
    griffe.logger._logger = trial
    try:
        sections = docstring.parse(griffe.Parser.numpy, **(docstring.parser_options or {}))
    except Exception:
        return False
    finally:
        griffe.logger._logger = shared
    if counter.count:
        return False
    for section in sections:
        if section.kind.value in _NAMED:
            for item in section.value:
                name = getattr(item, "name", None) or getattr(getattr(item, "annotation", None), "name", "x")
                if not _NAME.match(str(name)):
                    return False
    return True


_HEADER = re.compile(r"^(\s*)(\S[^\n]*)\n\s*-{3,}\s*$", re.MULTILINE)


class LenientDocstrings(griffe.Extension):
    """Show as text the docstrings whose numpy sections hold prose."""

    def on_instance(self, *, obj: griffe.Object, **kwargs) -> None:
        if obj.docstring is not None and not _is_clean(obj.docstring):
            obj.docstring.value = _HEADER.sub(r"\1**\2**\n", obj.docstring.value)
