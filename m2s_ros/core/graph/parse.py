"""Parse what a VLM writes into an assembly tree or a Stage I part list, without eval.

Real replies carry code fences, prose around the answer, a JSON *string* that holds the list, Python-style
literals (single quotes, True/None), trailing commas and stray quotes inside names. The approach: unwrap string
layers and fences, find balanced bracket spans, and read them with a small tolerant literal reader.
"""
from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, Iterable

from .tree import Nested, TreeError, collapse_wrappers, validation_errors


class ParseError(ValueError):
    """The reply holds no readable answer; the message says why."""


# ----------------------------------------------------------------------------------------------------------------
# A tolerant literal reader: JSON or Python literals, trailing commas, bare words as strings.
# ----------------------------------------------------------------------------------------------------------------

_WORDS = {"true": True, "false": False, "null": None, "none": None}
_NUM = re.compile(r"-?\d+(\.\d+)?([eE][-+]?\d+)?")


class _Reader:
    def __init__(self, text: str):
        self.s = text
        self.i = 0

    def error(self, what: str) -> ParseError:
        lo = max(0, self.i - 20)
        return ParseError(f"{what} at character {self.i} near {self.s[lo:self.i + 20]!r}")

    def ws(self) -> None:
        while self.i < len(self.s) and (self.s[self.i].isspace()):
            self.i += 1
        # Python/JS comments do appear in model output.
        if self.s.startswith("#", self.i) or self.s.startswith("//", self.i):
            while self.i < len(self.s) and self.s[self.i] != "\n":
                self.i += 1
            self.ws()

    def value(self) -> Any:
        self.ws()
        if self.i >= len(self.s):
            raise self.error("unexpected end of text")
        c = self.s[self.i]
        if c in "[(":
            return self.seq("]" if c == "[" else ")")
        if c == "{":
            return self.obj()
        if c in "\"'":
            return self.string()
        m = _NUM.match(self.s, self.i)
        if m:
            self.i = m.end()
            txt = m.group(0)
            return float(txt) if (m.group(1) or m.group(2)) else int(txt)
        m = re.compile(r"[A-Za-z_][A-Za-z0-9_ \-]*").match(self.s, self.i)
        if m:
            self.i = m.end()
            word = m.group(0).strip()
            return _WORDS.get(word.lower(), word)
        raise self.error(f"unexpected character {c!r}")

    def seq(self, close: str) -> list:
        self.i += 1
        out: list = []
        while True:
            self.ws()
            if self.i >= len(self.s):
                raise self.error(f"missing {close!r}")
            if self.s[self.i] == close:
                self.i += 1
                return out
            out.append(self.value())
            self.ws()
            if self.i < len(self.s) and self.s[self.i] == ",":
                self.i += 1
            elif self.i < len(self.s) and self.s[self.i] != close:
                raise self.error(f"expected ',' or {close!r}")

    def obj(self) -> dict:
        self.i += 1
        out: dict = {}
        while True:
            self.ws()
            if self.i >= len(self.s):
                raise self.error("missing '}'")
            if self.s[self.i] == "}":
                self.i += 1
                return out
            key = self.value()
            self.ws()
            if self.i >= len(self.s) or self.s[self.i] != ":":
                raise self.error("expected ':' after a key")
            self.i += 1
            out[str(key)] = self.value()
            self.ws()
            if self.i < len(self.s) and self.s[self.i] == ",":
                self.i += 1
            elif self.i < len(self.s) and self.s[self.i] != "}":
                raise self.error("expected ',' or '}'")

    def string(self) -> str:
        q = self.s[self.i]
        j = self.i + 1
        buf = []
        while j < len(self.s):
            ch = self.s[j]
            if ch == "\\" and j + 1 < len(self.s):
                nxt = self.s[j + 1]
                buf.append({"n": "\n", "t": "\t", '"': '"', "'": "'", "\\": "\\"}.get(nxt, nxt))
                j += 2
                continue
            if ch == q:
                # A quote that is not followed by a delimiter is a stray quote inside the name (6" leg).
                k = j + 1
                while k < len(self.s) and self.s[k] in " \t":
                    k += 1
                if k >= len(self.s) or self.s[k] in ",:]}),\n\r":
                    self.i = j + 1
                    return "".join(buf)
            buf.append(ch)
            j += 1
        raise self.error("unterminated string")


