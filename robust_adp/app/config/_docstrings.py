"""What each config key means, read from the `**Arguments:**` section of its Module's
docstring (the one place it is written)."""

import inspect
import re

_SECTION = "**Arguments:**"
# The names a bullet starts with, before its first colon: `` `kc`, `normaliser` (`v`) ``.
_HEAD = re.compile(r"^(?P<head>(?:`\w+`[^:`]*?)+):\s+(?P<text>.*)$", re.S)
_NAME = re.compile(r"`(\w+)`")
# A bullet that describes several arguments in turn: `` `t1`: the end time; `t0`: ... ``.
_NEXT = re.compile(r";\s+(?=`\w+`:\s)")


def _bullets(doc: str) -> list[str]:
    """The bullets of the docstring's arguments section, each joined onto one line."""
    if _SECTION not in doc:
        return []
    bullets: list[str] = []
    for line in doc.split(_SECTION, 1)[1].splitlines():
        if line.startswith("- "):
            bullets.append(line[2:].strip())
        elif bullets and line.startswith(" ") and line.strip():
            bullets[-1] += " " + line.strip()
        elif line.strip() and bullets:
            break  # the paragraph after the section
    return bullets


def _plain(text: str) -> str:
    return " ".join(text.replace("`", "").split())


def argument_texts(cls: type) -> dict[str, str]:
    """What each argument of `cls` is, by name, as its docstring's `**Arguments:**` section
    says: the text of the bullet that starts with the name alone (`- `ks`: proportional
    gain`), else the whole bullet that names it first among several (`- `kc`, `ka1`: learning
    gains`), else the whole bullet that mentions it (`- `adaptive`: ... with `rtol``); a
    bullet may describe several in turn (`- `t1`: the end time; `t0`: the start`).
    Backticks are left out; an argument the section does not name is absent."""
    out: dict[str, str] = {}
    mentioned: dict[str, str] = {}
    for bullet in _bullets(inspect.getdoc(cls) or ""):
        for part in _NEXT.split(bullet):
            match = _HEAD.match(part)
            head = _NAME.findall(match["head"]) if match else []
            if len(head) == 1 and match["head"].strip() == f"`{head[0]}`":
                out.setdefault(head[0], _plain(match["text"]))
            else:
                for name in head:
                    out.setdefault(name, _plain(part))
        for name in _NAME.findall(bullet):
            mentioned.setdefault(name, _plain(bullet))
    return {**mentioned, **out}


def key_meanings() -> dict[str, dict[str, dict[str, str]]]:
    """What each key of each kind means, in the layout of `kinds` (table -> kind -> key ->
    text), for the keys the Modules' docstrings describe (`argument_texts`)."""
    from ._build import constructor_parameters, kind_classes

    out = {}
    for table, entries in kind_classes().items():
        out[table] = {}
        for kind, cls in entries.items():
            texts = argument_texts(cls)
            out[table][kind] = {
                key: texts[key] for key in constructor_parameters(cls) if key in texts
            }
    return out
