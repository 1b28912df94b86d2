"""The one command-line mechanism of every recipe: ``[preset] [config=FILE] [key=value ...]``.

A value is typed by its dataclass field (``int``, ``float``, ``bool``, ``str``, ``Literal``, tuples,
lists, ``X | None``, nested dataclasses, ``dict`` entries); a bad one fails in one line that names the
key, what was expected and what came. An unknown key names the closest valid one. ``config=path``
(``.json`` or ``.toml``, parsed, never executed) sets keys that later ``key=value`` words override.
``--key value`` / ``--key=value`` / ``--flag`` / ``--no-flag`` spell the same keys (``-`` for ``_``).
Every field's meaning is its attribute docstring (the string literal under it), shown by ``--help``.

Example:
    >>> from stemvla.configs.train import TrainConfig
    >>> line = parse_command_line(["seed=3", "--optim.lr", "0.1"], TrainConfig())
    >>> cfg = apply_overrides(TrainConfig(), line.overrides)
    >>> cfg.seed, cfg.optim.lr
    (3, 0.1)
    >>> apply_overrides(TrainConfig(), {"seed": "ten"})
    Traceback (most recent call last):
    ...
    stemvla.configs.cli.ConfigError: seed: expected an int, got 'ten'
    >>> apply_overrides(TrainConfig(), {"optim.rl": "1"})
    Traceback (most recent call last):
    ...
    stemvla.configs.cli.ConfigError: unknown config key 'optim.rl'; the closest valid key is 'optim.lr' (--help lists them)
"""

# Our own small module rather than tyro / draccus: the documented commands use ``a.b=value`` words
# after a bare preset name, and ``model.<any model field>`` keys beside the recipe's own fields,
# neither of which those parsers spell.

from __future__ import annotations

import ast
import contextlib
import copy
import dataclasses
import difflib
import functools
import inspect
import json
import re
import textwrap
import tomllib
import types
import typing
from collections.abc import Callable, Collection, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from stemvla._checks import StemVLAInputError

__all__ = [
    "ConfigError",
    "CommandLine",
    "Key",
    "apply_overrides",
    "coerce",
    "config_keys",
    "field_docs",
    "format_help",
    "load_config_file",
    "parse_command_line",
    "prefixed",
    "restore",
    "type_name",
    "typed_entries",
    "usage",
    "wants_help",
]

HELP_WORDS = ("-h", "--help")
CONFIG_WORDS = ("config", "--config")
_TRUE, _FALSE = ("true", "yes", "on", "1"), ("false", "no", "off", "0")
_NONE = ("none", "null")


class ConfigError(StemVLAInputError):
    """A config key or value that does not exist or does not parse (one-line message)."""


@contextlib.contextmanager
def prefixed(prog: str) -> Iterator[None]:
    """Re-raise a :class:`ConfigError` with ``prog: `` in front, so the line names the recipe.

    Example:
        >>> with prefixed("evaluate"):
        ...     raise ConfigError("seed: expected an int, got 'x'")
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: evaluate: seed: expected an int, got 'x'
    """
    try:
        yield
    except ConfigError as exc:
        if str(exc).startswith(f"{prog}: "):
            raise
        raise ConfigError(f"{prog}: {exc}") from exc


# ------------------------------------------------------------------------------------------ types
def type_name(hint: Any) -> str:
    """How ``--help`` and the errors spell a field type.

    Example:
        >>> type_name(tuple[int, ...]), type_name(float | None), type_name(Literal["dit", "flow"])
        ('tuple[int, ...]', 'float | None', "'dit' | 'flow'")
    """
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin is Literal:
        return " | ".join(repr(a) for a in args)
    if origin in (types.UnionType, typing.Union):
        return " | ".join(type_name(a) for a in args)
    if origin in (tuple, list, dict):
        inner = ", ".join("..." if a is Ellipsis else type_name(a) for a in args)
        return f"{origin.__name__}[{inner}]" if args else origin.__name__
    if hint is type(None):
        return "None"
    if hint is Any:
        return "any"
    return getattr(hint, "__name__", str(hint))


def _expected(hint: Any) -> str:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if hint is int:
        return "an int"
    if hint is float:
        return "a float"
    if hint is bool:
        return "a bool (true/false)"
    if hint is str:
        return "a string"
    if origin is Literal:
        return f"one of {', '.join(repr(a) for a in args)}"
    if origin in (types.UnionType, typing.Union):
        return " or ".join("none" if a is type(None) else _expected(a) for a in args)
    if origin in (tuple, list):
        return f"a {type_name(hint)} such as (0,1) or 0,1"
    if origin is dict:
        return 'a JSON object such as {"a": 1}'
    return type_name(hint)