def read_literal(text: str) -> Any:
    """Read one JSON/Python literal that spans the whole text (surrounding space allowed)."""
    r = _Reader(text)
    v = r.value()
    r.ws()
    if r.i != len(r.s):
        raise r.error("trailing text after the literal")
    return v


# ----------------------------------------------------------------------------------------------------------------
# Finding the answer inside a reply
# ----------------------------------------------------------------------------------------------------------------

_FENCE = re.compile(r"```[a-zA-Z0-9_+-]*[ \t]*\n?(.*?)```", re.S)


def unwrap(text: str) -> str:
    """Peel JSON string layers (a file holding ``"\\n[ ... ]\\n"``) and return the text inside."""
    s = text.strip()
    for _ in range(3):
        if len(s) >= 2 and s[0] == '"' and s[-1] == '"':
            try:
                inner = json.loads(s)
            except ValueError:
                break
            if isinstance(inner, str):
                s = inner.strip()
                continue
        break
    return s


def _balanced_spans(s: str, open_ch: str, close_ch: str, quotes: bool = True) -> list[tuple[int, int]]:
    """Top-level balanced ``open_ch..close_ch`` spans, ignoring brackets inside quoted strings (``quotes``)."""
    spans = []
    depth = 0
    start = -1
    quote = ""
    i = 0
    while i < len(s):
        ch = s[i]
        if quote:
            if ch == "\\":
                i += 2
                continue
            if ch == quote or ch == "\n":
                quote = ""
        elif quotes and ch == '"' and depth > 0:
            quote = ch
        elif ch == open_ch:
            if depth == 0:
                start = i
            depth += 1
        elif ch == close_ch and depth > 0:
            depth -= 1
            if depth == 0:
                spans.append((start, i + 1))
        i += 1
    return spans


def _candidates(text: str, open_ch: str = "[", close_ch: str = "]") -> list[str]:
    s = unwrap(text)
    blocks = [m.group(1) for m in _FENCE.finditer(s)]
    # A fenced block is the model's stated answer; prose outside is a fallback.
    pools = [b for b in reversed(blocks)] + [_FENCE.sub(" ", s), s]
    out: list[str] = []
    for pool in pools:
        pool = unwrap(pool)
        # A stray quote in a name hides every bracket after it; then count brackets without quotes.
        spans = _balanced_spans(pool, open_ch, close_ch) or _balanced_spans(pool, open_ch, close_ch, quotes=False)
        # Longest first (a nested answer beats an inline "[3]"), the later one on ties.
        spans.sort(key=lambda ab: (-(ab[1] - ab[0]), -ab[0]))
        out.extend(pool[a:b] for a, b in spans)
    return out


def _to_part_id(x: Any) -> Any:
    """Accept 3, 3.0 and "3" as part 3; leave anything else for validation to name."""
    if isinstance(x, bool):
        return x
    if isinstance(x, float) and x.is_integer():
        return int(x)
    if isinstance(x, str) and re.fullmatch(r"\s*\d+\s*", x):
        return int(x)
    if isinstance(x, list):
        return [_to_part_id(c) for c in x]
    return x


def parse_tree_text(text: str) -> Nested:
    """The nested list a reply states, with part ids as ints (not yet validated against an item)."""
    if not text or not text.strip():
        raise ParseError("the reply is empty")
    # Python tuples are a fallback: parentheses in prose are common, so square brackets come first.
    cands = _candidates(text) + _candidates(text, "(", ")")
    if not cands:
        raise ParseError("no bracketed list in the reply")
    first_err: ParseError | None = None
    for c in cands:
        try:
            v = read_literal(c)
        except ParseError as e:
            first_err = first_err or e
            continue
        if isinstance(v, list):
            return _to_part_id(v)
    raise ParseError(f"no readable list in the reply: {first_err}")


def parse_tree(text: str, part_ids: Iterable[int] | int, *, collapse: bool = False) -> Nested:
    """Parse and validate against the item's parts; raises ParseError or TreeError with the precise reason.

    ``collapse`` removes single-child wrappers first (they add no step); off by default so that the re-ask loop
    can tell the model what it wrote.
    """
    tree = parse_tree_text(text)
    if collapse:
        tree = collapse_wrappers(tree)
        if not isinstance(tree, list):
            tree = [tree]
    errs = validation_errors(tree, part_ids)
    if errs:
        raise TreeError("; ".join(errs))
    return tree


# ----------------------------------------------------------------------------------------------------------------
# Stage I part lists
# ----------------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class PartEntry:
    """One labelled part: the name the model gave and its Set-of-Marks number (the part id)."""

    label: int
    name: str
    role: str = ""


