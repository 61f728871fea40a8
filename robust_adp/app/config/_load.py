"""Reading TOML configs: `extends` and `--set` overrides, with one-line errors.

Every file read (a config, its `extends` parents, a sweep or tuning spec) must be a regular
file of at most `MAX_FILE_BYTES`; tables and arrays nest at most `MAX_DEPTH` levels, and an
`extends` chain holds at most `MAX_EXTENDS` configs, so that no input reaches Python's
recursion limit or the machine's memory.
"""

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

from ...engine import NotARegularFile, read_regular_file

MAX_FILE_BYTES = 64 * 2**20
MAX_DEPTH = 64
MAX_EXTENDS = 64


class ConfigError(ValueError):
    """A bad config; `str(error)` is one line naming the key and what is wrong."""


def nesting_depth(value) -> int:
    """How many tables and arrays `value` nests (a number: 0, `[1]`: 1, `{a = [1]}`: 2),
    counted level by level, without recursion."""
    depth, level = 0, [value]
    while True:
        inner = []
        for item in level:
            if isinstance(item, dict):
                inner.extend(item.values())
            elif isinstance(item, list):
                inner.extend(item)
            else:
                continue
            inner.append(None)  # the container itself counts, even empty
        if not inner:
            return depth
        depth += 1
        level = inner


def _merge(base: dict, update: dict) -> dict:
    merged = copy.deepcopy(base)
    for key, value in update.items():
        same_kind = isinstance(value, dict) and value.get("kind", None) in (
            None,
            (merged.get(key) or {}).get("kind") if isinstance(merged.get(key), dict) else None,
        )
        if isinstance(value, dict) and isinstance(merged.get(key), dict) and same_kind:
            # A table that changes its `kind` replaces the parent's table instead of merging.
            merged[key] = _merge(merged[key], value)
        else:
            merged[key] = copy.deepcopy(value)
    return merged


_TOO_DEEP = f"tables and arrays nested deeper than {MAX_DEPTH} levels"


def load_toml(path: Path, error_type: type[Exception], what: str) -> dict:
    """Parse a TOML file (a regular file of at most `MAX_FILE_BYTES`, nesting at most
    `MAX_DEPTH` levels), turning every way of failing into one line of `error_type`."""
    try:
        document = tomllib.loads(read_regular_file(path, MAX_FILE_BYTES).decode())
    except FileNotFoundError:
        raise error_type(f"{path}: no such {what}") from None
    except NotARegularFile as error:
        raise error_type(f"{path}: cannot read a {what} from it ({error})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as error:
        raise error_type(f"{path}: not valid TOML ({error})") from None
    except RecursionError:
        raise error_type(f"{path}: {_TOO_DEEP}") from None
    except OSError as error:
        raise error_type(f"{path}: cannot read ({error.strerror})") from None
    if nesting_depth(document) > MAX_DEPTH:
        raise error_type(f"{path}: {_TOO_DEEP}")
    return document


def read_raw(path: str | Path, _seen: tuple = ()) -> dict:
    """Read a TOML file, resolving `extends = "other.toml"` (relative to the file); the
    `plugins` of a config and of the one it extends are both imported."""
    path = Path(path)
    # Read first: a missing or unreadable file (a symlink loop among them) is reported by
    # `load_toml` as one line, where `resolve` would raise on the loop.
    raw = load_toml(path, ConfigError, "config file")
    if path.resolve() in _seen:
        raise ConfigError(f"{path}: 'extends' forms a cycle")
    if len(_seen) >= MAX_EXTENDS:
        raise ConfigError(f"{path}: 'extends' chains more than {MAX_EXTENDS} configs")
    parent = raw.pop("extends", None)
    plugins = raw.get("plugins")
    if isinstance(plugins, list):
        # Plugin files are relative to the config that names them, like `extends`.
        raw["plugins"] = [
            str((path.parent / p).absolute()) if isinstance(p, str) and p.endswith(".py") else p
            for p in plugins
        ]
    if parent is None:
        return raw
    if not isinstance(parent, str) or not parent.strip():
        raise ConfigError(f"{path}: extends must be a file name, got {parent!r}")
    base = read_raw(path.parent / parent, _seen + (path.resolve(),))
    merged = _merge(base, raw)
    if isinstance(base.get("plugins"), list) and isinstance(plugins, list):
        merged["plugins"] = base["plugins"] + [
            p for p in raw["plugins"] if p not in base["plugins"]
        ]
    return merged


def parse_value(text: str, key: str = "") -> Any:
    """A `--set` value: one TOML value (numbers, booleans, arrays, quoted strings), else a
    string. `ConfigError` naming `key` where the text holds more than one value (another
    `key = value` or a table header after a newline: all but the first would be dropped) or
    nests deeper than `MAX_DEPTH` levels."""
    try:
        document = tomllib.loads(f"v = {text}")
    except tomllib.TOMLDecodeError:
        if "\n" in text or "\r" in text:
            document = None
        else:
            lowered = text.strip().lower()
            if lowered in ("nan", "+nan", "-nan"):
                return math.nan
            return text
    except RecursionError:
        raise ConfigError(f"--set {key}: {_TOO_DEEP}") from None
    if document is None or list(document) != ["v"]:
        raise ConfigError(
            f"--set {key}: the value is more than one TOML value (a line break, another "
            "key or a table header); give one key=value per --set"
        )
    value = document["v"]
    if nesting_depth(value) > MAX_DEPTH:
        raise ConfigError(f"--set {key}: {_TOO_DEEP}")
    return value


def apply_overrides(raw: dict, overrides: list[str]) -> dict:
    """Apply `dotted.key=value` overrides; indices into lists are allowed (`learner.Q.0.1=3`)."""
    raw = copy.deepcopy(raw)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        key, text = item.split("=", 1)
        parts = key.strip().split(".")
        if not all(parts):
            raise ConfigError(f"--set {item!r}: empty key")
        if len(parts) > MAX_DEPTH:
            raise ConfigError(f"--set {key[:40]}...: a key of more than {MAX_DEPTH} parts")
        value = parse_value(text, key.strip())
        node = raw
        for depth, part in enumerate(parts[:-1]):
            here = ".".join(parts[: depth + 1])
            if isinstance(node, list):
                if not part.isdigit() or int(part) >= len(node):
                    raise ConfigError(
                        f"--set {key}: {here} is not a valid index (the list has "
                        f"{len(node)} entries)"
                    )
                node = node[int(part)]
            elif isinstance(node, dict):
                if part not in node:
                    node[part] = {}
                node = node[part]
            else:
                raise ConfigError(f"--set {key}: {here} is a value, not a table")
        last = parts[-1]
        if not isinstance(node, dict | list):
            raise ConfigError(f"--set {key}: {'.'.join(parts[:-1])} is a value, not a table")
        if isinstance(node, list):
            if not last.isdigit() or int(last) >= len(node):
                raise ConfigError(
                    f"--set {key}: {last} is not a valid index (the list has {len(node)} entries)"
                )
            node[int(last)] = value
        elif last == "kind" and node.get("kind", value) != value:
            # A new kind replaces the table: the old kind's keys do not carry over.
            node.clear()
            node[last] = value
        else:
            node[last] = value
    return raw
