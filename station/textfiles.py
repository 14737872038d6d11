"""Reading small text files safely: the fleet file's YAML, credentials files.

A file is read only when it is a regular file of bounded size (never a FIFO, a device or
``/dev/zero``: checked before it is opened); YAML is parsed with a loader that refuses a key
written twice in one mapping, documents nested too deep or with too many nodes, and that
understands merge keys (``<<: *anchor``). Credentials files hold ``user:password`` lines and
must not be readable by the group or others.
"""

from __future__ import annotations

import os
import re
import stat
from typing import Any

import yaml

from station.errors import ConfigError
from station.messages import NAME_PATTERN

MIN_PASSWORD_CHARS = 12
"""Shortest password accepted in a credentials file."""
PASSWORD_PATTERN = r"^[!-9;-~]+$"
"""Passwords: printable ASCII without spaces or ':' (the separator of Zenoh's dictionary)."""
MAX_FLEET_FILE_BYTES = 1024 * 1024
"""Largest fleet (or credentials) file read (1 MiB)."""
MAX_YAML_DEPTH = 32
"""Deepest nesting of mappings and lists in a fleet file (real ones use 5)."""
MAX_YAML_NODES = 200_000
"""Most YAML nodes in a fleet file, counting every alias at the size of what it repeats."""


_MERGE_TAG = "tag:yaml.org,2002:merge"


class UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that rejects a key repeated in one mapping (safe_load keeps the
    last one silently, which hides typos as surely as an unknown key would), and that refuses
    documents nested deeper than ``MAX_YAML_DEPTH`` or larger than ``MAX_YAML_NODES`` nodes
    (aliases counted at the size of what they repeat: no "billion laughs").

    PyYAML's composer and constructor recurse once per nesting level, so a 100k-deep document
    would end in ``RecursionError``; the depth is checked as each node is composed, before the
    recursion gets anywhere near Python's limit.
    """

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._depth = 0
        self._nodes = 0
        self._size_of: dict[int, int] = {}  # id(node) -> expanded size, for aliases to it

    def compose_node(self, parent: Any, index: Any) -> Any:
        alias = self.check_event(yaml.AliasEvent)
        mark = self.peek_event().start_mark
        if self._depth >= MAX_YAML_DEPTH:
            raise yaml.composer.ComposerError(
                None, None, f"nested deeper than {MAX_YAML_DEPTH} levels (MAX_YAML_DEPTH)", mark
            )
        before = self._nodes
        self._depth += 1
        try:
            node = super().compose_node(parent, index)
        finally:
            self._depth -= 1
        if alias:
            self._nodes += self._size_of.get(id(node), 1)
        else:
            self._nodes += 1
            self._size_of[id(node)] = self._nodes - before
        if self._nodes > MAX_YAML_NODES:
            raise yaml.composer.ComposerError(
                None, None, f"more than {MAX_YAML_NODES} nodes (MAX_YAML_NODES)", mark
            )
        return node


def _construct_mapping(loader: UniqueKeyLoader, node: yaml.MappingNode) -> dict[Any, Any]:
    # Duplicates are looked for among the keys written in this mapping only: keys brought in by
    # a merge key (``<<: *base``) are meant to be overridden by the ones written next to it.
    seen: set[Any] = set()
    for key_node, _ in node.value:
        if key_node.tag == _MERGE_TAG:
            continue
        key = loader.construct_object(key_node, deep=True)
        try:
            duplicate = key in seen
        except TypeError:  # an unhashable key (a list or mapping): refused below by pydantic
            continue
        if duplicate:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"found duplicate key {key!r}",
                key_node.start_mark,
            )
        seen.add(key)
    loader.flatten_mapping(node)  # merged pairs first, then this mapping's own: last one wins
    out: dict[Any, Any] = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        try:
            out[key] = loader.construct_object(value_node, deep=True)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping",
                node.start_mark,
                f"found an unhashable key {key!r}",
                key_node.start_mark,
            ) from None
    return out


UniqueKeyLoader.add_constructor(
    yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG,
    _construct_mapping,  # type: ignore[arg-type]
)

# Tags of the discriminated unions: pydantic puts the tag in the error location
# (drones.2.crazyflie.radio_uri); users wrote drones[2].radio_uri.


def _file_kind(mode: int) -> str:
    for test, kind in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO (named pipe)"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return kind
    return "not a regular file"


def read_small_text_file(
    path: str | os.PathLike[str],
    what: str,
    max_bytes: int = MAX_FLEET_FILE_BYTES,
    private: bool = False,
) -> str:
    """The UTF-8 text of a regular file of at most ``max_bytes``, never blocking.

    The file is checked with ``os.stat`` before it is opened (a FIFO would block ``open``;
    ``/dev/zero`` would never end), opened with ``O_NONBLOCK`` and checked again on the open
    descriptor (the path may have been swapped in between), and read up to ``max_bytes + 1``.
    With ``private``, a file that its group or others can read or write is refused (it holds
    secrets). Raises ``ConfigError`` naming the file and ``what`` it is.
    """
    source = os.fspath(path)

    def refuse(reason: str) -> ConfigError:
        return ConfigError(f"{source}: cannot read the {what}: {reason}")

    def check(st: os.stat_result) -> None:
        if not stat.S_ISREG(st.st_mode):
            raise refuse(f"it is {_file_kind(st.st_mode)}, not a regular file")
        if st.st_size > max_bytes:
            raise refuse(f"{st.st_size} bytes, over the limit of {max_bytes}")
        if private and st.st_mode & 0o077:
            raise refuse(
                f"its permissions are {stat.filemode(st.st_mode)}: it holds passwords, so "
                f"only its owner may read it (chmod 600 {source})"
            )

    try:
        check(os.stat(source))
        fd = os.open(source, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        raise refuse(exc.strerror or str(exc)) from None
    try:
        with os.fdopen(fd, "rb") as f:
            check(os.fstat(f.fileno()))
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise refuse(exc.strerror or str(exc)) from None
    if len(data) > max_bytes:
        raise refuse(f"over the limit of {max_bytes} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise refuse(f"not UTF-8 text ({exc.reason} at byte {exc.start})") from None


def parse_credentials(text: str, source: str) -> dict[str, str]:
    """``{user: password}`` from credentials text: ``user:password`` lines, ``#`` comments.

    Raises ``ConfigError`` naming ``source`` and the line for a malformed line, a bad user
    name, a short or unusable password, or a user given twice. Passwords never appear in
    messages.
    """
    out: dict[str, str] = {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        user, sep, password = line.partition(":")
        where = f"{source}: line {n}"
        if not sep:
            raise ConfigError(f"{where}: expected 'user:password'")
        if not re.fullmatch(NAME_PATTERN, user) or len(user) > 64:
            raise ConfigError(
                f"{where}: user name {user!r} is not 1-64 letters, digits, '_' or '-'"
            )
        if len(password) < MIN_PASSWORD_CHARS:
            raise ConfigError(
                f"{where}: the password of {user!r} is shorter than {MIN_PASSWORD_CHARS} characters"
            )
        if not re.fullmatch(PASSWORD_PATTERN, password):
            raise ConfigError(
                f"{where}: the password of {user!r} may only hold printable ASCII without "
                "spaces or ':'"
            )
        if user in out:
            raise ConfigError(f"{where}: user {user!r} is given twice")
        out[user] = password
    if not out:
        raise ConfigError(f"{source}: no 'user:password' line")
    return out


def read_credentials_file(path: str | os.PathLike[str]) -> dict[str, str]:
    """``{user: password}`` from a credentials file that only its owner can read.

    Raises ``ConfigError`` naming the file when it is not a regular file, is readable or
    writable by its group or others, is over ``MAX_FLEET_FILE_BYTES`` or is malformed.
    """
    source = os.fspath(path)
    return parse_credentials(read_small_text_file(source, "credentials file", private=True), source)
