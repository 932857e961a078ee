"""Generated sections of the docs: the text between a pair of HTML comment markers, replaced by what the code says."""

from __future__ import annotations


def markers(name: str) -> tuple[str, str]:
    """The begin and end markers of the section `name` (e.g. 'fault_table_markdown()')."""
    return f"<!-- BEGIN {name} -->\n", f"<!-- END {name} -->"


def replace_section(doc: str, name: str, text: str) -> str:
    """doc with the section `name` holding text; ValueError naming the section when its markers are missing."""
    begin, end = markers(name)
    if begin not in doc or end not in doc:
        raise ValueError(f"the document has no section {name!r} (markers {begin.strip()} ... {end})")
    head, rest = doc.split(begin, 1)
    _, tail = rest.split(end, 1)
    return head + begin + text + end + tail