_ENTRY_RE = re.compile(
    r"""["']?name["']?\s*:\s*["']?(?P<name>[^{}\n]*?)["']?\s*,\s*["']?(?:label|number|id)["']?\s*:\s*"""
    r"""(?P<num>\[[^\]]*\]|\d+)""")


def _entries_from_objects(objs: list, context: str) -> list[PartEntry]:
    out: list[PartEntry] = []
    for k, o in enumerate(objs):
        if not isinstance(o, dict):
            raise ParseError(f"{context} entry {k} is not an object: {o!r}")
        low = {str(key).lower(): v for key, v in o.items()}
        name = low.get("name")
        if name is None:
            raise ParseError(f"{context} entry {k} has no name: {o!r}")
        num = next((low[key] for key in ("label", "number", "numbers", "labels", "id") if key in low), None)
        if num is None:
            raise ParseError(f"{context} entry {k} ({name!r}) has no label")
        nums = num if isinstance(num, list) else [num]
        role = str(low.get("role", "") or "")
        for x in nums:
            pid = _to_part_id(x)
            if not isinstance(pid, int) or isinstance(pid, bool):
                raise ParseError(f"{context} entry {k} ({name!r}) has a label that is not a part number: {x!r}")
            out.append(PartEntry(label=pid, name=" ".join(str(name).split()), role=role))
    return out


def parse_part_list(text: str, n_parts: int | None = None) -> list[PartEntry]:
    """Stage I reply -> one entry per labelled part, sorted by label.

    Accepts ``[{"name": ..., "label": 3}]`` and the original ``{"name": ..., "number": [3, 4]}`` form (a number
    list names several identical parts). With ``n_parts`` it also checks that labels are in range and unique.
    """
    if not text or not text.strip():
        raise ParseError("the reply is empty")
    entries: list[PartEntry] | None = None
    err: Exception | None = None
    for c in _candidates(text):
        try:
            v = read_literal(c)
        except ParseError as e:
            err = err or e
            continue
        if isinstance(v, list) and v and all(isinstance(o, dict) for o in v):
            entries = _entries_from_objects(v, "part list")
            break
    if entries is None:
        # Last resort for objects broken beyond the reader (e.g. unescaped quotes mid-name): one regex per entry.
        found = list(_ENTRY_RE.finditer(unwrap(text)))
        if not found:
            raise ParseError(f"no part list (objects with name and label) in the reply{': ' + str(err) if err else ''}")
        entries = []
        for m in found:
            nums = re.findall(r"\d+", m.group("num"))
            name = " ".join(m.group("name").replace('"', " ").split())
            entries.extend(PartEntry(label=int(x), name=name) for x in nums)
    entries.sort(key=lambda e: e.label)
    if n_parts is not None:
        labels = [e.label for e in entries]
        bad = sorted({x for x in labels if not 0 <= x < n_parts})
        dup = sorted({x for x in labels if labels.count(x) > 1})
        missing = sorted(set(range(n_parts)) - set(labels))
        problems = []
        if bad:
            problems.append(f"labels out of range 0..{n_parts - 1}: {bad}")
        if dup:
            problems.append(f"labels given twice: {dup}")
        if missing:
            problems.append(f"labels missing: {missing}")
        if problems:
            raise ParseError("part list: " + "; ".join(problems))
    return entries


def parse_roles(text: str) -> dict[int, dict[str, Any]]:
    """Stage I (2) reply -> label -> {"role": str, "used": bool}; tolerant of the same mess as above."""
    for c in _candidates(text):
        try:
            v = read_literal(c)
        except ParseError:
            continue
        if isinstance(v, list) and v and all(isinstance(o, dict) for o in v):
            out: dict[int, dict[str, Any]] = {}
            for o in v:
                low = {str(k).lower(): x for k, x in o.items()}
                lab = _to_part_id(low.get("label", low.get("number")))
                labs = lab if isinstance(lab, list) else [lab]
                for x in labs:
                    if isinstance(x, int):
                        used = low.get("used", True)
                        out[x] = {"role": str(low.get("role", "") or ""),
                                  "used": bool(used) if not isinstance(used, str) else used.lower() != "false"}
            return out
    raise ParseError("no role table (objects with label and role) in the reply")


__all__ = ["ParseError", "TreeError", "PartEntry", "read_literal", "unwrap", "parse_tree_text", "parse_tree",
           "parse_part_list", "parse_roles"]
