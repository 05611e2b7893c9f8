"""Scenarios for users: the built-ins listed and shown, loading with errors that say what to
type, and a validation that reports every problem of a file at once.

The parser (:mod:`deepteams.common.model.scenario`) stops at the first problem and names its field;
this layer adds what a person needs: "did you mean H" for a misspelt key or table, the flag or
keyword that set an overridden value, and the whole list of a file's problems.

>>> from deepteams.agents.scenario_tools import did_you_mean
>>> did_you_mean("h", ["H", "bounds", "lambda", "penalty"])
'H'
>>> did_you_mean("rhcc", ["agents", "cost", "rhc", "team"])
'rhc'
>>> did_you_mean("zzz", ["H", "bounds"]) is None
True
"""

from __future__ import annotations

import copy
import difflib
import json
import re
import tomllib
from collections.abc import Iterable, Mapping
from importlib import resources
from pathlib import Path
from typing import Any

from deepteams.common.errors import ConfigError
from deepteams.common.model.scenario import Scenario, builtin_names, from_dict
from deepteams.common.structures import structure_of

__all__ = ["builtin_text", "describe", "builtins", "did_you_mean", "explain", "flag_overrides",
           "load_args", "load_scenario", "problems", "parse_overrides", "scenario_help", "to_toml"]

_UNKNOWN = re.compile(r"^unknown key; allowed keys here: (?P<allowed>.*)$")
_NOT_BUILTIN = re.compile(r"^'(?P<name>.*)' is neither a file nor a built-in scenario;")
_STEP = re.compile(r"^(?P<key>[^\[\]]+)?((?:\[\d+\])*)$")


def scenario_help(default: str | None = None) -> str:
    """The help of a command's SCENARIO argument, with the built-ins as installed."""
    return (f"a scenario TOML file or a built-in name ({', '.join(builtin_names())}; "
            "'deepteams scenarios list' says what each is)"
            + (f"; default {default}" if default else ""))


def builtin_text(name: str) -> str:
    """The TOML text of built-in scenario ``name`` (``deepteams scenarios show``)."""
    res = resources.files("deepteams.scenarios") / f"{name}.toml"
    if not res.is_file():
        guess = did_you_mean(name, builtin_names())
        raise ConfigError("<scenario>", f"{name!r} is not a built-in scenario"
                          + (f" (did you mean {guess}?)" if guess else "")
                          + "; built-ins: " + ", ".join(builtin_names()))
    return res.read_text()


def describe(text: str) -> str:
    """The first phrase of a scenario file's leading comment (up to the first ': ' or '. '
    outside parentheses).

    >>> describe("# Example 1, attacked case: robot 0 is attacked\\n# more\\nname = 'x'\\n")
    'Example 1, attacked case'
    >>> describe("# Cohesive cost (eq. 4): a ring\\n")
    'Cohesive cost (eq. 4)'
    """
    lines = []
    for line in text.splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    block = " ".join(lines)
    depth = 0
    for k, ch in enumerate(block):
        depth += (ch == "(") - (ch == ")")
        if depth == 0 and block[k:k + 2] in (": ", ". "):
            return block[:k]
    return block.rstrip(".")


def builtins() -> list[tuple[str, str]]:
    """(name, one line) of every built-in scenario, sorted by name."""
    return [(name, describe(builtin_text(name))) for name in builtin_names()]


def did_you_mean(word: str, choices: Iterable[str]) -> str | None:
    """The choice closest to ``word`` (same letters ignoring case first), or None."""
    choices = list(choices)
    same = [c for c in choices if c.lower() == word.lower()]
    if same:
        return same[0]
    close = difflib.get_close_matches(word, choices, n=1, cutoff=0.6)
    if close:
        return close[0]
    lowered = {c.lower(): c for c in choices}
    close = difflib.get_close_matches(word.lower(), list(lowered), n=1, cutoff=0.6)
    return lowered[close[0]] if close else None


