"""A CityGML byte stream cut into ~1 MB runs of whole top-level members, each parsed at once.

libxml2's ``fromstring`` over a run costs about half of what ``iterparse``'s push parser and
event machinery do; the reader falls back to ``iterparse`` wherever a run cannot be cut
exactly (see ``CityGMLStream._split_members``).
"""

from __future__ import annotations

import operator
import re
from collections.abc import Iterator
from typing import Any

from lxml import etree

_MEMBER_START = re.compile(rb"<((?:[A-Za-z_][\w.-]*:)?)(cityObjectMember|featureMember)[\s>]")
_ROOT_START = re.compile(rb"<([A-Za-z_][\w.:-]*)")
_XML_SPACE = b" \t\r\n"


class Runs:
    """A CityGML byte stream as parsed runs of whole top-level elements: each yielded root
    holds the run (the first one the document's head too); None where no exact cut can be
    made (see ``CityGMLStream._split_members``). Blocks are read as needed: flat memory."""

    BLOCK = 1 << 20  # bytes read at a time, and the least bytes in a run
    LIMIT = 64 << 20  # a longer run without a member end tag: left to iterparse

    def __init__(self, fh: Any):
        self.fh = fh
        self.buf = b""
        self.pos = 0
        # the options of _iterparse; one parser per document (lxml parsers are not shared
        # between threads)
        self.parser = etree.XMLParser(resolve_entities=False, no_network=True, load_dtd=False,
                                      huge_tree=False, remove_comments=True, remove_pis=True,
                                      remove_blank_text=True)

    def _more(self) -> bool:
        data = self.fh.read(self.BLOCK)
        if not data:
            return False
        self.buf = self.buf[self.pos:] + data
        self.pos = 0
        return True

    def __iter__(self) -> Iterator[etree._Element | None]:
        while len(self.buf) < 2 * self.BLOCK and self._more():
            pass
        m = _MEMBER_START.search(self.buf)
        root = _ROOT_START.search(self.buf, 0, m.start()) if m else None
        if m is None or root is None:
            yield None
            return
        end = b"</" + m.group(1) + m.group(2) + b">"
        close = b"</" + root.group(1) + b">"
        run = self._cut(end, close)
        if run is None:
            yield None
            return
        doc = etree.fromstring(run + close, self.parser)
        local = etree.QName(doc).localname
        qname = f"{doc.prefix}:{local}" if doc.prefix else local
        if (doc.getroottree().docinfo.encoding or "").lower() != "utf-8" or \
                f"</{qname}>".encode() != close:
            yield None
            return
        yield doc
        prefix = (f"<{qname}" + "".join(f' xmlns{":" + p if p else ""}="{_escape(uri)}"'
                                        for p, uri in doc.nsmap.items()) + ">").encode()
        del doc
        while self.pos < len(self.buf) or self._more():
            run = self._cut(end, close)
            if run is None:
                yield None
                return
            yield etree.fromstring(prefix + run + close, self.parser)

    def _cut(self, end: bytes, close: bytes) -> bytes | None:
        """The next run: up to a member end tag at least BLOCK bytes on, or the rest of the
        document without the root's end tag; None when neither is there."""
        stop = self.buf.find(end, self.pos + self.BLOCK)
        while stop < 0:
            if len(self.buf) - self.pos > self.LIMIT:
                return None
            if not self._more():
                rest = self.buf[self.pos:].rstrip(_XML_SPACE)
                self.pos = len(self.buf)
                return rest[:-len(close)] if rest.endswith(close) else None
            stop = self.buf.find(end, self.pos + self.BLOCK)
        stop += len(end)
        run = self.buf[self.pos:stop]
        self.pos = stop
        return run


def _escape(value: str) -> str:
    """An attribute value's text for double quotes (xml.sax.saxutils would import urllib)."""
    return value.replace("&", "&amp;").replace("<", "&lt;").replace('"', "&quot;")


def top_level_members(root: etree._Element, tags: list[str]) -> list[etree._Element] | None:
    """The ``tags`` elements (the reader's ``ITER_TAGS``) of a parsed run when they are just
    the root's children (members, appearance members), found by one C-level ``iter``: then
    document order is ``iterparse``'s order. None when anything is nested (the head's
    envelope, an Orientable surface, a member in a member): ``iterwalk``'s end events give that
    order.
    """
    tagged = list(root.iter(tags))
    if len(tagged) == len(root) and all(map(operator.is_, tagged, root)):
        return tagged
    return None


def free_element(el: etree._Element) -> None:
    """Free a processed element and its already-processed siblings (flat memory)."""
    el.clear(keep_tail=False)
    parent = el.getparent()
    if parent is not None:
        while el.getprevious() is not None:
            del parent[0]