class _Bad(ValueError):
    pass


def coerce(key: str, value: Any, hint: Any) -> Any:
    """``value`` as the type ``hint`` names: command-line text is parsed (``literal_eval`` / JSON for
    containers, never ``eval``), typed values (a config file's) are checked; anything else fails in
    one line naming ``key``.

    Example:
        >>> coerce("tasks", "(1,2)", tuple[int, ...]), coerce("lr", 3, float), coerce("x", "none", int | None)
        ((1, 2), 3.0, None)
        >>> coerce("amp", "maybe", bool)
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: amp: expected a bool (true/false), got 'maybe'
    """
    try:
        return _coerce(value, hint)
    except _Bad:
        raise ConfigError(f"{key}: expected {_expected(hint)}, got {value!r}") from None


def _coerce(value: Any, hint: Any) -> Any:
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    text = value.strip() if isinstance(value, str) else None
    if hint is Any:
        return _literal(value) if text is not None else value
    if hint is type(None):
        if value is None or (text is not None and text.lower() in _NONE):
            return None
        raise _Bad
    if hint is bool:
        if isinstance(value, bool):
            return value
        if text is not None and text.lower() in _TRUE + _FALSE:
            return text.lower() in _TRUE
        raise _Bad
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        if text is not None and re.fullmatch(r"[+-]?\d+", text):
            return int(text)
        raise _Bad
    if hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        if text is not None:
            try:
                return float(text)
            except ValueError:
                raise _Bad from None
        raise _Bad
    if hint is str:
        if isinstance(value, str):
            return value
        raise _Bad
    if origin is Literal:
        for choice in args:
            if value == choice or (text is not None and not isinstance(choice, str) and _same(text, choice)):
                return choice
        raise _Bad
    if origin in (types.UnionType, typing.Union):
        if type(None) in args and (value is None or (text is not None and text.lower() in _NONE)):
            return None
        for arm in args:
            if arm is type(None):
                continue
            try:
                return _coerce(value, arm)
            except _Bad:
                pass
        raise _Bad
    if origin in (tuple, list):
        items = _sequence(value, text)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(items) != len(args):
                raise _Bad
            return tuple(_coerce(item, arm) for item, arm in zip(items, args))
        inner = args[0] if args else Any
        return origin(_coerce(item, inner) for item in items)
    if origin is dict or hint is dict:
        data = _container(text) if text is not None else value
        if not isinstance(data, dict):
            raise _Bad
        return dict(data)
    raise _Bad


def _same(text: str, choice: Any) -> bool:
    try:
        return _coerce(text, type(choice)) == choice
    except _Bad:
        return False


def _sequence(value: Any, text: str | None) -> list[Any]:
    if text is None:
        if isinstance(value, list | tuple):
            return list(value)
        raise _Bad
    if text[:1] in "([":
        data = _container(text)
        if not isinstance(data, list | tuple):
            raise _Bad
        return list(data)
    return [part.strip() for part in text.split(",") if part.strip()] if text else []


def _container(text: str) -> Any:
    """A Python or JSON literal (``ast.literal_eval`` evaluates no code); :class:`_Bad` otherwise."""
    for parse in (ast.literal_eval, json.loads):
        try:
            return parse(text)
        except (ValueError, SyntaxError, TypeError, MemoryError, RecursionError):
            continue
    raise _Bad


def _literal(value: Any) -> Any:
    """Untyped text (``dict[str, Any]`` entries): bool / None words, else a literal, else the text."""
    if not isinstance(value, str):
        return value
    lowered = value.strip().lower()
    if lowered in ("true", "false"):
        return lowered == "true"
    if lowered in _NONE:
        return None
    try:
        return _container(value.strip())
    except _Bad:
        return value


# ------------------------------------------------------------------------------------------ fields
@dataclass
class Key:
    """One settable key: its dotted name, type, default and meaning (one ``--help`` entry)."""

    name: str
    hint: Any
    default: Any
    help: str
    owner: str = ""
    """The dataclass that declares the field, ``module.Class`` (where an undocumented one is)."""


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """``{field: meaning}`` from the class's attribute docstrings (a string literal right under the
    field), falling back on a Google-style ``Attributes:`` section of its docstring.

    Example:
        >>> from stemvla.configs.train import OptimConfig
        >>> field_docs(OptimConfig)["batch_size"]
        'Samples per optimizer step, per process under DDP.'
    """
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        docs.update(_attributes_section(klass.__doc__ or ""))
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, after in zip(body, body[1:] + [None]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(after, ast.Expr)
                and isinstance(after.value, ast.Constant)
                and isinstance(after.value.value, str)
            ):
                docs[node.target.id] = " ".join(inspect.cleandoc(after.value.value).split())
    return docs


