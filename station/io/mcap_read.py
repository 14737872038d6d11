"""Reading MCAP logs of the station, complete or cut short, and recovering cut ones.

    for topic, log_time_ns, obj in read_messages("logs/run.mcap"): ...
    meta = read_metadata("logs/run.mcap")
    report = recover("cut.mcap", "fixed.mcap")     # a complete copy other tools can open

A file whose writer was killed has no summary section: the indexed reader refuses it, so these
fall back to a linear scan (``scan_records``) that stops at the first incomplete record and
says why (``end_reason``).
"""

from __future__ import annotations

import json
import logging
import os
import struct
from collections.abc import Iterator
from dataclasses import dataclass
from typing import IO, Any

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from station.errors import StationError
from station.io.recorder import CHUNK_SIZE, MCAP_MAGIC, PROFILE, library_version

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class RecoverReport:
    """What ``recover`` copied, and why the source ended where it did."""

    messages: int
    channels: int
    metadata: int
    truncated: bool
    reason: str


def is_complete(path: str) -> bool:
    """True when the file ends with the MCAP magic (its writer finished it)."""
    size = os.path.getsize(path)
    if size < 2 * len(MCAP_MAGIC):
        return False
    with open(path, "rb") as f:
        f.seek(-len(MCAP_MAGIC), os.SEEK_END)
        return f.read() == MCAP_MAGIC


# Everything a cut-short file can raise while its last record is parsed: our own EndOfFile and
# friends, struct on a partial length field, the decompressors and the CRC check on a partial
# chunk (ValueError subclasses or their own error types).
def _truncation_errors() -> tuple[type[BaseException], ...]:
    # MemoryError: a flipped length field asks the reader for a buffer of exabytes
    errors: list[type[BaseException]] = [McapError, struct.error, ValueError, EOFError, MemoryError]
    try:
        import zstandard

        errors.append(zstandard.ZstdError)
    except ImportError:  # pragma: no cover - mcap depends on it
        pass
    return tuple(errors)


_TRUNCATION_ERRORS = _truncation_errors()
_DAMAGE_ERRORS: tuple[type[BaseException], ...] = (*_TRUNCATION_ERRORS, KeyError, IndexError,
                                                    TypeError)  # fmt: skip
"""What a damaged index or chunk can raise in the indexed reader (bad offsets, lengths, bytes)."""


def scan_records(f: IO[bytes], state: dict[str, Any]) -> Iterator[Any]:
    """Yield the complete records of a stream; stop (and note why) at the first broken one."""
    records = StreamReader(f, validate_crcs=True).records
    while True:
        try:
            record = next(records)
        except StopIteration:
            return
        except _TRUNCATION_ERRORS as exc:
            state["truncated"] = True
            state["reason"] = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
            return
        yield record


class DamagedLog(StationError):
    """A finished log whose indexed part cannot be read (a bad chunk CRC, a broken record)."""


def iter_raw(
    path: str | os.PathLike[str], state: dict[str, Any] | None = None, *, linear: bool = False
) -> Iterator[tuple[str, int, bytes]]:
    """Yield ``(topic, log_time_ns, message bytes)`` for every message, in file order.

    A complete file is read by the indexed reader with chunk CRCs checked; anything it cannot
    read raises ``DamagedLog`` naming the damage (then read it again with ``linear=True``). A
    file cut short, or any file with ``linear=True``, is scanned record by record up to the
    first broken one; ``state`` (if given) gets ``truncated`` and ``reason``.
    """
    path = os.fspath(path)
    state = {} if state is None else state
    state.setdefault("truncated", False)
    state.setdefault("reason", "")
    with open(path, "rb") as f:
        if not linear and is_complete(path):
            try:
                reader = make_reader(f, validate_crcs=True)
                for _schema, channel, message in reader.iter_messages(log_time_order=False):
                    yield channel.topic, message.log_time, message.data
            except _DAMAGE_ERRORS as exc:
                raise DamagedLog(f"{path}: damaged: {_describe(exc)}") from None
            return
        channels: dict[int, Channel] = {}
        for record in scan_records(f, state):
            if isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                known = channels.get(record.channel_id)
                if known is not None:
                    yield known.topic, record.log_time, record.data