def explain(exc: ConfigError, origins: Mapping[str, str] | None = None) -> ConfigError:
    """``exc`` with what a person should type: "did you mean" for an unknown key or table, and
    the flag (or keyword) that set an overridden value, from ``origins`` (dotted key -> how it
    was set, e.g. ``{"team.T": "--steps 10"}``)."""
    field, problem = exc.field, exc.problem
    unknown = m = _UNKNOWN.match(problem)
    if m:
        allowed = [a.strip() for a in m.group("allowed").split(",")]
        key = field.rsplit(".", 1)[-1]
        guess = did_you_mean(key, allowed)
        problem = "unknown key" + (f"; did you mean {guess}?" if guess else ";") \
            + f" allowed keys here: {', '.join(allowed)}"
    m = _NOT_BUILTIN.match(problem)
    if field == "<scenario>" and m:
        guess = did_you_mean(m.group("name"), builtin_names())
        if guess:
            problem = problem.replace(" nor a built-in scenario;",
                                      f" nor a built-in scenario (did you mean {guess}?);", 1)
    origins = dict(origins or {})
    if field in origins:
        problem += f" (set by {origins[field]})"
    elif origins and not unknown and field not in ("<file>", "<scenario>"):
        problem += " (with " + ", ".join(f"{how}, which sets {key}" for key, how in origins.items()) + ")"
    if (field, problem) == (exc.field, exc.problem):
        return exc
    out = ConfigError(field, problem)
    out.__cause__ = exc
    return out


def parse_overrides(overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """Dotted ``table.key`` overrides, checked: a key without its table (``n`` instead of
    ``team.n``) or an unknown table is a ConfigError naming it, with the likely key."""
    from deepteams.common.model.scenario import _SECTION_KEYS

    out: dict[str, Any] = {}
    if overrides is None:
        return out
    if not isinstance(overrides, Mapping):
        raise ConfigError("overrides", f"expected a dict of dotted keys such as {{'team.n': 10}}, "
                                       f"found {type(overrides).__name__}")
    every = [f"{t}.{k}" for t, keys in _SECTION_KEYS.items() for k in sorted(keys)]
    for dotted, value in overrides.items():
        parts = str(dotted).split(".")
        if len(parts) != 2 or not all(parts):
            bare = str(dotted).rsplit(".", 1)[-1]
            guess = did_you_mean(bare, [k.split(".")[1] for k in every])
            full = next((k for k in every if k.endswith(f".{guess}")), None) if guess else None
            raise ConfigError(f"overrides[{dotted!r}]",
                              "expected a dotted key table.key such as 'team.n'"
                              + (f"; did you mean {full!r}?" if full else ""))
        table, key = parts
        if table not in _SECTION_KEYS:
            guess = did_you_mean(table, _SECTION_KEYS)
            raise ConfigError(f"overrides[{dotted!r}]", f"unknown table {table!r}"
                              + (f"; did you mean {guess}?" if guess else "")
                              + f" Tables that take overrides: {', '.join(_SECTION_KEYS)}")
        if key not in _SECTION_KEYS[table]:
            guess = did_you_mean(key, _SECTION_KEYS[table])
            raise ConfigError(f"overrides[{dotted!r}]", f"unknown key {key!r} of [{table}]"
                              + (f"; did you mean {table}.{guess}?" if guess else "")
                              + f" Allowed: {', '.join(sorted(_SECTION_KEYS[table]))}")
        out[f"{table}.{key}"] = value
    return out


def flag_overrides(args: Any) -> tuple[dict[str, Any], dict[str, str]]:
    """A command's ``--n`` and ``--steps`` as overrides, and the flag that set each."""
    overrides, origins = {}, {}
    for flag, key in (("n", "team.n"), ("steps", "team.T")):
        value = getattr(args, flag, None)
        if value is not None:
            overrides[key], origins[key] = value, f"--{flag} {value}"
    return overrides, origins


def load_args(args: Any) -> Scenario:
    """The scenario of a command's parsed arguments (``scenario``, ``--n``, ``--steps``), with
    errors that name the flag that set a value."""
    return load_scenario(args.scenario, *flag_overrides(args))


# What every process of a run applies to the scenario's text itself (the recorder, a restart).
_RUNTIME_OVERRIDES = {"team.n", "team.T"}


def load_scenario(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None,
                  origins: Mapping[str, str] | None = None) -> Scenario:
    """:func:`deepteams.common.model.scenario.load` with :func:`explain`'s errors. With overrides
    other than n and T, the scenario's ``source`` is its TOML with them applied, so that what
    is recorded and loaded again (the recorder, ``analyze``) is the scenario that ran."""
    from deepteams.common.model.scenario import load

    overrides = parse_overrides(overrides)
    origins = {k: v for k, v in (origins or {}).items() if k in overrides}
    try:
        sc = load(name_or_path, overrides=overrides)
    except ConfigError as exc:
        raise explain(exc, origins) from exc
    if set(overrides) - _RUNTIME_OVERRIDES:
        data = tomllib.loads(sc.source)
        for dotted, value in overrides.items():
            if dotted not in _RUNTIME_OVERRIDES:
                table, key = dotted.split(".")
                data.setdefault(table, {})[key] = value
        sc = sc.replace(source=f"# {sc.name}, with overrides "
                        + ", ".join(f"{k} = {v!r}" for k, v in overrides.items()
                                    if k not in _RUNTIME_OVERRIDES) + "\n" + to_toml(data))
    return sc


def _value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if v != v:
            return "nan"
        if v in (float("inf"), float("-inf")):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)  # a TOML basic string
    if isinstance(v, Mapping):
        return "{ " + ", ".join(f"{_key(k)} = {_value(x)}" for k, x in v.items()) + " }"
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_value(x) for x in v) + "]"
    if hasattr(v, "tolist"):  # numpy scalars and arrays
        return _value(v.tolist())
    raise ConfigError("overrides", f"cannot write {type(v).__name__} {v!r} as TOML")


