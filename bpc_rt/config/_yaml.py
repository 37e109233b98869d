"""YAML text to plain data, strictly: YAML 1.2 numbers, no duplicate keys, bounded size.

PyYAML reads YAML 1.1, where ``1e6`` and ``1.0e6`` are strings, a repeated
key silently keeps its last value, and an alias may expand a few hundred
bytes into billions of nodes. This loader (libyaml's parser when it is
installed) fixes all three before any value reaches the schema:

- floats follow the YAML 1.2 core schema (``1e6``, ``1.0e6``, ``.5``, ``.inf``);
- a key given twice in one mapping is an error naming the key and both lines;
- the document is refused when its node graph, with every alias expanded,
  exceeds ``MAX_NODES``, or when it has more than ``MAX_ALIASES`` aliases;
- the text itself is refused beyond ``MAX_FILE_BYTES``.
"""

from __future__ import annotations

import re

import yaml

from ..errors import ConfigError

__all__ = ["MAX_ALIASES", "MAX_FILE_BYTES", "MAX_NODES", "parse_yaml"]

MAX_FILE_BYTES = 1 << 20   # a configuration is a few kB; 1 MiB parses in well under 2 s
MAX_NODES = 100_000        # scalars, lists and mappings, with every alias expanded
MAX_ALIASES = 100

_Base = getattr(yaml, "CSafeLoader", yaml.SafeLoader)

_FLOAT_12 = re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*\.[0-9_]*|\.[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)?
                           |[-+]?[0-9][0-9_]*[eE][-+]?[0-9]+
                           |[-+]?\.(?:inf|Inf|INF)
                           |\.(?:nan|NaN|NAN))$""", re.VERBOSE)


class _StrictLoader(_Base):
    """SafeLoader with YAML 1.2 floats and duplicate keys refused."""

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            if isinstance(key_node, yaml.ScalarNode):
                key = key_node.value
                line = key_node.start_mark.line + 1
                if key in seen:
                    raise ConfigError([f"line {line}: key {key!r} given twice in one mapping "
                                       f"(first on line {seen[key]}); remove one"])
                seen[key] = line
        return super().construct_mapping(node, deep=deep)


_StrictLoader.yaml_implicit_resolvers = {
    k: list(v) for k, v in _Base.yaml_implicit_resolvers.items()}
for _ch in "-+0123456789.":
    _StrictLoader.yaml_implicit_resolvers.setdefault(_ch, []).insert(
        0, ("tag:yaml.org,2002:float", _FLOAT_12))


def _check_budget(root) -> None:
    """Refuse a node graph that is recursive or too large once its aliases expand.

    ``root`` is the composed document; an alias is the same node object
    reached a second time. Sizes are memoised, so this is linear in the
    distinct nodes even when the expanded size is astronomical.
    """
    size: dict[int, int] = {}
    busy: set[int] = set()
    aliases = 0
    stack = [(root, False)]
    while stack:
        node, done = stack.pop()
        nid = id(node)
        if done:
            busy.discard(nid)
            if isinstance(node, yaml.SequenceNode):
                kids = node.value
            elif isinstance(node, yaml.MappingNode):
                kids = [n for kv in node.value for n in kv]
            else:
                kids = []
            size[nid] = 1 + sum(size[id(k)] for k in kids)
            if size[nid] > MAX_NODES:
                break
            continue
        if nid in size:
            aliases += 1
            continue
        if nid in busy:
            line = node.start_mark.line + 1
            raise ConfigError([f"line {line}: an alias refers to itself (recursive anchor); "
                               f"a configuration is a tree"])
        busy.add(nid)
        stack.append((node, True))
        if isinstance(node, yaml.SequenceNode):
            kids = node.value
        elif isinstance(node, yaml.MappingNode):
            kids = [n for kv in node.value for n in kv]
        else:
            kids = []
        for k in reversed(kids):
            if id(k) in size:
                aliases += 1
            elif id(k) in busy:
                line = k.start_mark.line + 1
                raise ConfigError([f"line {line}: an alias refers to itself (recursive "
                                   f"anchor); a configuration is a tree"])
            else:
                stack.append((k, False))
        if aliases > MAX_ALIASES:
            break
    total = size.get(id(root), MAX_NODES + 1)
    if aliases > MAX_ALIASES:
        raise ConfigError([f"more than {MAX_ALIASES} aliases (*name); write the values out"])
    if total > MAX_NODES:
        raise ConfigError([f"more than {MAX_NODES} YAML nodes once aliases are expanded; "
                           f"a configuration is a few hundred"])


def parse_yaml(text: str, source: str | None = None):
    """YAML text to plain data; ConfigError (one line, with the line number) if it is not."""
    if len(text) > MAX_FILE_BYTES:
        raise ConfigError([f"{len(text)} characters is too large for a configuration "
                           f"(at most {MAX_FILE_BYTES})"], source)
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_budget(node)
        return loader.construct_document(node)
    except ConfigError as exc:
        raise ConfigError(exc.errors, source) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError([f"{where}not valid YAML: {problem}"], source) from None
    except (ValueError, OverflowError, RecursionError) as exc:
        raise ConfigError([f"not valid YAML: {type(exc).__name__}: {exc}"], source) from None
    finally:
        loader.dispose()