def _attributes_section(doc: str) -> dict[str, str]:
    lines = inspect.cleandoc(doc).splitlines()
    if "Attributes:" not in lines:
        return {}
    out: dict[str, str] = {}
    names: list[str] = []
    for line in lines[lines.index("Attributes:") + 1 :]:
        if not line.strip():
            break
        match = re.match(r"    ([\w, ]+):\s*(.*)", line)
        if match and not line.startswith("     "):
            names = [n.strip() for n in match.group(1).split(",")]
            for name in names:
                out[name] = match.group(2)
        elif names:
            for name in names:
                out[name] += " " + line.strip()
    return out


def config_keys(cfg: Any, prefix: str = "") -> list[Key]:
    """Every settable key of a config dataclass instance, nested sections flattened (``optim.lr``).

    Example:
        >>> from stemvla.configs.train import TrainConfig
        >>> [k.name for k in config_keys(TrainConfig()) if k.name.startswith("optim.")][:2]
        ['optim.lr', 'optim.head_lr']
    """
    out = []
    hints = typing.get_type_hints(type(cfg))
    docs = field_docs(type(cfg))
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        if dataclasses.is_dataclass(value):
            out += config_keys(value, f"{prefix}{f.name}.")
        else:
            owner = f"{type(cfg).__module__}.{type(cfg).__qualname__}"
            out.append(Key(prefix + f.name, hints[f.name], value, docs.get(f.name, ""), owner))
    return out


# ------------------------------------------------------------------------------------------ setting
def apply_overrides(
    cfg: Any, overrides: Mapping[str, Any], *, entries: Mapping[str, Callable[[str, Any], Any]] | None = None
) -> Any:
    """A copy of ``cfg`` with dotted ``overrides`` applied, each typed by its field.

    ``entries`` maps a ``dict`` field's dotted name to a function ``(entry, value) -> typed value``
    for its entries (``model.<dotted>`` keys of the model config, see :func:`typed_entries`);
    without one, an entry's text is read as a literal.
    """
    cfg = copy.deepcopy(cfg)
    for key, value in overrides.items():
        _set(cfg, key, value, entries or {})
    return cfg


def _set(cfg: Any, key: str, value: Any, entries: Mapping[str, Callable[[str, Any], Any]]) -> None:
    parts = key.split(".")
    target = cfg
    for i, part in enumerate(parts):
        names = {f.name for f in dataclasses.fields(target)} if dataclasses.is_dataclass(target) else set()
        if part not in names:
            raise ConfigError(_unknown(cfg, key))
        current = getattr(target, part)
        hint = typing.get_type_hints(type(target))[part]
        where = ".".join(parts[: i + 1])
        if i == len(parts) - 1:
            if dataclasses.is_dataclass(current):
                if not isinstance(value, Mapping):
                    raise ConfigError(f"{key}: a section; set its keys ({key}.<field>=...), got {value!r}")
                for sub, sub_value in value.items():
                    _set(cfg, f"{key}.{sub}", sub_value, entries)
                return
            typed = coerce(key, value, hint)
            if isinstance(typed, dict) and where in entries:
                typed = {k: entries[where](k, v) for k, v in typed.items()}
            setattr(target, part, typed)
            return
        if isinstance(current, dict):  # the rest of the key is one entry of a dict field
            entry = ".".join(parts[i + 1 :])
            current[entry] = entries[where](entry, value) if where in entries else _literal(value)
            return
        target = current


def typed_entries(
    example: Any, prefix: str, shortcuts: Mapping[str, str] | None = None
) -> Callable[[str, Any], Any]:
    """A function typing ``dict`` entries named by the dotted fields of ``example`` (a config
    dataclass instance), for :func:`apply_overrides`'s ``entries``; ``prefix`` is how errors name them.

    Example:
        >>> from stemvla.policy.config import model_config
        >>> typed = typed_entries(model_config("tiny"), "model.")
        >>> typed("backbone.num_layers", "3"), typed("geometry.layers", "(1,2)")
        (3, (1, 2))
        >>> typed("backbone.num_layers", "three")
        Traceback (most recent call last):
        ...
        stemvla.configs.cli.ConfigError: model.backbone.num_layers: expected an int, got 'three'
    """
    hints = {k.name: k.hint for k in config_keys(example)}
    shortcuts = dict(shortcuts or {})

    def typed(entry: str, value: Any) -> Any:
        name = shortcuts.get(entry, entry)
        if name not in hints:
            raise ConfigError(_unknown(example, name, prefix))
        return coerce(prefix + entry, value, hints[name])

    return typed