def _key(k: str) -> str:
    return k if re.fullmatch(r"[A-Za-z0-9_-]+", k) else json.dumps(k)


def to_toml(data: Mapping[str, Any], prefix: str = "") -> str:
    """Parsed TOML tables written back as TOML (no comments): ``tomllib.loads`` of the text
    gives ``data`` again.

    >>> print(to_toml({"name": "x", "team": {"n": 3}, "attacks": [{"kind": "dos", "agents": [0]}]}))
    name = "x"
    <BLANKLINE>
    [team]
    n = 3
    <BLANKLINE>
    [[attacks]]
    kind = "dos"
    agents = [0]
    <BLANKLINE>
    """
    def is_tables(v: Any) -> bool:
        return isinstance(v, list) and bool(v) and all(isinstance(x, Mapping) for x in v)

    lines = [f"{_key(k)} = {_value(v)}" for k, v in data.items()
             if not isinstance(v, Mapping) and not is_tables(v)]
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in data.items():
        name = f"{prefix}{_key(k)}"
        if isinstance(v, Mapping):
            out += f"\n[{name}]\n" + to_toml(v, f"{name}.").lstrip("\n")
        elif is_tables(v):
            for item in v:
                out += f"\n[[{name}]]\n" + to_toml(item, f"{name}.").lstrip("\n")
    return out


# ----------------------------------------------------------------------------- validation


def _path(field: str) -> list[str | int] | None:
    """``attacks[0].start`` -> ["attacks", 0, "start"]; None if it is not a path."""
    out: list[str | int] = []
    for part in field.split("."):
        m = _STEP.match(part)
        if not m:
            return None
        if m.group("key"):
            out.append(m.group("key"))
        out += [int(i) for i in re.findall(r"\[(\d+)\]", part)]
    return out or None


def _remove(data: Any, path: list[str | int]) -> bool:
    """Delete ``path`` from the parsed tables; False if it is not there."""
    node = data
    for step in path[:-1]:
        try:
            node = node[step]
        except (KeyError, IndexError, TypeError):
            return False
    last = path[-1]
    if isinstance(node, dict) and last in node:
        del node[last]
        return True
    if isinstance(node, list) and isinstance(last, int) and last < len(node):
        del node[last]
        return True
    return False


def problems(name_or_path: str | Path, overrides: Mapping[str, Any] | None = None,
             origins: Mapping[str, str] | None = None, *, limit: int = 50) -> list[ConfigError]:
    """Every problem of a scenario file at once (empty: it loads).

    The parser stops at the first problem; here each problem's key is removed and the rest
    parsed again, until the file parses or a removed key is one the parser cannot do without
    (a required key: its problem is already in the list)."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        try:
            text = p.read_text(encoding="utf-8")
        except OSError as exc:
            return [ConfigError("<file>", f"cannot read {p}: {exc.strerror}")]
        except UnicodeDecodeError:
            return [ConfigError("<file>", f"{p} is not a scenario (a TOML text file): it is not UTF-8 text")]
        name = p.stem
    else:
        text, name = builtin_text(str(name_or_path)), str(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        return [ConfigError("<file>", f"not valid TOML: {exc}")]
    try:
        overrides = parse_overrides(overrides)
    except ConfigError as exc:
        return [exc]
    for dotted, value in overrides.items():
        table, key = dotted.split(".")
        data.setdefault(table, {})[key] = value
    origins = {k: v for k, v in (origins or {}).items() if k in overrides}
    found: list[ConfigError] = []
    removed: set[str] = set()
    for _ in range(limit):
        try:
            sc = from_dict(copy.deepcopy(data), name=name)
            # What solve and run check next, building the team's structure (populations that
            # overlap or leave agents out, factors of 0, ...): valid only if that passes too.
            structure_of(sc)
            break
        except ConfigError as exc:
            if exc.field in removed:  # a required key we took out: reported already
                break
            found.append(explain(exc, origins))
            path = _path(exc.field)
            if path is None or not _remove(data, path):
                break
            removed.add(exc.field)
    return found
