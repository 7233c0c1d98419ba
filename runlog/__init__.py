"""The run log: one MCAP file per run, written by a child process, and its reader.

The public API (import it from here): :class:`McapLogger` and :class:`Field`
to write (``record``, ``record_array``, ``record_rows``, ``event``,
``message``, ``attach``, ``add_metadata``, ``flush``, ``close``);
:func:`read_log`, :func:`read_ticks`, :func:`read_json_channel`,
:func:`read_attachments`, :func:`read_metadata` to read.

Modules: :mod:`runlog.fields` (tick fields and their ``ros2msg`` schema),
:mod:`runlog.writer` (the logger, parent side), :mod:`runlog.child` (the
writer process), :mod:`runlog.reader` (reading logs into numpy).
"""
from runlog.fields import Field, parse_schema, schema_text
from runlog.reader import (ChannelInfo, LogContents, NotMcapError, read_attachments, read_json_channel, read_log,
                           read_metadata, read_ticks)
from runlog.writer import McapLogger, McapWriterError

__all__ = ["ChannelInfo", "Field", "LogContents", "McapLogger", "McapWriterError",
           "NotMcapError", "parse_schema", "read_attachments", "read_json_channel",
           "read_log", "read_metadata", "read_ticks", "schema_text"]