def _unknown(cfg: Any, key: str, prefix: str = "") -> str:
    valid = [k.name for k in config_keys(cfg)]
    close = difflib.get_close_matches(key, valid, n=1, cutoff=0.0)
    hint = f"; the closest valid key is {prefix + close[0]!r}" if close else ""
    return f"unknown config key {prefix + key!r}{hint} (--help lists them)"


def restore(cfg: Any, data: Mapping[str, Any], prefix: str = "") -> Any:
    """``cfg`` (modified) with a saved ``to_dict()`` put back: typed values are checked (lists become
    tuples where typed so), saved strings are kept as they were written.

    Example:
        >>> from stemvla.configs.train import TrainConfig
        >>> restore(TrainConfig(), {"seed": 2, "data": {"tasks": [0, 1]}}).data.tasks
        (0, 1)
    """
    hints = typing.get_type_hints(type(cfg))
    for name, value in data.items():
        if name not in hints:
            raise ConfigError(_unknown(cfg, name, prefix))
        current = getattr(cfg, name)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            restore(current, value, f"{prefix}{name}.")
        else:
            typed = value if isinstance(value, str) else coerce(prefix + name, value, hints[name])
            setattr(cfg, name, typed)
    return cfg


# ------------------------------------------------------------------------------------------ files
def load_config_file(path: str | Path) -> dict[str, Any]:
    """A ``.json`` or ``.toml`` file's settings as ``{dotted key: value}`` (tables flattened).

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "run.toml"
        >>> _ = p.write_text('seed = 3\\n[optim]\\nlr = 1e-3\\n')
        >>> load_config_file(p)
        {'seed': 3, 'optim.lr': 0.001}
    """
    path = Path(path).expanduser()
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"config={path}: cannot read it ({exc.strerror or exc})") from None
    try:
        if path.suffix == ".toml":
            data = tomllib.loads(text)
        elif path.suffix == ".json":
            data = json.loads(text)
        else:
            raise ConfigError(
                f"config={path}: expected a .json or .toml file, got {path.suffix or 'no suffix'!r}"
            )
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"config={path}: not valid {path.suffix[1:].upper()}: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"config={path}: expected a table of settings, got {type(data).__name__}")
    return _flatten(data)


