"""`plume-record --recover BROKEN.mcap FIXED.mcap`: a recording cut short (a crash) rewritten as a complete file.

One linear pass over the input (`recordings.mcap_io.LinearPass`: chunk CRCs checked, so a chunk cut short is
never half-copied), every schema, channel, message, metadata record and attachment that can be read copied as
it was (encodings, log and publish times, sequence numbers); the output gets its own indexes, summary and
footer, so the seeking reader and Foxglove open it like any finished recording. The input is only read.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
from mcap.writer import Writer

from recordings.mcap_io import LinearPass, RecordingError, check_magic


@dataclass(frozen=True)
class Recovered:
    """What `recover` copied, and why it stopped reading."""

    messages: int
    channels: int
    metadata: int
    attachments: int
    complete: bool      # the input had its footer: nothing was lost
    problem: str        # why the input ends early ('' when complete)
    unread_bytes: int   # bytes after the last complete record

    def line(self, broken: str | os.PathLike[str], fixed: str | os.PathLike[str]) -> str:
        """The one line `plume-record --recover` prints."""
        what = (f"recovered {self.messages} messages ({self.channels} channels, {self.metadata} metadata records"
                + (f", {self.attachments} attachments" if self.attachments else "") + f") from {broken} into {fixed}")
        if self.complete:
            return what + "; the input was complete"
        lost = (f"the last {self.unread_bytes} bytes (an incomplete record) were not readable" if self.unread_bytes
                else "it was cut between two records")
        return what + f"; {self.problem}: {lost}"


class _Copier:
    """Copies records to a Writer, mapping the input's schema and channel ids to the output's."""

    def __init__(self, out: Writer) -> None:
        self.out = out
        self.schemas: dict[int, int] = {0: 0}  # input schema id -> output id (0: no schema)
        self.channels: dict[int, int] = {}
        self.messages = self.metadata = self.attachments = 0

    def copy(self, r: object) -> None:
        if isinstance(r, Schema) and r.id not in self.schemas:
            self.schemas[r.id] = self.out.register_schema(r.name, r.encoding, r.data)
        elif isinstance(r, Channel) and r.id not in self.channels:
            self.channels[r.id] = self.out.register_channel(r.topic, r.message_encoding,
                                                            self.schemas.get(r.schema_id, 0), r.metadata)
        elif isinstance(r, Message):
            if r.channel_id not in self.channels:
                raise ValueError(f"message on channel {r.channel_id}, which was never declared")
            self.out.add_message(self.channels[r.channel_id], r.log_time, r.data, r.publish_time, r.sequence)
            self.messages += 1
        elif isinstance(r, Metadata):
            self.out.add_metadata(r.name, dict(r.metadata))
            self.metadata += 1
        elif isinstance(r, Attachment):
            self.out.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
            self.attachments += 1


def recover(broken: str | os.PathLike[str], fixed: str | os.PathLike[str]) -> Recovered:
    """Copy every readable record of `broken` into a complete MCAP file `fixed`.

    RecordingError (one line) for an input that is missing or not MCAP, or `fixed` being the input; OSError
    if `fixed` cannot be written.
    """
    src, dst = Path(broken), Path(fixed)
    size = check_magic(src)
    if dst.exists() and dst.resolve() == src.resolve():
        raise RecordingError(f"{dst}: the output must not be the input")
    with src.open("rb") as f, dst.open("wb") as g:
        out = Writer(g)
        cp, started = _Copier(out), False
        scan = LinearPass(f, size)
        for r in scan.records():
            if not started:
                header = r if isinstance(r, Header) else Header("", "")
                out.start(profile=header.profile, library=header.library or "plume-cosim recover")
                started = True
            if not isinstance(r, Header):
                try:
                    cp.copy(r)
                except ValueError as e:
                    scan.problem = str(e)
                    break
        if not started:
            out.start(profile="", library="plume-cosim recover")
        out.finish()
    complete = scan.complete and not scan.problem
    return Recovered(cp.messages, len(cp.channels), cp.metadata, cp.attachments, complete, scan.problem,
                     0 if complete else max(0, size - scan.good))
