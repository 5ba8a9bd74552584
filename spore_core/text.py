"""Bounded text for messages built from input (files, messages, backends): one place for it.

An error or diagnostics text may quote what it was given; a hostile or damaged input (a mask with millions of
labels, a megabyte topic name, a backend exception holding whole arrays) must not turn into a megabyte message.
"""

from __future__ import annotations

import reprlib
from typing import Any

_REPR = reprlib.Repr()
_REPR.maxstring = _REPR.maxother = 80
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8
_REPR.maxlevel = 3


#: default longest text, characters (a diagnostics value, a log line)
MAX_TEXT_CHARS = 256


def bounded(text: Any, limit: int = MAX_TEXT_CHARS) -> str:
    """``str(text)`` cut to at most ``limit`` characters, saying how long it was (``"... (N chars)"``)."""
    text = str(text)
    if len(text) <= limit:
        return text
    tail = f"... ({len(text)} chars)"
    return text[: max(0, limit - len(tail))] + tail


def short_repr(value: Any) -> str:
    """``repr(value)`` bounded to a few hundred characters (long strings, lists, mappings and deep nesting are
    elided with "..."), for error messages about values read from files."""
    return _REPR.repr(value)