def _flatten(data: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in data.items():
        if isinstance(value, Mapping) and value:
            out.update(_flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


# ------------------------------------------------------------------------------------------ argv
@dataclass
class CommandLine:
    """A parsed command line: the preset word, the positional words, and ``{key: value}`` overrides
    in the order they apply (config files first, where they stood, then the words after them)."""

    preset: str | None = None
    positionals: list[str] = field(default_factory=list)
    overrides: dict[str, Any] = field(default_factory=dict)
    help: bool = False


def parse_command_line(
    argv: Sequence[str],
    cfg: Any,
    *,
    presets: Collection | None = None,
    max_positionals: int = 0,
    aliases: Mapping[str, str] | None = None,
) -> CommandLine:
    """Split ``argv`` into preset, positional words and overrides (values stay text; they are typed
    when applied). ``cfg`` types the ``--key value`` spelling (how many words a key takes, which
    keys are flags); ``aliases`` maps a short key to its dotted one (``drop_height`` ->
    ``expert.drop_height``).

    Example:
        >>> from stemvla.configs.train import TrainConfig, PRESETS
        >>> line = parse_command_line(["quick", "seed=2", "--data.tasks", "0", "1"], TrainConfig(), presets=PRESETS)
        >>> line.preset, line.overrides
        ('quick', {'seed': '2', 'data.tasks': ['0', '1']})
    """
    line = CommandLine()
    aliases = dict(aliases or {})
    hints = {k.name: k.hint for k in config_keys(cfg)}
    words = list(argv)
    i = 0
    while i < len(words):
        word = words[i]
        i += 1
        if word in HELP_WORDS:
            line.help = True
            continue
        if word in CONFIG_WORDS or word.startswith(("config=", "--config=")):
            if "=" in word:
                path = word.split("=", 1)[1]
            elif i < len(words):
                path, i = words[i], i + 1
            else:
                raise ConfigError(f"{word}: expected a file path after it")
            line.overrides.update(load_config_file(path))
            continue
        if word.startswith("--"):
            name = word[2:]
            if "=" in name:
                key, value = name.split("=", 1)
                line.overrides[_key(key, hints, aliases)] = value
                continue
            key = _key(name, hints, aliases)
            if (
                key not in hints
                and name.startswith("no-")
                and _is_bool(hints.get(_key(name[3:], hints, aliases)))
            ):
                line.overrides[_key(name[3:], hints, aliases)] = "false"
                continue
            hint = hints.get(key)
            if _is_bool(hint) and (i == len(words) or words[i].lower() not in _TRUE + _FALSE):
                line.overrides[key] = "true"
            elif _is_sequence(hint):
                values = []
                while i < len(words) and not words[i].startswith("--") and "=" not in words[i]:
                    values.append(words[i])
                    i += 1
                line.overrides[key] = values
            elif i < len(words):
                line.overrides[key], i = words[i], i + 1
            else:
                raise ConfigError(f"{word}: expected a value after it")
            continue
        if "=" in word and not word.startswith("="):
            key, value = word.split("=", 1)
            line.overrides[_key(key.strip(), hints, aliases)] = value
            continue
        if presets is not None and line.preset is None and not line.positionals and not line.overrides:
            line.preset = word
        elif len(line.positionals) < max_positionals:
            line.positionals.append(word)
        else:
            raise ConfigError(f"expected key=value, got {word!r} (example: seed=1; --help lists the keys)")
    if presets is not None and "preset" in line.overrides:
        line.preset = str(line.overrides.pop("preset"))
    if line.preset is not None and presets is not None and line.preset not in presets and not line.help:
        close = difflib.get_close_matches(line.preset, list(presets), n=1, cutoff=0.0)
        raise ConfigError(
            f"unknown preset {line.preset!r}; choose one of {', '.join(presets)}"
            + (f" (closest: {close[0]!r})" if close else "")
        )
    return line


def _key(name: str, hints: Mapping[str, Any], aliases: Mapping[str, str]) -> str:
    if name in hints:
        return name
    if name in aliases:
        return aliases[name]
    under = name.replace("-", "_")
    return aliases.get(under, under)


def _is_bool(hint: Any) -> bool:
    return hint is bool or (
        typing.get_origin(hint) in (types.UnionType, typing.Union) and bool in typing.get_args(hint)
    )


def _is_sequence(hint: Any) -> bool:
    arms = typing.get_args(hint) if typing.get_origin(hint) in (types.UnionType, typing.Union) else (hint,)
    return any(typing.get_origin(a) in (tuple, list) for a in arms)


# ------------------------------------------------------------------------------------------ help
def format_help(
    *,
    usage: str,
    description: str,
    keys: Sequence[Key],
    presets: Mapping[str, Callable[[], Any]] | None = None,
    preset: str | None = None,
    default: str | None = None,
    sections: Sequence[tuple[str, Sequence[Key]]] = (),
) -> str:
    """The text of ``--help``: usage, what the recipe does, the presets (``default`` when none is
    named) and every key with its type, default (``preset``'s) and meaning."""
    out = [usage, "", description.strip(), ""]
    if presets:
        out.append(
            f"presets (the first word; without one: {default}):" if default else "presets (the first word):"
        )
        width = max(map(len, presets))
        for name, make in presets.items():
            doc = (inspect.getdoc(make.func if isinstance(make, functools.partial) else make) or "").strip()
            first = doc.split("\n\n")[0].replace("\n", " ") if doc else ""
            out.append(f"  {name:<{width}}  {first}")
        out.append("")
    out.append(
        "a config file (config=FILE.json or FILE.toml, parsed, never run) sets keys; later key=value"
        " words override it."
    )
    for title, group in [("keys" + (f" (defaults of preset {preset!r})" if preset else ""), keys), *sections]:
        out += ["", f"{title}:"]
        for key in group:
            out.append(f"  {key.name}: {type_name(key.hint)} = {_show(key.default)}")
            text = key.help or f"(no description; see {key.owner})"
            out += textwrap.wrap(text, 100, initial_indent="      ", subsequent_indent="      ")
    return "\n".join(out)


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def usage(prog: str, script: str, args: str) -> str:
    """The usage lines of a recipe: its ``python -m`` spelling and its console script.

    Example:
        >>> print(usage("report", "stemvla-report", "<results> ... [out=FILE.md]"))
        usage: python -m stemvla.recipes.report <results> ... [out=FILE.md]
           or: stemvla-report <results> ... [out=FILE.md]
    """
    return f"usage: python -m stemvla.recipes.{prog} {args}\n   or: {script} {args}"


def wants_help(argv: Sequence[str]) -> bool:
    """Whether ``-h`` / ``--help`` is one of the words."""
    return any(word in HELP_WORDS for word in argv)


def description(doc: str | None) -> str:
    """The first paragraph of a module docstring (the ``--help`` description)."""
    return inspect.cleandoc(doc or "").split("\n\n")[0]