def _describe(exc: BaseException) -> str:
    text = str(exc).splitlines()[0][:200] if str(exc) else ""
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__


def read_messages(path: str | os.PathLike[str]) -> Iterator[tuple[str, int, dict[str, Any]]]:
    """Yield ``(topic, log_time_ns, decoded JSON)`` for every message, in file order.

    Works on complete files (indexed reader) and on files cut short by a crash (linear scan up
    to the last complete chunk; a warning names where it stopped). Raises ``DamagedLog`` for a
    complete file whose index or chunks are damaged (``station replay`` falls back to the
    linear scan then).
    """
    state: dict[str, Any] = {}
    for topic, log_ns, data in iter_raw(path, state):
        yield topic, log_ns, json.loads(data)
    if not is_complete(os.fspath(path)):
        logger.warning(
            "%s has no summary (the writer did not finish); read up to its last complete "
            "chunk (%s). Use station.io.mcap_read.recover to rewrite it.",
            path,
            state["reason"] or "clean end without footer",
        )


def read_metadata(path: str | os.PathLike[str]) -> dict[str, dict[str, str]]:
    """The metadata records of a file (complete or cut short), ``{name: {key: value}}``."""
    path = os.fspath(path)
    out: dict[str, dict[str, str]] = {}
    with open(path, "rb") as f:
        if is_complete(path):
            try:
                for record in make_reader(f).iter_metadata():
                    out[record.name] = dict(record.metadata)
                return out
            except _DAMAGE_ERRORS:
                out.clear()  # a damaged index: what the linear scan can read
                f.seek(0)
        for record in scan_records(f, {}):
            if isinstance(record, Metadata):
                out[record.name] = dict(record.metadata)
    return out


def recover(path: str | os.PathLike[str], out_path: str | os.PathLike[str]) -> RecoverReport:
    """Rewrite a (possibly cut-short) MCAP file as a complete, indexed one at ``out_path``.

    Copies every complete schema, channel, message, metadata and attachment record; the
    messages of the chunk that was being written when the writer died are gone.
    """
    src, dst = os.fspath(path), os.fspath(out_path)
    if os.path.abspath(src) == os.path.abspath(dst):
        raise ValueError("recover writes a new file: out_path must differ from path")
    state: dict[str, Any] = {"truncated": False, "reason": ""}
    schema_ids: dict[int, int] = {0: 0}
    channel_ids: dict[int, int] = {}
    n_messages = n_metadata = 0
    with open(src, "rb") as f, open(dst, "wb") as out:
        writer = Writer(out, chunk_size=CHUNK_SIZE * 16, compression=CompressionType.ZSTD)
        writer.start(profile=PROFILE, library=f"swarm-station/{library_version()} recover")
        try:
            for record in scan_records(f, state):
                if isinstance(record, Schema):
                    if record.id not in schema_ids:
                        schema_ids[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_ids and record.schema_id in schema_ids:
                        channel_ids[record.id] = writer.register_channel(
                            record.topic,
                            record.message_encoding,
                            schema_ids[record.schema_id],
                            dict(record.metadata),
                        )
                elif isinstance(record, Message):
                    channel_id = channel_ids.get(record.channel_id)
                    if channel_id is not None:
                        writer.add_message(
                            channel_id=channel_id,
                            log_time=record.log_time,
                            data=record.data,
                            publish_time=record.publish_time,
                            sequence=record.sequence,
                        )
                        n_messages += 1
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
                    n_metadata += 1
                elif isinstance(record, Attachment):
                    writer.add_attachment(
                        record.create_time,
                        record.log_time,
                        record.name,
                        record.media_type,
                        record.data,
                    )
        finally:
            writer.finish()
    truncated = bool(state["truncated"]) or not is_complete(src)
    reason = state["reason"] or ("no footer" if truncated else "complete")
    return RecoverReport(n_messages, len(channel_ids), n_metadata, truncated, reason)


def end_reason(path: str | os.PathLike[str]) -> str:
    """Why the linear scan of a cut-short file stops (its first incomplete record)."""
    state: dict[str, Any] = {"truncated": False, "reason": ""}
    with open(path, "rb") as f:
        for _ in scan_records(f, state):
            pass
    return str(state["reason"]) or "clean end of the last record, no footer"
